#!/usr/bin/env bash
# The GPU check of issue 13, one prepared script (about 8 minutes of GPU time on one H100):
#   bash tools/gpu_check.sh OUTDIR
# 1. the CUDA tests (pytest -m cuda: AMP + channels-last train steps, fast inference = plain
#    inference on CUDA);
# 2. mbrig bench train: multi VGG 256x512, AMP, channels-last (goal >= 100 images/s);
# 3. mbrig bench infer on CUDA, batch 1 (goal >= 200 fps);
# 4. a 2-process NCCL DDP training step when the machine has 2 GPUs (else skipped).
# Each part writes OUTDIR/<part>.txt and its exit status to OUTDIR/status.txt; a failed part does
# not stop the others. The script exits non-zero if any part failed (2 without a CUDA device).
#
#   bash tools/gpu_check.sh --cpu-dry-run OUTDIR
# runs the same four parts, with the same flags, on the CPU at toy sizes (128x128, 1 step, 1 iteration;
# the DDP part with 2 gloo processes): it proves the script and its command lines, not the GPU path
# (the CUDA tests skip, --amp falls back to float32). tests/test_gpu_check.py runs it. About a minute.
#
# The GPU machine's Python (PYTHON, else .venv/bin/python, else python3) has torch, numpy, OpenCV,
# scikit-image and pytest but not mbrig, and no network: the script then installs this tree's mbrig
# (no dependencies, no index) into a temporary folder put first on PYTHONPATH, and sets PYTHONSAFEPATH so
# that the repository root (whose mbrig/ holds only part of the package) stays off sys.path. The dry
# run always does, so that this path is tested too. The folder is removed on exit.
set -u
DRY=0
if [ "${1:-}" = "--cpu-dry-run" ]; then DRY=1; shift; fi
OUT="${1:?usage: bash tools/gpu_check.sh [--cpu-dry-run] OUTDIR}"
mkdir -p "$OUT"
cd "$(dirname "$0")/.."
PY="${PYTHON:-.venv/bin/python}"
[ -x "$PY" ] || PY=python3
FAILED=0
: > "$OUT/status.txt"
rm -f "$OUT/summary.txt"
SITE_DIR="$(mktemp -d "${TMPDIR:-/tmp}/mbrig-gpu-check.XXXXXX")"
trap 'rm -rf "$SITE_DIR"' EXIT

# part NAME TIMEOUT_S COMMAND...: runs one part into $OUT/NAME.txt, its status into $OUT/status.txt
source tools/gpu_check_part.sh

if [ "$DRY" -eq 1 ]; then
  echo "cpu dry run: the parts run on the CPU at toy sizes (no GPU figures)" | tee -a "$OUT/status.txt"
  DEV=cpu NGPU=2 SIZE=128x128 DDP_WH="(128, 128)"
  # ResNet-18 here, VGG on the GPU: the same script path, a quarter of the CPU time (VGG with --amp took
  # 76 s alone and over this part's 200 s beside a benchmark's two training workers). One torch thread:
  # with other work on the cores, 2 threads waited on each other (a 15 s step at load 4.9 on 2 cores)
  TRAIN=(--encoder resnet18 --batch 2 --steps 1 --workers 0 --scenes 2 --source-size 128x256 --threads 1)
  INFER=(--size 128x128 --train-size 128x128 --iters 1 --warmup 0 --threads 1)
  DDP=(--workers 0 --threads 1)
else
  NGPU=$("$PY" -c "import torch; print(torch.cuda.device_count())" 2>/dev/null || echo 0)
  if [ "$NGPU" -lt 1 ]; then
    echo "no CUDA device: nothing to check (--cpu-dry-run checks the script on the CPU)" | tee -a "$OUT/status.txt"
    exit 2
  fi
  DEV=cuda SIZE=256x512 DDP_WH="(512, 256)"
  TRAIN=(--encoder vgg --batch 8 --steps 20 --workers 8)
  INFER=(--iters 50 --warmup 5)
  DDP=(--workers 2)
fi

if [ "$DRY" -eq 1 ] || ! PYTHONSAFEPATH=1 "$PY" -c "import mbrig.train.trainer" > /dev/null 2>&1; then
  t0=$(date +%s)
  mkdir -p "$SITE_DIR/src"
  cp -r pyproject.toml setup.py README.md mbrig capture calibrate train tools sim "$SITE_DIR/src/"
  "$PY" -m pip install -q --no-deps --no-build-isolation --no-index --target "$SITE_DIR/site" "$SITE_DIR/src" \
    > "$OUT/install.txt" 2>&1
  rc=$?
  echo "install rc=$rc seconds=$(( $(date +%s) - t0 ))" | tee -a "$OUT/status.txt"
  if [ "$rc" -ne 0 ]; then tail -n 5 "$OUT/install.txt"; exit 1; fi
  export PYTHONPATH="$SITE_DIR/site${PYTHONPATH:+:$PYTHONPATH}" PYTHONSAFEPATH=1
fi

"$PY" - > "$OUT/device.txt" 2>&1 <<'PYEOF'
import mbrig, torch
print("mbrig from", mbrig.__file__)
print("torch", torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available())
for i in range(torch.cuda.device_count()):
    print(i, torch.cuda.get_device_name(i), torch.cuda.get_device_properties(i).total_memory // 2**20, "MiB")
PYEOF
cat "$OUT/device.txt"

part cuda_tests 120 "$PY" -m pytest -q -p no:cacheprovider -m cuda tests/test_cuda.py
part bench_train 200 "$PY" -m mbrig bench train --device "$DEV" --models multi --sizes "$SIZE" \
  "${TRAIN[@]}" --amp --channels-last
part bench_infer 100 "$PY" -m mbrig bench infer --device "$DEV" --backends eager,channels_last,fast,torchscript \
  "${INFER[@]}"
if [ "$NGPU" -ge 2 ]; then
  DATA="$OUT/ddp_set"
  rm -rf "$DATA" "$OUT/ddp_run"
  "$PY" -c "from mbrig.train.virtual_sets import write_layered_set; write_layered_set('$DATA', 8, size=$DDP_WH, seed=0)"
  part ddp_nccl 100 "$PY" -m torch.distributed.run --standalone --nproc-per-node 2 -m mbrig train \
    --data "$DATA" --out "$OUT/ddp_run" --model multi --size "$SIZE" --batch 2 --epochs 1 "${DDP[@]}" \
    --device "$DEV" --amp --channels-last --max-steps 2 --no-progress
else
  echo "ddp_nccl skipped: $NGPU GPU (needs 2)" | tee -a "$OUT/status.txt"
fi
grep -h "^SUMMARY" "$OUT"/*.txt > "$OUT/summary.txt" 2>/dev/null
cat "$OUT/summary.txt"
exit "$FAILED"
