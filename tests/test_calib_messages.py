"""Calibration error messages name the real session / rig paths in the commands they suggest,
never a placeholder such as the literal word SESSION."""

from __future__ import annotations

import numpy as np
import pytest

from mbrig.calibrate.detect import expand_images
from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.pipeline import find_board, run_check, run_rectify
from mbrig.calibrate.rectify import require_rectification
from mbrig.calibrate.stage_axis import read_stage_captures
from mbrig.formats.errors import RigFileError
from mbrig.formats.rigfile import Rig, load_rig, save_rig
from mbrig.tools.cli import main

K = [[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]]


def _intrinsics_only(folder):
    folder.mkdir(parents=True, exist_ok=True)
    save_rig(Rig(size=(640, 480), K=K, dist=[0.0] * 5), folder / "rig.json")
    return load_rig(folder / "rig.json")


def _message(exc_info) -> str:
    text = str(exc_info.value)
    assert "SESSION" not in text and "\n" not in text, text
    return text


def test_rig_without_stage_names_the_session_and_the_rig(tmp_path):
    S = tmp_path / "lab-2026-12-13"
    rig = _intrinsics_only(S)
    (S / "calib" / "stage").mkdir(parents=True)
    with pytest.raises((CalibrationError, RigFileError)) as e:
        require_rectification(rig, rig_path=S / "rig.json", session=S)
    assert f"`mbrig calibrate stage {S}`" in _message(e)
    other = tmp_path / "other" / "cam.json"
    other.parent.mkdir()
    save_rig(rig, other)
    with pytest.raises((CalibrationError, RigFileError)) as e:
        require_rectification(rig, rig_path=other, session=S)
    assert f"`mbrig calibrate stage {S} --rig {other}`" in _message(e)
    with pytest.raises((CalibrationError, RigFileError)) as e:  # only the rig file known: the session is its folder
        require_rectification(rig, rig_path=S / "rig.json")
    assert f"mbrig calibrate stage {S}" in _message(e)


def test_rectify_and_check_name_the_session(tmp_path, capsys):
    S = tmp_path / "S1"
    _intrinsics_only(S)
    with pytest.raises((CalibrationError, RigFileError)) as e:  # no stage views yet: capture them first
        run_rectify(S)
    text = _message(e)
    assert f"`mbrig capture stage --out {S}`" in text and f"`mbrig calibrate stage {S}`" in text
    (S / "calib" / "stage").mkdir(parents=True)
    with pytest.raises((CalibrationError, RigFileError)) as e:
        run_check(S)
    assert f"`mbrig calibrate stage {S}` first" in _message(e)
    assert main(["rectify", str(S)]) != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"mbrig calibrate stage {S}" in err and "Traceback" not in err


def test_missing_captures_and_files_name_the_folder(tmp_path):
    S = tmp_path / "S2"
    S.mkdir()
    with pytest.raises((CalibrationError, RigFileError)) as e:
        read_stage_captures(S)
    assert f"`mbrig capture stage --out {S}`" in _message(e)
    (S / "calib" / "stage").mkdir(parents=True)
    with pytest.raises((CalibrationError, RigFileError)) as e:
        read_stage_captures(S)
    assert f"`mbrig capture stage --out {S}`" in _message(e)
    (S / "calib" / "intrinsics").mkdir(parents=True)
    with pytest.raises((CalibrationError, RigFileError)) as e:
        expand_images(S)
    assert f"`mbrig capture intrinsics --out {S}`" in _message(e)
    with pytest.raises((CalibrationError, RigFileError)) as e:
        load_rig(S / "rig.json")
    assert f"`mbrig calibrate intrinsics {S}`" in _message(e)
    with pytest.raises((CalibrationError, RigFileError)) as e:
        load_rig(S / "cam.json")
    assert "no rig file" in _message(e)
    with pytest.raises((CalibrationError, RigFileError)) as e:
        find_board(None, S)
    assert str(S) in _message(e)


def test_messages_stay_one_line_for_an_unknown_session():
    rig = Rig(size=(640, 480), K=K, dist=list(np.zeros(5)))
    with pytest.raises((CalibrationError, RigFileError)) as e:
        require_rectification(rig)
    assert "mbrig calibrate stage" in _message(e)


def test_check_reports_a_broken_session_board_spec(tmp_path, capsys):
    S = tmp_path / "S3"
    _intrinsics_only(S)
    (S / "board.toml").write_text("squares_x = 2\n")
    assert main(["rectify", str(S), "--check"]) == 2  # not silently checked without the board
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(S / "board.toml") in err and "Traceback" not in err


def test_bench_rectify_rejects_bad_sizes_in_one_line(capsys):
    assert main(["bench", "rectify", "--repeats", "0"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--repeats" in err and "Traceback" not in err
