"""Geometry of the virtual rig's renderer: image shifts, depth, projection and a ChArUco pose,
each checked against an independent computation (phase correlation, OpenCV)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from skimage.registration import phase_cross_correlation

from mbrig.formats.board import DEFAULT_BOARD
from mbrig.sim.scene.presets import board_pose_in_camera, make_scene
from mbrig.sim.scene.render import camera_rays, project_points, render, subsample_rays
from mbrig.sim.scene.model import CameraModel, Mount, Realism, Scene, SceneObject, TextureSpec


# --- an image-shift meter: phase correlation, refined ----------------------------------------


def _phase_slope(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Sub-pixel (x, y) with b(p) = a(p + s) from the slope of the cross-power spectrum's phase."""
    win = np.outer(np.hanning(a.shape[0]), np.hanning(a.shape[1]))
    fa = np.fft.fft2((a - a.mean()) * win)
    fb = np.fft.fft2((b - b.mean()) * win)
    cross = fb * np.conj(fa)
    fy = np.broadcast_to(np.fft.fftfreq(a.shape[0])[:, None], a.shape)
    fx = np.broadcast_to(np.fft.fftfreq(a.shape[1])[None, :], a.shape)
    sel = (np.abs(fx) < 0.2) & (np.abs(fy) < 0.2) & ((fx != 0) | (fy != 0))
    w = np.sqrt(np.abs(cross[sel]))
    A = np.stack([2 * np.pi * fx[sel], 2 * np.pi * fy[sel]], 1) * w[:, None]
    r, *_ = np.linalg.lstsq(A, np.angle(cross[sel]) * w, rcond=None)
    return r


def _fourier_shift(a: np.ndarray, s: np.ndarray) -> np.ndarray:
    """a(p + s) by Fourier interpolation of the mirror-extended (periodic) image."""
    h, w = a.shape
    p = np.concatenate([a, a[:, ::-1]], 1)
    p = np.concatenate([p, p[::-1, :]], 0)
    fy = np.fft.fftfreq(p.shape[0])[:, None]
    fx = np.fft.fftfreq(p.shape[1])[None, :]
    return np.fft.ifft2(np.fft.fft2(p) * np.exp(2j * np.pi * (fx * s[0] + fy * s[1]))).real[:h, :w]


def measure_shift_px(a: np.ndarray, b: np.ndarray, margin: int = 24) -> tuple[float, float]:
    """(sx, sy) with b(x, y) = a(x + sx, y + sy): phase correlation (skimage, upsampled), then
    phase-slope steps on ``a`` re-shifted by the estimate until the residual vanishes."""
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    s0, _, _ = phase_cross_correlation(a[margin:-margin, margin:-margin], b[margin:-margin, margin:-margin], upsample_factor=10)
    s = np.array([s0[1], s0[0]], np.float64)
    for _ in range(4):
        m = margin + int(np.ceil(np.abs(s).max()))
        s = s + _phase_slope(_fourier_shift(a, s)[m:-m, m:-m], b[m:-m, m:-m])
    return float(s[0]), float(s[1])


def test_shift_meter_recovers_a_known_shift():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.standard_normal((200, 260)), (0, 0), 2.0)
    for s in ((0.37, 0.0), (3.61, -0.25)):
        sx, sy = measure_shift_px(img, _fourier_shift(img, np.array(s)))
        assert abs(sx - s[0]) < 1e-3 and abs(sy - s[1]) < 1e-3


# --- the fronto-parallel plane -----------------------------------------------------------------

CAM = CameraModel.from_hfov(320, 240, 60.0)  # no distortion: a pure shift


def _plane_scene(z_m: float, texture: TextureSpec, camera: CameraModel = CAM, ss: int = 2) -> Scene:
    plane = SceneObject("rect", center_m=(0.0, 0.0, z_m), size_m=(40 * z_m, 40 * z_m), texture=texture)
    return Scene(objects=(plane,), camera=camera, realism=Realism.clean(ss))


@pytest.mark.parametrize("z_m", [0.5, 1.0, 2.0])
@pytest.mark.parametrize("texture", [TextureSpec(kind="noise", seed=1, tile_m=0.3), TextureSpec(kind="skimage", name="gravel", tile_m=0.5)],
                         ids=["noise", "gravel"])
