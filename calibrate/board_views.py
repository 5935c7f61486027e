"""Synthetic board views with known truth, for tests and benchmarks.

Two levels: :func:`project_board` gives exact corner projections (plus Gaussian noise) of a
board at a pose, for the numeric pipeline; :func:`render_board` renders the board's picture
through a distorting pinhole camera (inverse mapping with ``cv2.undistortPoints`` and
``cv2.remap``, 2x supersampled) for the detection pipeline. The virtual rig of
``mbrig.sim`` is the full simulator; these are the calibration package's own
fixtures and are independent of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from mbrig.calibrate.detect import Detection
from mbrig.formats.board import BoardSpec
from mbrig.formats.rigfile import Rig

__all__ = ["noise_texture", "render_texture", "TexturedPlane", "default_camera", "random_board_poses", "project_board", "render_board", "stage_pose"]


def default_camera(size: tuple[int, int] = (640, 480)) -> Rig:
    """The synthetic sessions' true camera, a :class:`~mbrig.formats.rigfile.Rig` of the camera alone: fx 0.95
    of the width, fy 0.2 % more, the principal point a few px off centre, mild barrel distortion."""
    w, h = size
    f = 0.95 * w
    K = np.array([[f, 0, w / 2 + 3.7], [0, f * 1.002, h / 2 - 2.9], [0, 0, 1]], dtype=np.float64)
    dist = np.array([-0.12, 0.08, 0.0004, -0.0003, 0.0], dtype=np.float64)
    return Rig.from_camera(K, dist, size)


def _rotation(rx: float, ry: float, rz: float) -> np.ndarray:
    return cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))[0]


def random_board_poses(
    board: BoardSpec, camera: Rig, n: int, rng: np.random.Generator, tilt_deg: float = 35.0, fill: float = 0.55
) -> list[tuple[np.ndarray, np.ndarray]]:
    """``n`` (rvec, tvec) board-to-camera poses, board tilted up to ``tilt_deg``, spread over the image.

    The board's centre is placed on a random pixel ray at a distance where it covers about
    ``fill`` of the image width.
    """

    w, h = camera.size
    bw, bh = board.size_m
    fx = camera.K_array[0, 0]
    poses = []
    for _ in range(n):
        R = _rotation(np.deg2rad(rng.uniform(-tilt_deg, tilt_deg)), np.deg2rad(rng.uniform(-tilt_deg, tilt_deg)), np.deg2rad(rng.uniform(-20, 20)))
        dist_m = fx * bw / (fill * w) * rng.uniform(0.8, 1.25)
        u = rng.uniform(0.3, 0.7) * w
        v = rng.uniform(0.3, 0.7) * h
        ray = np.linalg.solve(camera.K_array, np.array([u, v, 1.0]))
        centre = ray / ray[2] * dist_m
        t = centre - R @ np.array([bw / 2, bh / 2, 0.0])
        poses.append((cv2.Rodrigues(R)[0].ravel(), t))
    return poses


def project_board(
    board: BoardSpec,
    camera: Rig,
    rvec: np.ndarray,
    tvec: np.ndarray,
    noise_px: float = 0.0,
    rng: np.random.Generator | None = None,
    source: str = "<synthetic>",
    margin_px: float = 2.0,
) -> Detection:
    """The board's inner corners projected at a pose, with Gaussian noise (sigma ``noise_px`` per axis).

    Corners behind the camera or outside the image (less ``margin_px``) are left out.
    """

    obj = board.chessboard_corners_m()
    ids = np.arange(len(obj), dtype=np.int32)
    R = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    z = (obj @ R.T + np.asarray(tvec).reshape(1, 3))[:, 2]
    img, _ = cv2.projectPoints(obj, np.asarray(rvec, np.float64), np.asarray(tvec, np.float64), camera.K_array, camera.dist_array)
    img = img.reshape(-1, 2)
    if noise_px > 0:
        rng = rng or np.random.default_rng(0)
        img = img + rng.normal(0.0, noise_px, img.shape)
    w, h = camera.size
    keep = (z > 0) & (img[:, 0] >= margin_px) & (img[:, 0] <= w - 1 - margin_px) & (img[:, 1] >= margin_px) & (img[:, 1] <= h - 1 - margin_px)
    return Detection(source, camera.size, ids[keep], img[keep], obj[keep], 0)


_RAY_CACHE: dict[bytes, np.ndarray] = {}


def _camera_rays(camera: Rig, s: int) -> np.ndarray:
    """Normalised rays (x, y, 1) of each supersampled pixel, (h*s*w*s, 3); cached per camera."""

    key = camera.K_array.tobytes() + camera.dist_array.tobytes() + repr((camera.size, s)).encode()
    if key not in _RAY_CACHE:
        w, h = camera.size
        us, vs = np.meshgrid((np.arange(w * s) + 0.5) / s - 0.5, (np.arange(h * s) + 0.5) / s - 0.5)
        pix = np.stack([us.ravel(), vs.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6)
        norm = cv2.undistortPoints(pix, camera.K_array, camera.dist_array, None, None, None, crit).reshape(-1, 2)
        if len(_RAY_CACHE) > 4:
            _RAY_CACHE.clear()
        _RAY_CACHE[key] = np.concatenate([norm, np.ones((len(norm), 1))], axis=1).astype(np.float32)
    return _RAY_CACHE[key]


@dataclass(frozen=True, eq=False)
class TexturedPlane:
    """A picture on the plane z = 0 of its frame, for :func:`render_texture`.

    ``texture``: grey (h, w) or BGR (h, w, 3) uint8; ``px_per_m``: texture pixels per metre of the
    plane; ``origin_px``: the texture pixel (u, v) at the frame's origin, so that the point (x, y, 0)
    m is texture pixel (x * px_per_m + origin_px[0], y * px_per_m + origin_px[1]).
    """

    texture: np.ndarray
    px_per_m: float
    origin_px: tuple[float, float] = (0.0, 0.0)


def render_texture(
    plane: TexturedPlane,
    camera: Rig,
    rvec: np.ndarray,
    tvec: np.ndarray,
    background: int = 110,
    supersample: int = 2,
    with_depth: bool = True,
) -> tuple[np.ndarray, np.ndarray | None]:
    """A textured plane seen at a pose (plane frame to camera): (image uint8, z-depth float32 m or None).

    The image has the texture's channels, ``background`` (grey level) where the plane is not
    seen, ``supersample`` squared samples per pixel. Depth is along the optical axis through each
    pixel centre, inf where the plane is not seen.
    """

    texture, px_per_m, origin_px = plane.texture, plane.px_per_m, plane.origin_px
    w, h = camera.size
    s = supersample
    tex = texture.astype(np.float32)
    d = _camera_rays(camera, s)
    R = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))[0]
    t = np.asarray(tvec, dtype=np.float64).reshape(3)
    n = R[:, 2]
    # board coordinates of the hit: R^T (lam d - t) = lam (d R) - R^T t, all in float32
    dR = d @ R.astype(np.float32)
    denom = dR[:, 2]
    safe = np.abs(denom) > 1e-9
    lam = np.where(safe, np.float32(n @ t) / np.where(safe, denom, np.float32(1.0)), np.float32(-1.0))
    Rt = (R.T @ t).astype(np.float32)
    mx = ((lam * dR[:, 0] - Rt[0]) * np.float32(px_per_m) + np.float32(origin_px[0] - 0.5)).astype(np.float32)
    my = ((lam * dR[:, 1] - Rt[1]) * np.float32(px_per_m) + np.float32(origin_px[1] - 0.5)).astype(np.float32)
    bad = lam <= 0
    mx[bad] = -1e6
    my[bad] = -1e6
    shape = (h * s, w * s)
    bv = float(background) if tex.ndim == 2 else (float(background),) * 3
    out = cv2.remap(tex, mx.reshape(shape), my.reshape(shape), cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=bv)
    if s > 1:
        out = cv2.resize(out, (w, h), interpolation=cv2.INTER_AREA)
    depth = None
    if with_depth:
        # depth along the optical axis of the ray through each pixel centre
        centre = _camera_rays(camera, 1).astype(np.float64)
        dc = centre @ n
        okd = np.abs(dc) > 1e-12
        lam_c = np.where(okd, (n @ t) / np.where(okd, dc, 1.0), -1.0)
        Xc = (centre * lam_c[:, None] - t) @ R
        uc, vc = Xc[:, 0] * px_per_m + origin_px[0], Xc[:, 1] * px_per_m + origin_px[1]
        ok = (lam_c > 0) & (uc >= 0) & (vc >= 0) & (uc <= tex.shape[1]) & (vc <= tex.shape[0])
        depth = np.where(ok, lam_c, np.inf).reshape(h, w).astype(np.float32)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8), depth


def render_board(
    board: BoardSpec,
    camera: Rig,
    rvec: np.ndarray,
    tvec: np.ndarray,
    px_per_square: int = 48,
    background: int = 110,
    supersample: int = 2,
) -> np.ndarray:
    """A grey uint8 (h, w) picture of the board (with a one-square white margin) at the pose."""
    tex = board.image(px_per_square, margin_px=px_per_square)
    plane = TexturedPlane(tex, px_per_square / board.square_m, (px_per_square, px_per_square))
    img, _ = render_texture(plane, camera, rvec, tvec, background, supersample, with_depth=False)
    return img


def stage_pose(
    rvec: np.ndarray, tvec: np.ndarray, position_mm: float, axis_cam: np.ndarray, scale: float = 1.0, rot_dev: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The board pose seen from the camera moved by ``position_mm`` along unit ``axis_cam``.

    The camera centre moves by ``scale * position_mm`` mm along the axis (expressed in the
    camera frame at position 0); ``rot_dev`` (rotation vector, rad) is an extra camera rotation.
    """

    R = cv2.Rodrigues(np.asarray(rvec, np.float64))[0]
    t = np.asarray(tvec, np.float64).reshape(3) - scale * position_mm * 1e-3 * np.asarray(axis_cam, np.float64)
    if rot_dev is not None:
        dR = cv2.Rodrigues(np.asarray(rot_dev, np.float64))[0]
        R = dR @ R
        t = dR @ t
    return cv2.Rodrigues(R)[0].ravel(), t


def noise_texture(rng: np.random.Generator, size: tuple[int, int] = (1024, 768)) -> np.ndarray:
    """A BGR uint8 multi-scale noise texture (good for feature matching)."""

    w, h = size
    acc = np.zeros((h, w, 3), np.float32)
    for cell, weight in ((4, 0.35), (16, 0.35), (64, 0.3)):
        small = rng.uniform(0, 255, (max(2, h // cell), max(2, w // cell), 3)).astype(np.float32)
        acc += weight * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(acc, 0, 255).astype(np.uint8)
