"""Three-view rectification for collinear camera centres, and its checks.

One rectifying rotation ``R_rect`` puts the new x-axis along the stage axis (from
``cv2.stereoRectify(K, D, K, D, size, I, -C_last, flags=CALIB_ZERO_DISPARITY)`` with R = I;
rectify3Collinear is not exposed in OpenCV 5's Python) and one ``K_rect`` serves every view
(``alpha`` 0 crops to valid pixels, 1 keeps all). View i, whose camera is rotated by R_i
relative to L, is remapped with ``R_rect @ R_i.T``. When the stage moves the camera to the left
in the rectified frame, every view is mirrored left-right (recorded as ``mirrored``) so that
R1 and R2 always lie to the right of L: a point at column x in L appears at x - disp_px.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from mbrig.calibrate.errors import CalibrationError
from mbrig.formats.rectified import VIEW_NAMES
from mbrig.formats.rigfile import RIG_FILE, Rig

__all__ = ["float_maps", "compute_rectification", "require_rectification", "rectify_points", "view_maps", "depth_factor_map", "VIEW_NAMES"]

log = logging.getLogger(__name__)


def compute_rectification(
    rig: Rig,
    camera_centres_mm: Sequence[Sequence[float]],
    view_rotations: Sequence[np.ndarray] | None = None,
    alpha: float = 0.0,
    rect_size: tuple[int, int] | None = None,
) -> Rig:
    """``rig`` (its camera: ``K``, ``dist``, ``size``) with the common rectification of views whose
    centres (camera frame of L, mm) are collinear: ``R_rect``, ``K_rect``, ``rect_size``,
    ``mirrored``, ``alpha``, the ``camera_centres_mm`` (relative to L) and ``view_rotations`` (R_i,
    the identity where not given), and ``baselines_mm`` (R1, R2, ...: each view's distance from L
    along the rectified x-axis; :func:`mbrig.calibrate.pipeline.rig_with_stage` puts the stage fit's
    measured ones in their place)."""

    C = np.asarray(camera_centres_mm, dtype=np.float64).reshape(-1, 3)
    if len(C) < 2:
        raise CalibrationError("rectification needs at least two views")
    C = C - C[0]
    far = int(np.argmax(np.linalg.norm(C, axis=1)))
    if np.linalg.norm(C[far]) <= 0:
        raise CalibrationError("all camera centres coincide: the capture plan has no baseline")
    K, dist, size = rig.K_array, rig.dist_array, tuple(rig.size)
    rect_size = tuple(rect_size or size)
    T = -C[far] * 1e-3
    R1, _R2, P1, _P2, _Q, _roi1, _roi2 = cv2.stereoRectify(
        K, dist, K, dist, tuple(size), np.eye(3), T.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=float(alpha), newImageSize=rect_size
    )
    R_rect = np.asarray(R1, dtype=np.float64)
    K_rect = np.asarray(P1[:3, :3], dtype=np.float64)
    x_in_rect = (C @ R_rect.T)[:, 0]
    mirrored = bool(x_in_rect[far] < 0)
    if mirrored:
        K_rect = K_rect.copy()
        K_rect[0, 2] = rect_size[0] - 1 - K_rect[0, 2]
    rots = tuple(np.asarray(R, np.float64) for R in view_rotations) if view_rotations is not None else tuple(np.eye(3) for _ in C)
    if len(rots) != len(C):
        raise ValueError("one view rotation per camera centre")
    return rig.with_(camera_centres_mm=C.tolist(), view_rotations=[R.tolist() for R in rots],
                     baselines_mm=[float(abs(x)) for x in x_in_rect[1:]], R_rect=R_rect.tolist(), K_rect=K_rect.tolist(),
                     rect_size=tuple(int(v) for v in rect_size), mirrored=mirrored, alpha=float(alpha))


def require_rectification(rig: Rig, rig_path: str | os.PathLike[str] | None = None, session: str | os.PathLike[str] | None = None) -> Rig:
    """``rig`` itself when it holds a rectification and a stage calibration (``mbrig calibrate
    stage`` has run), else a :class:`CalibrationError` saying what to run.

    ``rig_path`` and ``session`` (where known) go into the error message's command.
    """
    if not rig.has_rectification or not rig.has_stage:
        raise CalibrationError(_no_stage_message(rig_path, session))
    return rig


def _rectified(rig: Rig) -> Rig:
    """``rig`` when it holds a camera and a rectification (what the maps need), else a CalibrationError."""
    if not rig.has_rectification or rig.K is None or rig.dist is None:
        raise CalibrationError("the rig has no camera or no rectification (R_rect, K_rect, rect_size): build it with "
                               "compute_rectification or read a rig.json that `mbrig calibrate stage` wrote")
    return rig


def _no_stage_message(rig_path: str | os.PathLike[str] | None, session: str | os.PathLike[str] | None) -> str:
    """What to run when a rig file lacks the stage calibration, with the real paths."""
    name = os.fspath(rig_path) if rig_path is not None else "the rig file"
    if session is None and rig_path is not None and Path(rig_path).name == RIG_FILE:
        session = Path(rig_path).parent  # calibrate stage writes SESSION/rig.json by default
    if session is None:
        with_rig = f" with --rig {name}" if rig_path is not None else ""
        return (f"{name} has no stage calibration / rectification; run `mbrig calibrate stage` on the session that "
                f"holds this camera's calib/stage/ views{with_rig}")
    rig_opt = ""
    if rig_path is not None and Path(rig_path) != Path(session) / RIG_FILE:
        rig_opt = f" --rig {os.fspath(rig_path)}"
    s = os.fspath(session)
    if not (Path(session) / "calib" / "stage").is_dir():
        return (f"{name} has no stage calibration / rectification and {s} holds no calib/stage/ views; run "
                f"`mbrig capture stage --out {s}` (board fixed), then `mbrig calibrate stage {s}{rig_opt}`")
    return f"{name} has no stage calibration / rectification; run `mbrig calibrate stage {s}{rig_opt}` first"


def view_maps(rig: Rig, i: int, fixed_point: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Remap tables for view i (``cv2.remap(img, m1, m2, INTER_LINEAR)``), mirroring included.

    ``fixed_point`` gives CV_16SC2 tables (faster remap, 1/32 px interpolation steps).
    """

    rig = _rectified(rig)
    m1, m2 = cv2.initUndistortRectifyMap(rig.K_array, rig.dist_array, rig.view_rotation_rect(i), rig.K_rect_unmirrored,
                                         tuple(rig.rect_size), cv2.CV_32FC1)
    if rig.mirrored:
        m1, m2 = np.ascontiguousarray(m1[:, ::-1]), np.ascontiguousarray(m2[:, ::-1])
    if fixed_point:
        m1, m2 = cv2.convertMaps(m1, m2, cv2.CV_16SC2)
    return m1, m2


