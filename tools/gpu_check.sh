#!/usr/bin/env bash
# The GPU check of issue 13, one prepared script (about 8 minutes of GPU time on one H100):
#   bash tools/gpu_check.sh OUTDIR
# 1. the CUDA tests (pytest -m cuda: AMP + channels-last train steps, fast step = plain step,
#    fast inference = plain inference on CUDA);
# 2. mbrig bench train: multi VGG 256x512, AMP, channels-last, fast and plain steps (goal >= 100 images/s);
# 3. mbrig bench infer on CUDA, batch 1 (goal >= 200 fps);
# 4. a 2-process NCCL DDP training step when the machine has 2 GPUs (else skipped).
# Each part writes OUTDIR/<part>.txt and its exit status to OUTDIR/status.txt; a failed part does
# not stop the others. The script exits non-zero if any part failed.
set -u
OUT="${1:?usage: bash tools/gpu_check.sh OUTDIR}"
mkdir -p "$OUT"
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
[ -x "$PY" ] || PY=python
FAILED=0
: > "$OUT/status.txt"

part() {  # part NAME TIMEOUT_S COMMAND...
  local name="$1" limit="$2"; shift 2
  local t0=$(date +%s)
  timeout "$limit" "$@" > "$OUT/$name.txt" 2>&1
  local rc=$?
  echo "$name rc=$rc seconds=$(( $(date +%s) - t0 ))" | tee -a "$OUT/status.txt"
  [ "$rc" -eq 0 ] || FAILED=1
}

"$PY" - > "$OUT/device.txt" 2>&1 <<'PYEOF'
import torch
print("torch", torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available())
for i in range(torch.cuda.device_count()):
    print(i, torch.cuda.get_device_name(i), torch.cuda.get_device_properties(i).total_memory // 2**20, "MiB")
PYEOF
cat "$OUT/device.txt"
NGPU=$("$PY" -c "import torch; print(torch.cuda.device_count())" 2>/dev/null || echo 0)
if [ "$NGPU" -lt 1 ]; then
  echo "no CUDA device: nothing to check" | tee -a "$OUT/status.txt"
  exit 2
fi

part cuda_tests 150 "$PY" -m pytest -q -m cuda tests/test_cuda.py
part bench_train 240 "$PY" -m mbrig bench train --device cuda --models multi --encoder vgg --sizes 256x512 \
  --batch 8 --steps 20 --workers 8 --amp --channels-last
part bench_infer 120 "$PY" -m mbrig bench infer --device cuda --backends eager,channels_last,fast,torchscript \
  --iters 50 --warmup 5
if [ "$NGPU" -ge 2 ]; then
  DATA="$OUT/ddp_set"
  "$PY" -c "from mbrig.train.virtual_sets import write_layered_set; write_layered_set('$DATA', 8, size=(512, 256), seed=0)"
  part ddp_nccl 120 "$(dirname "$PY")/torchrun" --standalone --nproc-per-node 2 --no-python mbrig train \
    --data "$DATA" --out "$OUT/ddp_run" --model multi --size 256x512 --batch 2 --epochs 1 --workers 2 \
    --device cuda --amp --channels-last --max-steps 2 --no-progress
else
  echo "ddp_nccl skipped: $NGPU GPU (needs 2)" | tee -a "$OUT/status.txt"
fi
grep -h "^SUMMARY" "$OUT"/*.txt > "$OUT/summary.txt" 2>/dev/null
cat "$OUT/summary.txt"
exit "$FAILED"
