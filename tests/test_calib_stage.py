"""Stage axis, scale, baselines and rotations from views of a fixed board at many stage positions."""

from __future__ import annotations

import numpy as np
import pytest

from mbrig.calibrate.board_views import default_camera, project_board, random_board_poses, stage_pose
from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.intrinsics import calibrate_detections
from mbrig.calibrate.stage_axis import StageView, calibrate_stage_views, rotations_at
from mbrig.formats.board import BoardSpec

BOARD = BoardSpec()
CAM = default_camera((1280, 720))
AXIS = np.array([0.9992, 0.021, -0.034]) / np.linalg.norm([0.9992, 0.021, -0.034])
SCALE = 1.0015  # the stage travels 0.15 % more than commanded


def _stage_views(rng, n_captures, positions, noise_px, rot_per_mm=None):
    views, dets = [], []
    for c, (r, t) in enumerate(random_board_poses(BOARD, CAM, n_captures, rng, tilt_deg=35.0, fill=0.8)):
        for p in positions:
            dev = None if rot_per_mm is None else np.asarray(rot_per_mm) * p
            rr, tt = stage_pose(r, t, p, AXIS, SCALE, dev)
            dets.append(project_board(BOARD, CAM, rr, tt, noise_px, rng, source=f"c{c}/p{p:g}"))
            views.append(StageView(c, f"c{c}/p{p:g}", float(p), float(p)))
    return views, dets


@pytest.fixture(scope="module")
def estimated_intrinsics():
    """The camera as calibrated from 40 views with 0.2 px noise (not the truth)."""
    rng = np.random.default_rng(21)
    dets = [project_board(BOARD, CAM, r, t, 0.2, rng) for r, t in random_board_poses(BOARD, CAM, 40, rng)]
    res = calibrate_detections(dets)
    return res.K, res.dist


@pytest.mark.timeout(120)
def test_axis_scale_baselines_at_0p2px_noise(estimated_intrinsics):
    K, dist = estimated_intrinsics
    rng = np.random.default_rng(7)
    views, dets = _stage_views(rng, 6, np.arange(0, 21, 2.0), 0.2)
    res = calibrate_stage_views(views, dets, K, dist)
    err_mrad = float(np.arccos(np.clip(res.axis_cam @ AXIS, -1, 1)) * 1e3)
    assert err_mrad < 1.0, err_mrad
    base, sig = res.baselines_mm([0.0, 2.0, 10.0])
    true = SCALE * np.array([2.0, 10.0])
    assert np.all(np.abs(base[1:] / true - 1) < 0.01)
    assert np.all(np.abs(base[1:] - true) < 5 * sig[1:] + 1e-4)  # the sigma is honest
    assert abs(res.scale - SCALE) < 0.005
    assert 0.2 < res.rms_px < 0.35
    centres = res.camera_centres_mm([0.0, 2.0, 10.0])
    np.testing.assert_allclose(centres[2], 10.0 * SCALE * AXIS, atol=0.1)


def test_stage_roll_is_measured_after_the_translation_fit():
    rng = np.random.default_rng(8)
    rot = np.array([0.0, 0.0, 80e-6])  # roll 0.8 mrad at 10 mm
    views, dets = _stage_views(rng, 3, np.arange(0, 11, 2.0), 0.05, rot_per_mm=rot)
    res = calibrate_stage_views(views, dets, CAM.K_array, CAM.dist_array)
    k = int(np.argmax(res.positions_mm))
    est, sig = res.rotation_dev_urad[k], res.rotation_sigma_urad[k]
    assert abs(est[2] - 800) < 5 * sig[2] + 20, (est, sig)
    assert np.all(res.rotation_dev_urad[0] == 0)
    Rs = res.view_rotations([0.0, 2.0, 10.0])
    np.testing.assert_allclose(Rs[0], np.eye(3), atol=1e-12)
    assert np.linalg.norm(Rs[2] - np.eye(3)) > 5e-4


def test_joint_mode_separates_pitch_and_yaw_from_the_axis():
    """With board captures at clearly different distances, pitch/yaw and axis tilt separate."""
    rng = np.random.default_rng(9)
    rot = np.array([60e-6, -40e-6, 0.0])  # per mm
    views, dets = [], []
    for c, fill in enumerate((0.45, 0.7, 1.0, 0.55)):
        (r, t), = random_board_poses(BOARD, CAM, 1, rng, tilt_deg=30.0, fill=fill)
        for p in np.arange(0, 11, 2.0):
            rr, tt = stage_pose(r, t, p, AXIS, SCALE, rot * p)
            dets.append(project_board(BOARD, CAM, rr, tt, 0.05, rng))
            views.append(StageView(c, f"c{c}/p{p:g}", float(p), float(p)))
    res = calibrate_stage_views(views, dets, CAM.K_array, CAM.dist_array, rotations="joint")
    k = int(np.argmax(res.positions_mm))
    est, sig = res.rotation_dev_urad[k], res.rotation_sigma_urad[k]
    assert np.all(np.abs(est[:2] - rot[:2] * 1e7) < 5 * sig[:2] + 20), (est, sig)
    assert float(np.arccos(np.clip(res.axis_cam @ AXIS, -1, 1)) * 1e3) < 2.0
    with pytest.raises(ValueError):
        calibrate_stage_views(views, dets, CAM.K_array, CAM.dist_array, rotations="sometimes")


def test_rotations_at_ignores_insignificant_ones():
    pos = [0.0, 5.0, 10.0]
    dev = np.array([[0, 0, 0], [5, 100, 0], [10, 200, 0]], float)
    sig = np.full((3, 3), 10.0)
    R = rotations_at(pos, dev, sig, [0.0, 10.0])
    import cv2

    rv = cv2.Rodrigues(R[1])[0].ravel() * 1e6
    np.testing.assert_allclose(rv, [0, 200, 0], atol=1e-3)  # 10 urad < 3 sigma: dropped


def test_one_position_is_an_error():
    rng = np.random.default_rng(1)
    views, dets = _stage_views(rng, 1, [5.0], 0.1)
    with pytest.raises(CalibrationError, match=">= 2 stage positions"):
        calibrate_stage_views(views, dets, CAM.K_array, CAM.dist_array)