def float_maps(rig: Rig, i: int) -> tuple[np.ndarray, np.ndarray]:
    """Float (CV_32FC1) remap tables of view i, for nearest-neighbour depth remapping."""
    return view_maps(rig, i, fixed_point=False)


def depth_factor_map(rig: Rig, i: int = 0) -> np.ndarray:
    """Per rectified pixel, the factor turning original z-depth into rectified z-depth, (h, w) float32.

    A rectified pixel's ray d = K_rect^-1 [u, v, 1]; in the original camera it is R^T d, so
    Z_rect = Z_orig / (R^T d)_z with R = R_rect @ R_i.T.
    """
    w, h = _rectified(rig).rect_size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    if rig.mirrored:
        u = (w - 1) - u
    Kinv = np.linalg.inv(rig.K_rect_unmirrored)
    d = np.stack([u, v, np.ones_like(u)], axis=-1) @ Kinv.T
    R = rig.view_rotation_rect(i)
    z_orig = d @ R[:, 2]  # (R^T d)_z
    return (1.0 / z_orig).astype(np.float32)


def rectify_points(rig: Rig, i: int, pts_px: np.ndarray) -> np.ndarray:
    """Pixel points of original view i to rectified (written-image) pixels, (N, 2)."""

    rig = _rectified(rig)
    pts = np.asarray(pts_px, np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-10)
    out = cv2.undistortPoints(pts, rig.K_array, rig.dist_array, None, rig.view_rotation_rect(i), rig.K_rect_unmirrored,
                              crit).reshape(-1, 2)
    if rig.mirrored:
        out[:, 0] = rig.rect_size[0] - 1 - out[:, 0]
    return out
