"""`mbrig bench depth`'s worker pool (mbrig.tools.bench.depth_jobs.in_workers): when one job fails
(a full disk, say), the error is said at once, the running jobs are stopped after their step, and no
queued job starts; before, the others ran to their end first and the queued ones started and failed
one after another (2026-12-25, a full /tmp under the street benchmark)."""

from __future__ import annotations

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
