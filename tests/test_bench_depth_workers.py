"""`mbrig bench depth`'s worker pool (mbrig.tools.bench.depth_jobs.in_workers): when one job fails
(a full disk, say), the error is said at once, the running jobs are stopped after their step, and no
queued job starts; before, the others ran to their end first and the queued ones started and failed
one after another (2026-12-25, a full /tmp under the street benchmark)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mbrig.tools.bench.depth_jobs import in_workers

#: spawns worker processes: left out of `make test-fast`
pytestmark = pytest.mark.slow


def _wait_for(path: Path, seconds: float) -> None:
    deadline = time.monotonic() + seconds
    while not path.exists() and time.monotonic() < deadline:
        time.sleep(0.05)


def _job(arg: tuple[str, str]) -> str:
    """A job for the pool: "long" runs for 60 s unless interrupted, "fails" raises a full disk's
    error once "long" runs, "queued" only notes that it started."""
    kind, folder = arg
    root = Path(folder)
    (root / f"{kind}.started").write_text("")
    if kind == "fails":
        _wait_for(root / "long.started", 60)
        raise OSError(28, "No space left on device")
    if kind == "long":
        try:
            for _ in range(600):
                time.sleep(0.1)
        except KeyboardInterrupt:
            (root / "long.stopped").write_text("")
            raise
        (root / "long.finished").write_text("")
    return kind


@pytest.mark.timeout(120)
def test_a_failed_job_stops_the_others_and_starts_no_queued_one(tmp_path, capfd):
    jobs = [("long", str(tmp_path)), ("fails", str(tmp_path)), ("queued", str(tmp_path)), ("queued2", str(tmp_path))]
    with pytest.raises(OSError, match="No space left on device"):
        in_workers(_job, jobs, 2, ["[long]", "[fails]", "[queued]", "[queued2]"])
    assert (tmp_path / "long.stopped").exists() and not (tmp_path / "long.finished").exists()
    assert not (tmp_path / "queued.started").exists() and not (tmp_path / "queued2.started").exists()
    err = capfd.readouterr().err
    assert "[fails] failed: OSError: [Errno 28] No space left on device; stopping the other jobs" in err
    assert "Traceback" not in err  # an idle worker ignores the stop's SIGINT


@pytest.mark.timeout(120)
def test_without_a_failure_every_result_comes_back_in_order(tmp_path):
    jobs = [(k, str(tmp_path)) for k in ("a", "b", "c")]
    assert in_workers(_job, jobs, 2, ["[a]", "[b]", "[c]"]) == ["a", "b", "c"]


@pytest.mark.timeout(120)
def test_a_sigterm_to_the_parent_stops_the_running_job_after_its_step_and_starts_no_queued_one(tmp_path):
    """`kill PID` of a benchmark (or of a background job of a script, which ignores SIGINT): the
    running worker stops as on a Ctrl-C, no queued job starts, and the parent ends with
    KeyboardInterrupt; before, the parent died and the worker trained on."""
    here = str(Path(__file__).resolve().parent)
    script = (f"import sys; sys.path.insert(0, {here!r})\n"
              "from test_bench_depth_workers import _job\n"
              "from mbrig.tools.bench.depth_jobs import in_workers\n"
              "try:\n"
              f"    in_workers(_job, [('long', {str(tmp_path)!r}), ('queued', {str(tmp_path)!r})], 1, ['[long]', '[queued]'])\n"
              "except KeyboardInterrupt:\n"
              "    print('interrupted', flush=True)\n"
              "    sys.exit(130)\n")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _wait_for(tmp_path / "long.started", 60)
        assert proc.poll() is None, proc.communicate()[1][-800:]
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == 130 and "interrupted" in out, err[-800:]
    assert (tmp_path / "long.stopped").exists() and not (tmp_path / "long.finished").exists()
    assert not (tmp_path / "queued.started").exists()
