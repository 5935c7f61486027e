"""tools/gpu_check.sh, the one prepared GPU check: its CPU dry run runs all four parts (the CUDA tests,
`bench train`, `bench infer`, the 2-process DDP run) with the script's own command lines at toy sizes,
on mbrig installed from this tree into a temporary folder (as on a GPU machine whose Python has torch
but not mbrig), so a broken flag or path shows here and not in the few minutes a GPU is lent. The CUDA path itself
is only checked on a GPU (tests/test_cuda.py)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

SCRIPT = Path(__file__).resolve().parents[1] / "tools" / "gpu_check.sh"


def _run(args: list[str], timeout: int, tmpdir: Path | None = None) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHON": sys.executable, "OMP_NUM_THREADS": "1"}
    if tmpdir is not None:
        env["TMPDIR"] = str(tmpdir)
    return subprocess.run(["bash", str(SCRIPT), *args], env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.timeout(400)
def test_cpu_dry_run_runs_every_part_of_the_gpu_check(tmp_path):
    out = tmp_path / "gpu"
    (out).mkdir()
    (out / "summary.txt").write_text("SUMMARY stale: from an earlier run\n")
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    done = _run(["--cpu-dry-run", str(out)], timeout=380, tmpdir=tmp)
    assert done.returncode == 0, done.stdout[-3000:]
    status = (out / "status.txt").read_text().splitlines()
    assert status[0].startswith("cpu dry run")
    parts = dict(line.split(" ", 1) for line in status[1:])
    assert sorted(parts) == ["bench_infer", "bench_train", "cuda_tests", "ddp_nccl", "install"]
    # the parts ran on mbrig installed from this tree into a temporary folder, as on a GPU machine
    # whose Python lacks mbrig, and the folder is gone
    device = (out / "device.txt").read_text()
    assert f"mbrig from {tmp}" in device and "/site/mbrig/__init__.py" in device, device
    assert not list(tmp.glob("mbrig-gpu-check*"))
    assert all(v.startswith("rc=0 ") for v in parts.values()), status
    summary = (out / "summary.txt").read_text()
    assert "stale" not in summary
    assert summary.count("SUMMARY train: multi 128x128 ") == 1 and " img/s on cpu" in summary
    assert "SUMMARY infer: vgg 128x128 eager" in summary and "; resnet18 128x128 eager" in summary
    assert "skipped" in (out / "cuda_tests.txt").read_text()  # the CUDA tests ran and skipped: no GPU
    assert "step 2/2" in (out / "ddp_nccl.txt").read_text()
    assert (out / "ddp_run" / "log.csv").is_file()


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_without_a_gpu_the_check_says_so_and_exits_2(tmp_path):
    done = _run([str(tmp_path / "gpu")], timeout=60)
    assert done.returncode == 2
    assert "no CUDA device" in done.stdout and "--cpu-dry-run" in done.stdout
    assert not (tmp_path / "gpu" / "bench_train.txt").exists() and "install" not in done.stdout


def test_usage_without_an_out_dir():
    done = _run([], timeout=30)
    assert done.returncode != 0 and "usage: bash tools/gpu_check.sh [--cpu-dry-run] OUTDIR" in done.stderr


PART = SCRIPT.parent / "gpu_check_part.sh"


def _part(tmp_path: Path, command: str) -> tuple[subprocess.CompletedProcess[str], Path]:
    out = tmp_path / "out"
    out.mkdir(exist_ok=True)
    script = f'OUT="{out}"; FAILED=0; source "{PART}"; part demo 20 bash -c \'{command}\'; echo "FAILED=$FAILED"'
    return subprocess.run(["bash", "-c", script], capture_output=True, text=True, timeout=60), out


def test_a_part_that_fails_says_so_with_its_last_lines(tmp_path):
    done, out = _part(tmp_path, "echo first; echo the real reason; exit 3")
    status = (out / "status.txt").read_text()
    assert status.startswith("demo rc=3 seconds=") and "second try" not in status
    assert "FAILED=1" in done.stdout and "the real reason" in done.stdout  # in CI's log, not only in demo.txt


def test_a_port_clash_gets_one_more_try_and_says_so(tmp_path):
    tries = tmp_path / "tries"
    # fails with torchrun's port-clash message on the first try only
    cmd = (f'echo x >> {tries}; [ $(wc -l < {tries}) -ge 2 ] && {{ echo ok; exit 0; }}; '
           'echo "errno: 98 - Address already in use"; exit 1')
    done, out = _part(tmp_path, cmd)
    status = (out / "status.txt").read_text()
    assert status.startswith("demo rc=0 ") and "second try: the first hit a port clash" in status, status
    assert "FAILED=0" in done.stdout
    assert "Address already in use" in (out / "demo.first-try.txt").read_text()
    assert (out / "demo.txt").read_text().strip() == "ok"


def test_a_part_that_clashes_twice_fails(tmp_path):
    done, out = _part(tmp_path, 'echo "Address already in use"; exit 1')
    assert "demo rc=1 " in (out / "status.txt").read_text() and "FAILED=1" in done.stdout
