"""The line a benchmark prints for each training run (TrainedRun.line): this call's time and rate,
and, for a run that earlier calls trained too, its time over all of them (summary.json's
seconds_total), or none where it was not recorded."""

from __future__ import annotations

from pathlib import Path

from mbrig.tools.depth_experiment import MODELS_ALL, TrainedRun


def _run(seconds: float, rate: float, total: float | None) -> TrainedRun:
    return TrainedRun(MODELS_ALL[0], Path("/runs/s0/multi"), "finished", 2500, 10000, seconds, rate, 0.17412, total)


def test_one_call_gives_its_time_and_rate():
    line = _run(2601.6, 3.84, 2601.2).line()
    assert "10000 images seen in 2601.6 s (3.84 images/s), last loss 0.1741" in line
    assert "over all calls" not in line
    assert "over all calls" not in _run(2601.6, 3.84, None).line()  # (not recorded: this call's only)


def test_a_resumed_run_gives_its_time_over_all_calls_and_this_calls_rate():
    line = _run(709.0, 3.57, 2601.6).line()
    assert "10000 images seen in 2601.6 s over all calls (709.0 s and 3.57 images/s in this one)" in line


def test_a_run_finished_before_this_call_gives_its_recorded_time_or_none():
    line = _run(0.0, 0.0, 2601.6).line()
    assert "finished before this call" in line and "its training took 2602 s over its calls" in line
    assert "took" not in _run(0.0, 0.0, None).line()
