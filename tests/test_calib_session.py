"""End to end on a rendered session folder: intrinsics -> stage -> rectify -> check, and the CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from synthetic_session import StageTruth, SyntheticSession, write_synthetic_session

from mbrig.calibrate.board_views import default_camera
from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.pipeline import run_check, run_intrinsics, run_rectify, run_stage
from mbrig.formats.board import BoardSpec, save_board_spec
from mbrig.formats.errors import RigFileError, SessionFormatError
from mbrig.formats.rigfile import load_rig, read_opencv_yaml, save_rig
from mbrig.tools.cli import main

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

BOARD = BoardSpec()
CAM = default_camera((640, 480))
AXIS = np.array([0.9990, 0.012, 0.043]) / np.linalg.norm([0.9990, 0.012, 0.043])
SCALE = 1.002


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    folder = tmp_path_factory.mktemp("calib") / "S"
    rng = np.random.default_rng(17)
    plan = SyntheticSession(n_intrinsics=20, n_stage_captures=3, n_scenes=2, stage=StageTruth(AXIS, SCALE), noise_dn=1.0, supersample=1)
    write_synthetic_session(folder, CAM, BOARD, rng, plan)
    save_board_spec(BOARD, folder / "board.toml")
    from mbrig.formats.session import SessionFolder

    images = SessionFolder(folder).intrinsics_images()
    intr, _, verdicts = run_intrinsics(images, BOARD, folder, workers=2)
    stage, rig = run_stage(folder, BOARD, workers=2)
    summary = run_rectify(folder, workers=2)
    return {"path": folder, "intr": intr, "verdicts": verdicts, "stage": stage, "rig": rig, "summary": summary}


def test_intrinsics_outputs(calibrated):
    S, intr = calibrated["path"], calibrated["intr"]
    assert abs(intr.K[0, 0] / CAM.K_array[0, 0] - 1) < 0.003 and abs(intr.K[0, 2] - CAM.K_array[0, 2]) < 1.5
    for name in ("rig.json", "camera.yaml", "camera_info.yaml", "report.json", "report.png"):
        assert (S / name).is_file(), name
    K, dist, size = read_opencv_yaml(S / "camera.yaml")
    np.testing.assert_allclose(K, intr.K)
    assert size == (640, 480) and len(dist) == 5
    ros = (S / "camera_info.yaml").read_text()
    for key in ("image_width: 640", "camera_matrix:", "distortion_model: plumb_bob", "rectification_matrix:", "projection_matrix:"):
        assert key in ros
    report = json.loads((S / "report.json").read_text())
    assert report["rms_px"] == pytest.approx(intr.rms_px) and report["verdicts"][0].startswith("[good] RMS")
    import cv2

    png = cv2.imread(str(S / "report.png"))
    assert png is not None and png.shape[0] > 500


def test_stage_and_rig_json(calibrated):
    rig, stage = load_rig(calibrated["path"] / "rig.json"), calibrated["stage"]
    assert float(np.arccos(np.clip(stage.axis_cam @ AXIS, -1, 1))) * 1e3 < 1.0
    np.testing.assert_allclose(rig.baselines_mm, [2 * SCALE, 10 * SCALE], rtol=0.01)
    assert all(s > 0 for s in rig.baselines_sigma_mm)
    assert rig.positions_mm == [0.0, 2.0, 10.0] and not rig.mirrored
    assert np.asarray(rig.K_rect).shape == (3, 3) and tuple(rig.rect_size) == (640, 480)
    assert rig.version == 1 and json.loads((calibrated["path"] / "rig.json").read_text())["format"] == "mbrig-rig"
    from mbrig.train.data import read_rig_info  # the training side reads what we wrote

    info = read_rig_info(calibrated["path"])
    assert info.source == "rig.json"
    np.testing.assert_allclose(info.baselines_mm, rig.baselines_mm)


def test_rectified_outputs_and_check(calibrated):
    import cv2

    S = calibrated["path"]
    assert calibrated["summary"]["done"] == 2
    for scene in ("0000", "0001"):
        for name in ("L.png", "R1.png", "R2.png", "depth.png"):
            assert (S / "rectified" / scene / name).is_file()
    depth = cv2.imread(str(S / "rectified" / "0000" / "depth.png"), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16 and 300 < np.median(depth[depth > 0]) < 3000
    report = run_check(S, board=BOARD)
    cv = report["calibration_views"]
    assert cv["n"] > 500 and cv["dy_rms_px"] <= 0.15, cv
    for s in report["scene_views"]["scenes"].values():
        assert s["n"] > 100 and s["dy_rms_px"] < 0.3
    assert (S / "rectified" / "epipolar_check.png").is_file() and (S / "rectified" / "check.json").is_file()


def test_rectify_resumes_and_redoes_on_rig_change(calibrated, tmp_path):
    S = tmp_path / "S"
    shutil.copytree(calibrated["path"], S)
    assert run_rectify(S, workers=1)["done"] == 0
    (S / "rectified" / "0001" / "R2.png").unlink()
    assert run_rectify(S, workers=1) == {"done": 1, "skipped": 1, "total": 2, "out": str(S / "rectified")}
    rig = load_rig(S / "rig.json")
    save_rig(rig.with_(alpha=1.0), S / "rig.json")  # a different rig file
    assert run_rectify(S, workers=2)["done"] == 2


def test_an_interrupted_redo_does_not_keep_scenes_of_the_old_rig(calibrated, tmp_path):
    S = tmp_path / "S"
    shutil.copytree(calibrated["path"], S)
    rig = load_rig(S / "rig.json")
    save_rig(rig.with_(alpha=1.0), S / "rig.json")  # a different rig file: every scene must be redone
    assert run_rectify(S, workers=1)["done"] == 2
    new_l = (S / "rectified" / "0001" / "L.png").read_bytes()
    # what a run killed after scene 0000 leaves: the new stamp, 0000 redone, 0001 without its L.png
    # (every L.png goes before the stamp is written; L is written last) and its other views old
    (S / "rectified" / "0001" / "L.png").unlink()
    assert run_rectify(S, workers=1) == {"done": 1, "skipped": 1, "total": 2, "out": str(S / "rectified")}
    assert (S / "rectified" / "0001" / "L.png").read_bytes() == new_l


def test_bad_inputs_name_the_file(calibrated, tmp_path):
    S = tmp_path / "S"
    shutil.copytree(calibrated["path"], S)
    rig = load_rig(S / "rig.json")
    save_rig(rig.with_(size=(1280, 720)), tmp_path / "other.json")
    with pytest.raises(CalibrationError, match=r"pos0.png is 640x480 but rig.json is for 1280x720"):
        run_rectify(S, rig_path=tmp_path / "other.json", force=True, workers=1)
    good = (S / "scenes" / "0000" / "pos1.png").read_bytes()
    (S / "scenes" / "0000" / "pos1.png").write_bytes(b"garbage")
    with pytest.raises(SessionFormatError, match=r"NOT OK .*pos1.png: hash"):  # the journal's hash differs
        run_rectify(S, force=True, workers=1)
    (S / "journal.jsonl").rename(S / "journal.off")  # a folder without a journal: the view itself is checked
    with pytest.raises(CalibrationError, match=r"pos1.png: not a PNG file"):
        run_rectify(S, force=True, workers=1)
    (S / "journal.off").rename(S / "journal.jsonl")
    (S / "scenes" / "0000" / "pos1.png").write_bytes(good)
    # a rig calibrated for another capture plan than the session's scenes is refused (wrong baselines)
    info = json.loads((S / "session.json").read_text())
    plan = info.get("positions_mm") or info["plan"]["positions_mm"]
    save_rig(rig.with_(positions_mm=[plan[0], plan[1] + 1.0, *plan[2:]]), tmp_path / "other_plan.json")
    with pytest.raises(CalibrationError, match=r"is calibrated for the positions .* were captured at"):
        run_rectify(S, rig_path=tmp_path / "other_plan.json", force=True, workers=1)
    (tmp_path / "bad.json").write_text('{"format": "mbrig-rig", "version": 9}')
    with pytest.raises(RigFileError, match="version 9"):
        load_rig(tmp_path / "bad.json")
    with pytest.raises(RigFileError, match="no rig file"):
        load_rig(tmp_path / "none.json")


def test_cli(calibrated, tmp_path, capsys):
    S = tmp_path / "S"
    shutil.copytree(calibrated["path"], S)
    shutil.rmtree(S / "rectified")
    assert main(["calibrate", "intrinsics", str(S), "--board", str(S / "board.toml"), "--no-png", "--workers", "2"]) == 0
    out = capsys.readouterr().out
    assert "[good] RMS reprojection" in out and "rig.json" in out
    assert main(["calibrate", "stage", str(S), "--workers", "2"]) == 0
    out = capsys.readouterr().out
    assert "baseline to 10 mm" in out and "stage axis" in out
    assert main(["rectify", str(S), "--workers", "2"]) == 0
    assert "rectified 2 scene(s)" in capsys.readouterr().out
    assert main(["rectify", str(S), "--check"]) == 0
    out = capsys.readouterr().out
    assert "board corners (stage captures): dy RMS" in out and "epipolar check picture" in out
    # a check that cannot run a part says so instead of leaving it out silently
    (S / "board.toml").rename(tmp_path / "moved.toml")
    assert main(["rectify", str(S), "--check"]) == 0
    assert "board corners (stage captures): not checked: no board spec" in capsys.readouterr().out
    (tmp_path / "moved.toml").rename(S / "board.toml")
    assert main(["rectify", str(S), "--workers", "0"]) == 2
    assert "--workers must be >= 1" in capsys.readouterr().err
    # bad input: one line, non-zero exit, no traceback
    assert main(["calibrate", "intrinsics", str(tmp_path / "nothing*.png"), "--board", str(S / "board.toml")]) != 0
    err = capsys.readouterr().err
    assert err.startswith("mbrig: error:") and "matches no images" in err and "Traceback" not in err
    (tmp_path / "board.toml").write_text("squares_x = 2\n")
    assert main(["calibrate", "intrinsics", str(S), "--board", str(tmp_path / "board.toml")]) != 0
    assert "board.toml" in capsys.readouterr().err
    wrong = BoardSpec(11, 8, 20.0, 15.0, "DICT_4X4_1000")
    save_board_spec(wrong, tmp_path / "wrong.toml")
    assert main(["calibrate", "intrinsics", str(S), "--board", str(tmp_path / "wrong.toml")]) != 0
    assert "found in none of the 20 images" in capsys.readouterr().err
    assert main(["board", "make", "--spec", str(S / "board.toml"), "--out", str(tmp_path / "b.pdf")]) == 0
    assert (tmp_path / "b.pdf").read_bytes()[:4] == b"%PDF"
    capsys.readouterr()
    assert main(["calibrate", "stage", str(S), "--alpha", "7"]) == 2
    assert "--alpha 7" in capsys.readouterr().err
    # a plan beyond the stage captures: its rotations were never measured, said on stderr
    assert main(["calibrate", "stage", str(S), "--positions", "0,2,500", "--workers", "2"]) == 0
    err = capsys.readouterr().err
    assert "500 mm lie outside the stage captures" in err
    assert f"`mbrig capture stage --out {S} --resume --positions 0:500:50`" in err and "SESSION" not in err
