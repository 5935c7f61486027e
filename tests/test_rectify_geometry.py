"""Rectification geometry: horizontal epipolar lines, R views to the right, mirroring, depth."""

from __future__ import annotations

import numpy as np
import pytest

from mbrig.calibrate.board_views import default_camera, project_board, random_board_poses, stage_pose
from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.intrinsics import calibrate_detections
from mbrig.calibrate.rectify import compute_rectification, depth_factor_map, float_maps, rectify_points, view_maps
from mbrig.calibrate.rectify_session import Rectifier, check_board_views
from mbrig.calibrate.stage_axis import StageView, calibrate_stage_views
from mbrig.formats.board import BoardSpec

BOARD = BoardSpec()
CAM = default_camera((640, 480))
PLAN = [0.0, 2.0, 10.0]


def _views(axis, rng, noise=0.0, rot_dev=None, n=1):
    """Board corners seen from the plan's three positions, for ``n`` board poses."""
    out = []
    for r, t in random_board_poses(BOARD, CAM, n, rng, tilt_deg=25.0):
        views = []
        for i, p in enumerate(PLAN):
            dev = None if rot_dev is None else rot_dev[i]
            rr, tt = stage_pose(r, t, p, axis, 1.0, dev)
            views.append((i, project_board(BOARD, CAM, rr, tt, noise, rng)))
        out.append(views)
    return out


def _centres(axis):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    return [np.asarray(p) * a for p in PLAN]


@pytest.mark.parametrize("direction", [+1, -1])
def test_exact_calibration_gives_zero_dy_and_positive_disparity(direction):
    axis = direction * np.array([0.995, 0.06, 0.08])
    rect = compute_rectification(CAM, _centres(axis))
    assert rect.mirrored == (direction < 0)
    rng = np.random.default_rng(2)
    for views in _views(axis, rng, n=3):
        stats = check_board_views(rect, views)
        assert stats["dy_rms_px"] < 1e-3 and stats["n"] > 50
        pts = {i: rectify_points(rect, i, d.corners_px) for i, d in views}
        ids = [set(d.ids.tolist()) for _, d in views]
        common = sorted(ids[0] & ids[1] & ids[2])
        idx = [{int(k): n for n, k in enumerate(d.ids)} for _, d in views]
        xL = np.array([pts[0][idx[0][k], 0] for k in common])
        x1 = np.array([pts[1][idx[1][k], 0] for k in common])
        x2 = np.array([pts[2][idx[2][k], 0] for k in common])
        d1, d2 = xL - x1, xL - x2
        assert np.all(d1 > 0) and np.all(d2 > 0)  # x_R = x_L - disp, disp > 0
        np.testing.assert_allclose(d2 / d1, 5.0, rtol=1e-4)  # disparity proportional to baseline
    assert rect.baselines_mm[0] == pytest.approx(2.0) and rect.baselines_mm[1] == pytest.approx(10.0)


def test_view_rotation_compensation():
    axis = np.array([1.0, 0.0, 0.0])
    devs = [np.zeros(3), np.array([2e-3, -1e-3, 3e-3]), np.array([-1e-3, 2e-3, -2e-3])]
    import cv2

    Rs = [cv2.Rodrigues(d)[0] for d in devs]
    rng = np.random.default_rng(3)
    views = _views(axis, rng, rot_dev=devs)[0]
    plain = compute_rectification(CAM, _centres(axis))
    comp = compute_rectification(CAM, _centres(axis), view_rotations=Rs)
    assert check_board_views(plain, views)["dy_rms_px"] > 0.5
    assert check_board_views(comp, views)["dy_rms_px"] < 1e-3


def test_maps_agree_with_points_and_mirror():
    axis = np.array([-1.0, 0.02, 0.0])
    rect = compute_rectification(CAM, _centres(axis))
    assert rect.mirrored
    m1, m2 = float_maps(rect, 1)
    # a rectified pixel's source, pushed through rectify_points, lands back on that pixel
    for u, v in ((100, 50), (320, 240), (600, 400)):
        src = np.array([[m1[v, u], m2[v, u]]])
        back = rectify_points(rect, 1, src)[0]
        np.testing.assert_allclose(back, [u, v], atol=0.02)
    fm1, fm2 = view_maps(rect, 1)
    assert fm1.dtype == np.int16 and fm1.shape == (480, 640, 2)


def test_held_out_views_after_noisy_calibration():
    """Calibrate intrinsics and stage with 0.2 px noise, then check dy on new, exact views."""
    rng = np.random.default_rng(31)
    dets = [project_board(BOARD, CAM, r, t, 0.2, rng) for r, t in random_board_poses(BOARD, CAM, 40, rng)]
    intr = calibrate_detections(dets)
    axis = np.array([0.998, 0.03, -0.05])
    axis /= np.linalg.norm(axis)
    sviews, sdets = [], []
    for c, (r, t) in enumerate(random_board_poses(BOARD, CAM, 4, rng, tilt_deg=30.0, fill=0.8)):
        for p in np.arange(0, 11, 1.0):
            rr, tt = stage_pose(r, t, p, axis, 1.0)
            sdets.append(project_board(BOARD, CAM, rr, tt, 0.2, rng))
            sviews.append(StageView(c, "", p, p))
    stage = calibrate_stage_views(sviews, sdets, intr.K, intr.dist)
    rect = compute_rectification(intr.camera, stage.camera_centres_mm(PLAN), stage.view_rotations(PLAN))
    dys = []
    for views in _views(axis, np.random.default_rng(99), n=6):  # held out: new poses, no noise
        s = check_board_views(rect, views)
        dys.append(s["dy_rms_px"] ** 2 * s["n"])
    n = sum(check_board_views(rect, v)["n"] for v in _views(axis, np.random.default_rng(99), n=6))
    rms = float(np.sqrt(sum(dys) / n))
    assert rms <= 0.15, rms


