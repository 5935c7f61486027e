"""`mbrig demo --quick` end to end on the virtual rig (the suite's one big test), and its bad input.

The quick demo starts the Zaber simulator on a real pty, captures through the capture session with
the real driver, calibrates, rectifies, trains two models briefly and evaluates them. The checks
compare what it measured with the virtual rig's truth (recorded in session.json), so a broken step
fails here rather than only looking odd in the report.
"""

from __future__ import annotations

import csv
import json
import math
import shutil

import cv2
import pytest

from mbrig.tools.cli import main

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quick_demo(tmp_path_factory):
    import torch

    torch.set_num_threads(2)
    out = tmp_path_factory.mktemp("demo") / "out"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["demo", "--quick", "--out", str(out), "--no-progress", "--threads", "2"])
    yield rc, out, buf.getvalue()
    # the runs hold ~0.6 GB of checkpoints: do not leave them in pytest's kept tmp folders
    shutil.rmtree(out / "runs", ignore_errors=True)


@pytest.mark.timeout(300)
def test_quick_demo_runs_every_step_and_says_where_everything_is(quick_demo):
    rc, out, stdout = quick_demo
    summary = json.loads((out / "demo.json").read_text())
    failed = {s["name"]: s["lines"][-1:] for s in summary["steps"] if s["status"] != "done"}
    assert rc == 0, (failed, stdout[-3000:])
    assert not failed and summary["status"] == "ok"
    assert [s["name"] for s in summary["steps"]] == ["board", "capture", "intrinsics", "stage", "rectify", "check",
                                                      "train", "eval"]
    assert "where everything is" in stdout and str(out / "report.md") in stdout
    for i in range(1, 9):
        assert f"[{i}/8]" in stdout  # readable progress per step
    report = (out / "report.md").read_text()
    for pic in ("session/report.png", "session/rectified/epipolar_check.png", "eval/metrics_table.png",
                "eval/qualitative.png"):
        assert f"]({pic})" in report
        img = cv2.imread(str(out / pic))
        assert img is not None and img.shape[0] > 100 and img.shape[1] > 100, pic


@pytest.mark.timeout(300)
def test_quick_demo_captured_through_the_session_with_the_simulated_stage(quick_demo):
    rc, out, _ = quick_demo
    session = out / "session"
    info = json.loads((session / "session.json").read_text())
    assert info["rig"]["kind"] == "sim" and info["rig"]["port"].startswith("/dev/")  # a real pty
    assert info["positions_mm"] == [0.0, 2.0, 10.0]
    kinds = [json.loads(line)["kind"] for line in (session / "journal.jsonl").read_text().splitlines()]
    assert kinds.count("scene") == 6 and kinds.count("intrinsics") == 12 and kinds.count("stage") == 3  # 3 board poses
    for i in range(6):
        meta = json.loads((session / "scenes" / f"{i:04d}" / "meta.json").read_text())
        views = meta["views"]
        assert [v["commanded_mm"] for v in views] == [0.0, 2.0, 10.0]
        assert all(abs(v["readback_mm"] - v["commanded_mm"]) < 1e-3 for v in views)  # one microstep is 0.5 um
        rect = session / "rectified" / f"{i:04d}"
        for name in ("L", "R1", "R2", "depth"):
            assert (rect / f"{name}.png").is_file()


@pytest.mark.timeout(300)
def test_quick_demo_calibration_matches_the_virtual_rigs_truth(quick_demo):
    rc, out, _ = quick_demo
    steps = {s["name"]: s for s in json.loads((out / "demo.json").read_text())["steps"]}
    truth = json.loads((out / "session" / "session.json").read_text())["rig"]["true_camera"]
    fx = steps["intrinsics"]["data"]["fx"]
    assert abs(fx / truth["fx"] - 1) < 0.01, (fx, truth["fx"])
    assert abs(steps["intrinsics"]["data"]["cx"] - truth["cx"]) < 5.0
    assert steps["intrinsics"]["data"]["rms_px"] < 0.5
    scale = steps["stage"]["data"]["true_stage_scale"]
    small, wide = steps["stage"]["data"]["baselines_mm"]
    assert abs(small / (2.0 * scale) - 1) < 0.03 and abs(wide / (10.0 * scale) - 1) < 0.03, (small, wide)
    assert steps["stage"]["data"]["axis_error_mrad"] < 15.0
    assert steps["check"]["data"]["board_dy_rms_px"] < 0.5


