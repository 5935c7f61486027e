"""Pose coverage of calibration views, as ROS ``camera_calibration`` measures it.

One definition serves both ``mbrig capture intrinsics`` (which frames to keep, the progress
bar) and ``mbrig calibrate intrinsics`` (the "pose coverage" verdict of the report), so the
two report the same numbers for the same views.

Per view, four figures in [0, 1], computed from the **detected** ChArUco corners only (what
the calibration is fitted to; the part of a board outside the image constrains nothing):

* ``size``: sqrt(area / image area), the area being that of the largest rectangle of the board
  grid whose four corners were all detected (ROS's ChArUco rule), as a quadrilateral in the
  image;
* ``x``, ``y``: the mean of the detected corners, in an image shrunk on every side by half the
  board's size (sqrt of that area), so that a large board can still reach 0 and 1;
* ``skew``: min(1, 2 |pi/2 - angle|), the angle at one corner of that rectangle in the image.

Over a set of views, the progress of each figure is min(1, spread / range) with the ROS
ranges (x 0.7, y 0.7, size 0.4, skew 0.5); as in ROS, small sizes and skews earn nothing: their
spread is counted from 0 (max / range).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import cv2
import numpy as np

__all__ = [
    "COVERAGE_RANGES",
    "COVERAGE_DEFINITION",
    "MIN_SAMPLE_DISTANCE",
    "board_rectangle",
    "view_coverage",
    "coverage_progress",
    "sample_distance",
]

#: Spread of each figure that counts as full coverage (ROS camera_calibration's param_ranges).
COVERAGE_RANGES: dict[str, float] = {"x": 0.7, "y": 0.7, "size": 0.4, "skew": 0.5}

#: Name of this definition, recorded next to the samples a capture stores.
COVERAGE_DEFINITION = "ros-detected-corners/1"

#: ROS keeps a view whose L1 distance in the four figures to every kept view exceeds this.
MIN_SAMPLE_DISTANCE = 0.2

_KEY_UM = 1e6  # board coordinates are matched on a 1 um grid


def board_rectangle(corners_px: np.ndarray, object_m: np.ndarray) -> np.ndarray | None:
    """Image corners (4, 2) px of the largest board-grid rectangle with all four corners detected.

    Order: (x_min, y_min), (x_max, y_min), (x_max, y_max), (x_min, y_max) in board coordinates.
    ``corners_px`` (N, 2), ``object_m`` (N, 3) or (N, 2) board coordinates in metres.
    None when no four detected corners form such a rectangle.
    """
    pts = np.asarray(corners_px, np.float64).reshape(-1, 2)
    obj = np.asarray(object_m, np.float64)[:, :2]
    if len(pts) < 4:
        return None
    keys = np.round(obj * _KEY_UM).astype(np.int64)
    ux, ix = np.unique(keys[:, 0], return_inverse=True)
    uy, iy = np.unique(keys[:, 1], return_inverse=True)
    occ = np.full((len(ux), len(uy)), -1, np.int64)
    occ[ix, iy] = np.arange(len(pts))
    a, b = np.triu_indices(len(pts), 1)
    ok = (ix[a] != ix[b]) & (iy[a] != iy[b])
    ok &= (occ[ix[a], iy[b]] >= 0) & (occ[ix[b], iy[a]] >= 0)
    if not ok.any():
        return None
    a, b = a[ok], b[ok]
    area = np.abs(ux[ix[a]] - ux[ix[b]]).astype(np.float64) * np.abs(uy[iy[a]] - uy[iy[b]])
    k = int(np.argmax(area))
    x0, x1 = sorted((ix[a[k]], ix[b[k]]))
    y0, y1 = sorted((iy[a[k]], iy[b[k]]))
    return pts[[occ[x0, y0], occ[x1, y0], occ[x1, y1], occ[x0, y1]]]


def _rectangle_from_homography(corners_px: np.ndarray, object_m: np.ndarray) -> np.ndarray | None:
    """The detected corners' bounding rectangle (board frame) mapped into the image."""

    obj = np.asarray(object_m, np.float64)[:, :2]
    if len(obj) < 4:
        return None
    H, _ = cv2.findHomography(obj, np.asarray(corners_px, np.float64).reshape(-1, 2), 0)
    if H is None:
        return None
    (x0, y0), (x1, y1) = obj.min(axis=0), obj.max(axis=0)
    quad = np.array([[[x0, y0], [x1, y0], [x1, y1], [x0, y1]]], np.float64)
    return cv2.perspectiveTransform(quad, H)[0]


def _quad_area(q: np.ndarray) -> float:
    """Area of a quadrilateral from its diagonals (|d1 x d2| / 2), px^2."""
    d1, d2 = q[2] - q[0], q[3] - q[1]
    return 0.5 * abs(float(d1[0] * d2[1] - d1[1] * d2[0]))


def view_coverage(corners_px: np.ndarray, object_m: np.ndarray, image_size: tuple[int, int]) -> dict[str, float]:
    """The view's ``x``, ``y``, ``size``, ``skew`` (each in [0, 1]) from its detected corners.

    ``corners_px`` (N, 2) px, ``object_m`` (N, 3) board coordinates (m), ``image_size`` (w, h).
    See the module docstring for the definition; raises ValueError for fewer than 4 corners
    spanning no rectangle and no homography.
    """
    w, h = (float(v) for v in image_size)
    pts = np.asarray(corners_px, np.float64).reshape(-1, 2)
    quad = board_rectangle(pts, object_m)
    if quad is None:
        quad = _rectangle_from_homography(pts, object_m)
    if quad is None:
        raise ValueError("degenerate corners: no board rectangle")
    area = _quad_area(quad)
    border = math.sqrt(area)
    mean = pts.mean(axis=0)
    a, c = quad[0] - quad[1], quad[2] - quad[1]
    cos = float(np.dot(a, c) / (np.linalg.norm(a) * np.linalg.norm(c) + 1e-12))
    angle = math.acos(max(-1.0, min(1.0, cos)))

    def shrunk(v: float, extent: float) -> float:
        span = extent - border
        return float(np.clip((v - border / 2) / span, 0.0, 1.0)) if span > 0 else 0.5

    return {
        "x": shrunk(float(mean[0]), w),
        "y": shrunk(float(mean[1]), h),
        "size": float(min(1.0, math.sqrt(area / (w * h)))),
        "skew": float(min(1.0, 2.0 * abs(math.pi / 2 - angle))),
    }


def coverage_progress(samples: Iterable[Mapping[str, float]]) -> dict[str, float]:
    """Per figure, the covered fraction of :data:`COVERAGE_RANGES` (0..1) over the views.

    x and y: (max - min) / range; size and skew: max / range (small ones earn nothing, as in
    ROS). No views: all 0.
    """
    rows = [[float(s[k]) for k in COVERAGE_RANGES] for s in samples]
    if not rows:
        return {k: 0.0 for k in COVERAGE_RANGES}
    arr = np.asarray(rows)
    lo = arr.min(axis=0)
    hi = arr.max(axis=0)
    out = {}
    for i, (k, need) in enumerate(COVERAGE_RANGES.items()):
        base = lo[i] if k in ("x", "y") else 0.0
        out[k] = float(min(1.0, (hi[i] - base) / need))
    return out


def sample_distance(sample: Mapping[str, float], kept: Sequence[Mapping[str, float]]) -> float:
    """Smallest L1 distance in the four figures from ``sample`` to one of ``kept`` (inf if none)."""
    if not kept:
        return math.inf
    return min(sum(abs(float(sample[k]) - float(s[k])) for k in COVERAGE_RANGES) for s in kept)