def test_plane_shift_is_f_baseline_over_depth(z_m, texture):
    scene = _plane_scene(z_m, texture)
    ref = render(scene, 0.0).image.astype(np.float64).mean(axis=2)
    for baseline_mm in (2.0, 10.0):
        view = render(scene, baseline_mm).image.astype(np.float64).mean(axis=2)
        expected = CAM.fx * (baseline_mm / 1000.0) / z_m
        sx, sy = measure_shift_px(ref, view)  # a "right" view: content moved left
        assert abs(sx - expected) < 0.02, (sx, expected)
        assert abs(sy) < 0.02


def test_plane_shift_with_webcam_noise_and_jpeg():
    scene = _plane_scene(1.0, TextureSpec(kind="skimage", name="gravel", tile_m=0.5))
    scene = scene.with_realism(noise=True, jpeg_quality=92)
    ref = render(scene, 0.0, rng=1).image.astype(np.float64).mean(axis=2)
    view = render(scene, 10.0, rng=2).image.astype(np.float64).mean(axis=2)
    sx, _ = measure_shift_px(ref, view)
    assert abs(sx - CAM.fx * 0.010 / 1.0) < 0.05


def test_plane_depth_is_exact_everywhere_with_distortion():
    cam = CameraModel().scaled(320, 180)  # the rig's webcam: barrel distortion
    for z_m in (0.37, 1.3, 7.9):
        scene = _plane_scene(z_m, TextureSpec(kind="noise", seed=2, tile_m=0.2), camera=cam)
        for pos in (0.0, 2.0, 10.0):
            r = render(scene, pos)
            assert r.depth.dtype == np.float32 and r.depth.shape == (180, 320)
            assert np.max(np.abs(r.depth / z_m - 1.0)) < 1e-5
            assert np.all(r.object_index == 0)


def test_backdrop_depth_where_nothing_is_hit():
    small = SceneObject("rect", center_m=(0.0, 0.0, 1.0), size_m=(0.2, 0.2), texture=TextureSpec(kind="solid", color=(1, 0, 0)))
    scene = Scene(objects=(small,), camera=CAM, realism=Realism.clean(2), backdrop_depth_m=42.0)
    r = render(scene, 0.0)
    assert np.isfinite(r.depth).all()
    assert r.depth[0, 0] == np.float32(42.0) and r.object_index[0, 0] == -1
    assert abs(r.depth[120, 160] - 1.0) < 1e-6 and r.object_index[120, 160] == 0
    # the 0.2 m square at 1 m spans f * 0.2 px
    assert abs((r.object_index[120] == 0).sum() - CAM.fx * 0.2) <= 1.0
    # the red square is red, the backdrop is not
    assert r.image[120, 160, 0] > 150 and r.image[120, 160, 1] < 30


