"""The newcomer's path through the virtual rig (issue 31): the board and the rig default to what
session.json records, progress shows only on a terminal (and never with --no-progress), a fixed
count of scenes says how far it is, calibration advice and fault hints fit ``--rig sim``, a
finished run is replaced only with ``--overwrite`` (which says what it replaces), predict names
colliding stems apart, and a renamed or copied session still matches its run's split."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from mbrig.tools.cli import main
from mbrig.train import data as D

from test_bad_input_sweep import TRAIN, make_run, make_session

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

SIM = ["--rig", "sim", "--time-scale", "100", "--settle-ms", "5"]


@pytest.mark.timeout(300)
def test_the_virtual_rig_workflow_needs_no_board_flag_and_no_rig_flag_after_the_first_capture(tmp_path, capsys):
    S = tmp_path / "lab1"
    assert main(["capture", "intrinsics", *SIM, "--count", "10", "--out", str(S)]) == 0
    capsys.readouterr()
    # the session records the rig and the board: the next captures and calibration need neither flag
    assert main(["capture", "stage", "--time-scale", "100", "--settle-ms", "5", "--positions", "0:10:5", "--out", str(S)]) == 0
    assert "--rig sim (as" in capsys.readouterr().err
    assert main(["calibrate", "intrinsics", str(S), "--no-png"]) == 0
    out = capsys.readouterr().out
    assert "fx " in out and "move the board to the left" not in out and "bring it closer" not in out
    pose = next(line for line in out.splitlines() if "pose coverage" in line)
    assert pose.endswith("(ROS style, 1.00 = enough)") or "the virtual rig places the board itself" in pose
    assert main(["calibrate", "stage", str(S), "--positions", "0,2,10"]) == 0
    capsys.readouterr()
    # a fixed count says how far it is, one line per scene where stderr is not a terminal
    assert main(["capture", "scenes", "--time-scale", "100", "--settle-ms", "5", "--count", "2", "--out", str(S)]) == 0
    err = capsys.readouterr().err
    assert "(1 of 2)" in err and "(2 of 2)" in err
    assert main(["capture", "scenes", "--time-scale", "100", "--settle-ms", "5", "--count", "3", "--resume",
                 "--no-progress", "--out", str(S)]) == 0
    assert "of 3)" not in capsys.readouterr().err
    assert main(["rectify", str(S), "--no-progress"]) == 0
    capsys.readouterr()
    assert main(["rectify", str(S), "--check"]) == 0
    out = capsys.readouterr().out
    assert "board corners (stage captures): dy RMS" in out and "no board spec" not in out


@pytest.mark.timeout(120)
def test_a_simulated_fault_hint_fits_the_virtual_rig(tmp_path, capsys, monkeypatch):
    S = tmp_path / "S"
    argv = ["capture", "scenes", *SIM, "--width", "160", "--height", "120", "--count", "2", "--faults", "stall",
            "--out", str(S)]
    monkeypatch.setattr("sys.argv", ["mbrig", *argv])  # the hint repeats the command line as typed
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "FS" in err[0], err
    assert "mbrig stage home" not in err[0] and "--faults stall armed" in err[0]
    resume = err[0].split("run: ", 1)[1]
    assert "--faults" not in resume and resume.endswith("--resume")
    assert main(resume.split()[1:]) == 0  # the hint, run as given, finishes the session


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    root = tmp_path_factory.mktemp("lab")
    return make_session(root / "lab1"), make_run(root / "R")


def test_no_progress_bar_where_stderr_is_not_a_terminal(lab, tmp_path, capsys):
    S, R = lab
    for argv in (["session", "check", str(S)], ["rectify", str(S), "--force", "--workers", "1"]):
        assert main(argv) == 0
        err = capsys.readouterr().err
        assert "it/s" not in err and "\r" not in err, (argv, err)
    for cmd in (["calibrate", "intrinsics"], ["calibrate", "stage"], ["rectify"], ["predict"], ["session", "check"],
                ["train"], ["capture", "scenes"]):
        with pytest.raises(SystemExit):
            main([*cmd, "--help"])
        assert "--no-progress" in capsys.readouterr().out, cmd


def test_train_overwrite_says_what_it_replaces_and_replaces_it(lab, tmp_path, capsys):
    S, R = lab
    run = tmp_path / "R"
    shutil.copytree(R, run)
    old = (run / "model.pt").read_bytes()
    assert main(["train", "--data", str(S), "--out", str(run), *TRAIN]) == 2
    assert "already holds a finished run" in capsys.readouterr().err and (run / "model.pt").read_bytes() == old
    assert main(["train", "--data", str(S), "--out", str(run), *TRAIN, "--overwrite"]) == 0
    err = capsys.readouterr().err
    assert "--overwrite" in err and "model.pt, summary.json, log.csv" in err
    assert (run / "model.pt").read_bytes() != old and json.loads((run / "summary.json").read_text())["status"] == "finished"
    split = json.loads((run / "split.json").read_text())
    assert split["sessions"] == ["lab1"] and all(k.startswith("lab1/") for k in split["train"])


def test_predict_names_colliding_stems_apart_and_says_so(lab, tmp_path, caplog):
    _, R = lab
    folder = tmp_path / "in"
    folder.mkdir()
    img = np.full((120, 160, 3), 90, np.uint8)
    for name in ("a.png", "a.jpg", "b.png"):
        cv2.imwrite(str(folder / name), img)
    out = tmp_path / "out"
    assert main(["predict", str(R), str(folder), "--out", str(out)]) == 0
    names = sorted(p.name for p in out.glob("*_disp.npy"))
    assert names == ["a.jpg_disp.npy", "a.png_disp.npy", "b_disp.npy"]
    assert any("share a stem" in r.getMessage() for r in caplog.records)


def test_a_renamed_session_matches_its_split_and_old_split_files_still_read(lab, tmp_path):
    S, _ = lab
    scenes = D.discover_scenes(S)
    split = D.make_split(scenes, seed=0, val_fraction=0.25, test_fraction=0.25)
    new = D.write_split(tmp_path / "split.json", split, [S])
    old = tmp_path / "old.json"  # a split file from before the sessions were recorded
    old.write_text(json.dumps({k: [s.key for s in v] for k, v in split.items()}))
    for f in (new, old):
        assert D.resolve_split(scenes, f) == split  # the same session: the same scenes, in the same order
    copy = tmp_path / "lab1-copy"
    shutil.copytree(S, copy)
    moved = D.discover_scenes(copy)
    for f in (new, old):
        got = D.resolve_split(moved, f)
        assert {k: [s.scene_id for s in v] for k, v in got.items()} == {k: [s.scene_id for s in v] for k, v in split.items()}
        assert all(s.session == copy for v in got.values() for s in v)
    # two sessions, both renamed: matched by the order the split file recorded
    a, b = tmp_path / "A", tmp_path / "B"
    shutil.copytree(S, a)
    shutil.copytree(S, b)
    both = D.discover_scenes(a) + D.discover_scenes(b)
    two = D.write_split(tmp_path / "two.json", {"train": both[:3], "val": [], "test": both[4:6]}, [a, b])
    a2, b2 = tmp_path / "A2", tmp_path / "B2"
    shutil.copytree(a, a2)
    shutil.copytree(b, b2)
    got = D.resolve_split(D.discover_scenes(a2) + D.discover_scenes(b2), two)
    assert [s.key for s in got["test"]] == ["B2/0000", "B2/0001"]
    assert [s.key for s in got["train"]] == ["A2/0000", "A2/0001", "A2/0002"]
