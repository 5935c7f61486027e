"""Rays of the virtual camera: the exact inverse of the OpenCV distortion model.

A pixel centre ``(u, v)`` casts the ray ``(x_n, y_n, 1)`` (camera frame) with
``cv2.projectPoints((x_n, y_n, 1)) == (u, v)``: ``cv2.undistortPoints`` gives the start, Newton
steps on the OpenCV model (k1, k2, p1, p2, k3) refine it in float64 to ~1e-12.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from mbrig.sim.scene.model import CameraModel

__all__ = ["camera_rays", "subsample_rays", "distort_normalized", "undistort_normalized"]


def distort_normalized(x: np.ndarray, y: np.ndarray, cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """The OpenCV distortion of normalised coordinates (what cv2.projectPoints applies)."""
    r2 = x * x + y * y
    radial = 1.0 + r2 * (cam.k1 + r2 * (cam.k2 + r2 * cam.k3))
    xd = x * radial + 2.0 * cam.p1 * x * y + cam.p2 * (r2 + 2.0 * x * x)
    yd = y * radial + cam.p1 * (r2 + 2.0 * y * y) + 2.0 * cam.p2 * x * y
    return xd, yd


def _newton_undistort(
    xd: np.ndarray, yd: np.ndarray, x: np.ndarray, y: np.ndarray, cam: CameraModel, steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """Newton steps on distort(x, y) = (xd, yd) from the start ``(x, y)`` (float64)."""
    k1, k2, k3, p1, p2 = cam.k1, cam.k2, cam.k3, cam.p1, cam.p2
    for _ in range(steps):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
        fx, fy = distort_normalized(x, y, cam)
        ex, ey = fx - xd, fy - yd
        j11 = radial + 2.0 * x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        j12 = 2.0 * x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        j22 = radial + 2.0 * y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        det = j11 * j22 - j12 * j12
        x = x - (j22 * ex - j12 * ey) / det
        y = y - (-j12 * ex + j11 * ey) / det
    return x, y


def undistort_normalized(xd: np.ndarray, yd: np.ndarray, cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Invert the OpenCV distortion (float64, to ~1e-12): cv2 start, then Newton steps."""
    if not cam.has_distortion:
        return xd, yd
    pts = np.stack([xd.ravel(), yd.ravel()], axis=1).reshape(-1, 1, 2)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-10)
    und = cv2.undistortPoints(pts, np.eye(3), cam.dist, criteria=criteria).reshape(-1, 2)
    x = und[:, 0].astype(np.float64).reshape(xd.shape)
    y = und[:, 1].astype(np.float64).reshape(xd.shape)
    return _newton_undistort(xd, yd, x, y, cam, 3)


@functools.lru_cache(maxsize=6)
def _camera_rays64(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    u = np.arange(cam.width, dtype=np.float64)[None, :]
    v = np.arange(cam.height, dtype=np.float64)[:, None]
    u, v = np.broadcast_arrays(u, v)
    x, y = undistort_normalized((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, cam)
    return np.ascontiguousarray(x), np.ascontiguousarray(y)


@functools.lru_cache(maxsize=6)
def camera_rays(cam: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """Normalised ray coordinates ``(x_n, y_n)`` of the pixel centres, (H, W) float32, cached:
    ``cv2.projectPoints`` of ``(x_n, y_n, 1)`` gives back the pixel."""
    x, y = _camera_rays64(cam)
    x, y = x.astype(np.float32), y.astype(np.float32)
    x.setflags(write=False)
    y.setflags(write=False)
    return x, y


def subsample_rays(cam: CameraModel, ss: int, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rays of the ss x ss sub-sample centres of the given flat pixel indices: (N*ss*ss,) each."""
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    oy, ox = (a.ravel() for a in np.meshgrid(offs, offs, indexing="ij"))
    row, col = np.divmod(pixels, cam.width)
    u = (col[:, None] + ox[None, :]).ravel()
    v = (row[:, None] + oy[None, :]).ravel()
    xd, yd = (u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy
    if cam.has_distortion:
        x0, y0 = _camera_rays64(cam)
        start_x = np.repeat(x0.ravel()[pixels], ss * ss) + (xd - np.repeat(((col - cam.cx) / cam.fx), ss * ss))
        start_y = np.repeat(y0.ravel()[pixels], ss * ss) + (yd - np.repeat(((row - cam.cy) / cam.fy), ss * ss))
        xd, yd = _newton_undistort(xd, yd, start_x, start_y, cam, 3)
    return xd.astype(np.float32), yd.astype(np.float32)