def test_depth_factor_and_remap_keep_the_plane():
    """Rectified z-depth of a plane: back-projected, every valid pixel lies on the plane."""
    from mbrig.calibrate.board_views import TexturedPlane, noise_texture, render_texture

    axis = np.array([0.99, 0.05, 0.1])
    rect = compute_rectification(CAM, _centres(axis))
    import cv2

    R = cv2.Rodrigues(np.array([0.2, -0.3, 0.0]))[0]
    t = np.array([-0.6, -0.45, 0.9])
    tex = noise_texture(np.random.default_rng(0), (256, 192))
    _, depth = render_texture(TexturedPlane(tex, 200.0, (0.0, 0.0)), CAM, cv2.Rodrigues(R)[0].ravel(), t)
    depth = np.where(np.isfinite(depth), depth, 0).astype(np.float32)
    mm = Rectifier(rect).remap_depth_mm(depth)
    v, u = np.nonzero(mm)
    assert len(u) > 1000
    Z = mm[v, u] / 1000.0
    d = np.stack([u, v, np.ones_like(u)], axis=1).astype(float) @ np.linalg.inv(rect.K_rect_unmirrored).T
    X_rect = d * Z[:, None]
    X_L = X_rect @ rect.R_rect_array  # R_rect^T X
    n = R[:, 2]
    dist_to_plane = X_L @ n - n @ t
    # nearest-neighbour sampling moves a pixel by up to half a pixel on a slanted plane
    assert np.percentile(np.abs(dist_to_plane), 95) < 0.004
    f = depth_factor_map(rect)
    assert f.shape == (480, 640) and 0.9 < f.min() < 0.99 and 1.01 < f.max() < 1.1  # the ~0.1 rad rotation


def test_degenerate_plans_are_errors():
    with pytest.raises(CalibrationError, match="coincide"):
        compute_rectification(CAM, [[0, 0, 0], [0, 0, 0]])
    with pytest.raises(CalibrationError, match="at least two"):
        compute_rectification(CAM, [[0, 0, 0]])


@pytest.mark.parametrize("direction", [+1, -1])
def test_rectified_images_shift_left_by_the_disparity(direction):
    """Images of a fronto-parallel plane at Z: R_k = L shifted left by fx_rect * b_k / Z."""
    import cv2

    from mbrig.calibrate.board_views import TexturedPlane, noise_texture, render_texture

    axis = direction * np.array([0.998, 0.04, 0.05])
    axis /= np.linalg.norm(axis)
    rect = compute_rectification(CAM, _centres(axis))
    assert rect.mirrored == (direction < 0)
    Z = 0.8
    tex = noise_texture(np.random.default_rng(4), (900, 700))
    ppm = 900 / 1.2
    # the plane is fronto-parallel in the rectified frame: normal = R_rect^T e_z in the L frame
    R_plane = rect.R_rect_array.T
    centre_L = rect.R_rect_array.T @ np.array([0.0, 0.0, Z])
    t = centre_L - R_plane @ np.array([0.6, 700 / ppm / 2, 0.0])
    rv = cv2.Rodrigues(R_plane)[0].ravel()
    rectifier = Rectifier(rect)
    views = []
    for i, p in enumerate(PLAN):
        rr, tt = stage_pose(rv, t, p, axis, 1.0)
        img, _ = render_texture(TexturedPlane(tex, ppm, (0.0, 0.0)), CAM, rr, tt)
        views.append(cv2.cvtColor(rectifier.remap(i, img), cv2.COLOR_BGR2GRAY).astype(np.float32)[120:360, 160:480])
    fx = rect.K_rect_array[0, 0]
    for i in (1, 2):
        warp = np.eye(2, 3, dtype=np.float32)
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 200, 1e-6)
        _, warp = cv2.findTransformECC(views[0], views[i], warp, cv2.MOTION_TRANSLATION, crit, None, 5)
        # ECC: views[i](x + w) = views[0](x); a point at x in L is at x - disp in R, so w = -disp
        disp, dy = -float(warp[0, 2]), -float(warp[1, 2])
        expected = fx * PLAN[i] * 1e-3 / Z
        assert disp == pytest.approx(expected, abs=0.02), (i, disp, expected)
        assert abs(dy) < 0.02


def test_maps_of_a_rig_without_rectification_are_one_clear_error():
    with pytest.raises(CalibrationError, match="no camera or no rectification"):
        view_maps(CAM, 0)  # a camera alone
    with pytest.raises(CalibrationError, match="no camera or no rectification"):
        rectify_points(CAM, 0, np.zeros((1, 2)))