def test_tilted_plane_depth_matches_opencv_rays():
    """Depth of a tilted, rotated plane at every pixel centre vs rays from cv2.undistortPoints."""
    cam = CameraModel().scaled(320, 180)
    R = cv2.Rodrigues(np.array([0.5, -0.4, 0.2]))[0]
    plane = SceneObject("rect", center_m=(0.05, -0.02, 0.9), rotation_rvec=(0.5, -0.4, 0.2), size_m=(20.0, 20.0),
                        texture=TextureSpec(kind="noise", seed=3, tile_m=0.2))
    mount = Mount(rotation_rvec=(0.01, -0.02, 0.005), offset_m=(0.01, 0.0, 0.0))
    scene = Scene(objects=(plane,), camera=cam, mount=mount, realism=Realism.clean(1))
    pos = 7.0
    r = render(scene, pos)
    uu, vv = np.meshgrid(np.arange(cam.width, dtype=np.float64), np.arange(cam.height, dtype=np.float64))
    pts = np.stack([uu.ravel(), vv.ravel()], 1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    rays = cv2.undistortPoints(pts, cam.K, cam.dist, criteria=crit).reshape(-1, 2)
    d = np.concatenate([rays, np.ones((rays.shape[0], 1))], 1)
    R_cw, t_cw = scene.world_to_camera(pos)
    n_c = R_cw @ R[:, 2]
    c_c = R_cw @ np.array(plane.center_m) + t_cw
    depth = (n_c @ c_c) / (d @ n_c)
    # the renderer's actual precision is 1.55e-7 (float32 depth): 3e-7 catches a camera placed 0.01 mm off
    assert np.max(np.abs(r.depth.ravel() / depth - 1.0)) < 3e-7


def test_rays_reproject_through_opencv_distortion():
    cam = CameraModel()  # 1280x720, barrel
    xn, yn = camera_rays(cam)
    rows, cols = np.meshgrid(np.arange(0, 720, 37), np.arange(0, 1280, 53), indexing="ij")
    pts = np.stack([xn[rows, cols].ravel(), yn[rows, cols].ravel(), np.ones(rows.size)], 1)
    uv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    err = np.abs(uv.reshape(-1, 2) - np.stack([cols.ravel(), rows.ravel()], 1))
    assert err.max() < 2e-4
    pix = np.array([0, 1280 * 360 + 640, 1280 * 720 - 1])
    sx, sy = subsample_rays(cam, 2, pix)
    uv, _ = cv2.projectPoints(np.stack([sx, sy, np.ones_like(sx)], 1).astype(np.float64), np.zeros(3), np.zeros(3), cam.K, cam.dist)
    want = []
    for p in pix:
        r_, c_ = divmod(int(p), 1280)
        want += [(c_ + ox, r_ + oy) for oy in (-0.25, 0.25) for ox in (-0.25, 0.25)]
    assert np.abs(uv.reshape(-1, 2) - np.array(want)).max() < 2e-4


def test_mount_moves_the_camera_along_the_stage_axis():
    axis = np.array([1.0, 0.02, -0.01])
    scene = Scene(camera=CAM, mount=Mount(rotation_rvec=(0.0, 0.03, 0.0), offset_m=(0.1, 0.0, 0.0), axis=tuple(axis)))
    c10 = scene.camera_center_m(10.0)
    np.testing.assert_allclose(c10, [0.1, 0, 0] + 0.010 * axis / np.linalg.norm(axis), atol=1e-12)
    # a world point in front projects through cv2 with the mount's rotation
    uv = project_points(scene, 0.0, np.array([[0.1, 0.0, 1.0]]))[0]
    assert abs(uv[0] - (CAM.cx - CAM.fx * math.tan(0.03))) < 1e-6  # camera yawed right: point moves left
    a = scene.stage_axis_in_camera()
    R = cv2.Rodrigues(np.array([0.0, 0.03, 0.0]))[0]
    np.testing.assert_allclose(a, R.T @ (axis / np.linalg.norm(axis)), atol=1e-12)


def test_ideal_mount_gives_rectified_views():
    scene = make_scene("small-objects", seed=4).with_ideal_mount().with_resolution(640, 360)
    rng = np.random.default_rng(1)
    pts = np.stack([rng.uniform(-0.3, 0.3, 20), rng.uniform(-0.2, 0.2, 20), rng.uniform(0.2, 2.0, 20)], 1)
    uv0 = project_points(scene, 0.0, pts)
    for b_mm in (2.0, 10.0):
        uvb = project_points(scene, b_mm, pts)
        np.testing.assert_allclose(uvb[:, 1], uv0[:, 1], atol=1e-9)  # same rows
        np.testing.assert_allclose(uv0[:, 0] - uvb[:, 0], scene.camera.fx * b_mm / 1000 / pts[:, 2], atol=1e-9)
    # the rig itself is not rectified: its mount rotation moves rows a little
    rig = make_scene("small-objects", seed=4).with_resolution(640, 360)
    assert np.abs(project_points(rig, 10.0, pts)[:, 1] - project_points(rig, 0.0, pts)[:, 1]).max() > 1e-3


def _warp_right_to_left(L, R, f_px: float, baseline_mm: float, scale: float = 1.0):
    """R's image and depth sampled at x - scale * f B / Z(L): what L sees, if the depth is right."""
    h, w = L.depth.shape
    xx, yy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    xr = (xx - scale * f_px * (baseline_mm / 1000.0) / L.depth).astype(np.float32)
    img = cv2.remap(R.image.astype(np.float32), xr, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    depth = cv2.remap(R.depth, xr, yy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=-1)
    same = cv2.remap(R.object_index.astype(np.float32), xr, yy, cv2.INTER_NEAREST, borderValue=-2) == L.object_index
    boundary = cv2.Laplacian(L.object_index.astype(np.float32), cv2.CV_32F) != 0
    near_boundary = cv2.dilate(boundary.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    valid = (img[:, :, 0] >= 0) & same & (L.object_index >= 0) & ~near_boundary
    return img, depth, valid


# the small-objects baseline is 4x the rig's 10 mm: its scenes are mostly the far wall and table, whose
# disparities at 320x180 (1.5-4 px) a 3 % error moves too little to show above the texture's sampling
@pytest.mark.parametrize("preset, baseline_mm, seed", [("small-objects", 40.0, 1), ("street", 540.0, 2)])
def test_views_of_a_preset_agree_through_their_depth(preset, baseline_mm, seed):
    """Ideal mount: R warped by L's exact depth (disparity f B / Z) reproduces L (Lambertian
    scenes look the same from both views), and a 3 % wrong disparity does visibly worse."""
    scene = make_scene(preset, seed=seed, width=320, height=180, ideal=True).with_realism(noise=False, jpeg_quality=None, vignetting=0.0)
    L, R = render(scene, 0.0), render(scene, baseline_mm)
    f = scene.camera.fx
    img, depth, valid = _warp_right_to_left(L, R, f, baseline_mm)
    assert valid.mean() > 0.35
    rel = np.abs(depth[valid] / L.depth[valid] - 1.0)
    assert np.percentile(rel, 90) < 1e-3  # depth along the optical axis does not change with x
    err = np.abs(img - L.image.astype(np.float32))[valid].mean()
    assert err < 3.0  # DN
    for wrong in (0.97, 1.03):
        img_w, _, valid_w = _warp_right_to_left(L, R, f, baseline_mm, wrong)
        assert err < 0.85 * np.abs(img_w - L.image.astype(np.float32))[valid_w].mean()


@pytest.mark.parametrize("kind", ["box", "sphere", "cylinder"])
def test_primitive_front_depth_on_the_axis(kind):
    tex = TextureSpec(kind="noise", seed=5, tile_m=0.05)
    if kind == "box":
        obj = SceneObject("box", center_m=(0.0, 0.0, 0.8), size_m=(0.2, 0.2, 0.3), texture=tex)
        want = 0.8 - 0.15
    elif kind == "sphere":
        obj = SceneObject("sphere", center_m=(0.0, 0.0, 0.8), radius_m=0.1, texture=tex)
        want = 0.7
    else:  # axis vertical (local z -> world y)
        obj = SceneObject("cylinder", center_m=(0.0, 0.0, 0.8), rotation_rvec=(math.pi / 2, 0, 0), radius_m=0.05, height_m=0.3, texture=tex)
        want = 0.75
    cam = CameraModel.from_hfov(321, 241, 60.0)  # a pixel centre on the optical axis
    scene = Scene(objects=(obj,), camera=cam, realism=Realism.clean(2), backdrop_depth_m=5.0)
    r = render(scene, 0.0)
    assert abs(r.depth[120, 160] - want) < 1e-5 * want
    assert r.object_index[120, 160] == 0 and r.object_index[0, 0] == -1
    if kind == "box":  # the front face spans f * 0.2 / z px on the centre row
        assert abs((r.object_index[120] == 0).sum() - 2 * cam.fx * 0.1 / want) <= 1.0


# --- ChArUco --------------------------------------------------------------------------------


@pytest.mark.timeout(60)
@pytest.mark.parametrize("seed", [0, 4, 6])  # tilted 32, 44 and 42 degrees
def test_charuco_board_pose_recovered_by_opencv(seed):
    scene = make_scene("charuco", seed=seed)  # the rig's 1280x720 webcam, noise and MJPG
    r = render(scene, 0.0)
    grey = cv2.cvtColor(r.image, cv2.COLOR_RGB2GRAY)
    corners, ids, _, _ = cv2.aruco.CharucoDetector(DEFAULT_BOARD.cv_board()).detectBoard(grey)
    assert ids is not None and len(ids) >= 30
    obj = DEFAULT_BOARD.chessboard_corners_m()[ids.ravel()]
    ok, rvec, tvec = cv2.solvePnP(obj, corners.reshape(-1, 2), scene.camera.K, scene.camera.dist)
    assert ok
    rvec_true, tvec_true = board_pose_in_camera(scene, 0.0)
    assert np.linalg.norm(tvec.ravel() - tvec_true) * 1000 < 0.5
    R_est, R_true = cv2.Rodrigues(rvec)[0], cv2.Rodrigues(rvec_true)[0]
    angle_deg = math.degrees(math.acos(np.clip((np.trace(R_est.T @ R_true) - 1) / 2, -1, 1)))
    assert angle_deg < 0.1
