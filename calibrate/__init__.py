"""Calibration: the ChArUco board, intrinsics with quality figures, the stage axis and true
baselines, three-view rectification and its checks.

The workflow in four calls (each also a command, see docs/calibration.md)::

    from mbrig.calibrate import run_intrinsics, run_stage, run_rectify, check_rectification
    run_intrinsics(images, board, SESSION)        # rig.json, camera.yaml, camera_info.yaml, report.*
    run_stage(SESSION, board)                     # stage axis, baselines, rectification -> rig.json
    run_rectify(SESSION)                          # SESSION/rectified/NNNN/{L,R1,R2,depth}.png
    check_rectification(SESSION, board=board)     # dy RMS / max, epipolar check picture
"""

from __future__ import annotations

from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.intrinsics import IntrinsicsResult, calibrate_detections, calibrate_intrinsics
from mbrig.calibrate.pipeline import find_board, run_check, run_intrinsics, run_rectify, run_stage
from mbrig.formats.board import BoardSpec, load_board_spec
from mbrig.formats.rigfile import Rig, load_rig, save_rig

check_rectification = run_check

__all__ = [
    "BoardSpec",
    "load_board_spec",
    "CalibrationError",
    "IntrinsicsResult",
    "calibrate_detections",
    "calibrate_intrinsics",
    "find_board",
    "run_intrinsics",
    "run_stage",
    "run_rectify",
    "run_check",
    "check_rectification",
    "Rig",
    "load_rig",
    "save_rig",
]