@pytest.mark.timeout(300)
def test_quick_demo_trains_both_models_with_the_same_budget_and_evaluates_them(quick_demo):
    rc, out, _ = quick_demo
    steps = {s["name"]: s for s in json.loads((out / "demo.json").read_text())["steps"]}
    runs = steps["train"]["data"]["runs"]
    assert [r["model"] for r in runs] == ["multi", "single(wide)"]
    assert len({r["images_seen"] for r in runs}) == 1 and runs[0]["images_seen"] == 8  # 2 epochs x 4 train scenes
    assert all(r["last_loss"] is not None and math.isfinite(r["last_loss"]) for r in runs)
    split = json.loads((out / "split.json").read_text())
    assert split["test"] == ["0004", "0005"] and not set(split["test"]) & set(split["train"])
    with open(out / "eval" / "eval.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if not r["run"].startswith("prior")]  # the models' rows
    assert {(r["run"], r["range_min_m"], r["range_max_m"]) for r in rows} == {
        (run, lo, hi) for run in ("multi", "single_wide") for lo, hi in (("0.1", "0.5"), ("0.5", "2"), ("0.1", "2"))}
    full = [r for r in rows if r["range_min_m"] == "0.1" and r["range_max_m"] == "2"]
    assert all(math.isfinite(float(r["abs_rel"])) and int(r["n_images"]) == 2 for r in full)
    assert "ratio" in steps["eval"]["data"]["comparison"]
    # the last line carries the best prior's figure and says in words whether any model beats it
    last = steps["eval"]["lines"][-1]
    prior = steps["eval"]["data"]["prior"]
    assert f"best prior ({prior['best_prior_name']}" in last and f"{prior['best_prior']:.4f}" in last
    assert ("no model beats it" in last) == all(r >= 1.0 for r in prior["ratios"].values())


def test_demo_refuses_a_folder_it_did_not_write(tmp_path, capsys):
    keep = tmp_path / "mine"
    keep.mkdir()
    (keep / "thesis.tex").write_text("do not delete")
    assert main(["demo", "--quick", "--out", str(keep)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not written by `mbrig demo`" in err[0] and "Traceback" not in err[0]
    assert (keep / "thesis.tex").read_text() == "do not delete"


@pytest.mark.parametrize("argv, words", [
    (["--size", "100x100"], "divisible by 32"),
    (["--encoder", "vgg", "--size", "96x128"], "divisible by 128"),
    (["--scenes", "3", "--test-scenes", "3"], "fewer than --scenes"),
    (["--size", "big"], "HxW"),
])
def test_demo_bad_options_are_one_line(tmp_path, capsys, argv, words):
    assert main(["demo", "--quick", "--out", str(tmp_path / "d"), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and words in err[0], err
    assert not (tmp_path / "d").exists()  # nothing started, nothing written


@pytest.mark.timeout(120)
def test_a_failing_step_is_reported_and_the_steps_needing_it_are_skipped(tmp_path):
    """A stage-calibration plan beyond the stage's travel: the real driver refuses the move, the
    capture step fails with that one line, nothing after it runs, and the report says so."""
    from mbrig.tools.demo_pipeline import DemoConfig, run_demo

    cfg = DemoConfig.preset(True, intrinsics_frames=1, stage_positions="0,700", progress=False)
    lines: list[str] = []
    result = run_demo(cfg, tmp_path / "d", say=lines.append)
    status = {s.name: s.status for s in result.steps}
    assert not result.ok
    assert status["board"] == "done" and status["capture"] == "failed"
    assert all(status[n] == "skipped" for n in ("intrinsics", "stage", "rectify", "check", "train", "eval"))
    capture = next(s for s in result.steps if s.name == "capture")
    assert "700" in capture.lines[-1] and "\n" not in capture.lines[-1]
    report = result.report.read_text()
    assert "Capture on the virtual rig | FAILED" in report and "**Not every step ran**" in report
    assert json.loads((tmp_path / "d" / "demo.json").read_text())["status"] == "incomplete"
