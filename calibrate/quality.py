"""Calibration quality, computed by the toolkit itself.

* reprojection: RMS, per-view errors, residual heatmap over the image;
* coverage: the fraction of image cells with corners, gaps named in words, and ROS
  ``camera_calibration``-style X / Y / size / skew coverage of the views (one definition,
  shared with the capture: :mod:`mbrig.calibrate.coverage`);
* uncertainty: the intrinsics' covariance from the Jacobian of the full problem (extrinsics
  marginalised by a Schur complement), parameter standard deviations and a projection
  uncertainty map in px;
* cross-validation: the even and odd views calibrated separately; the projection difference
  over the image should be about the sum of the two halves' uncertainties.

Every figure gets one verdict line (``good`` / ``fair`` / ``warn``) with its threshold.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from mbrig.calibrate.coverage import coverage_progress, view_coverage
from mbrig.calibrate.detect import Detection
from mbrig.calibrate.intrinsics import IntrinsicsResult, calibrate_detections, estimated_dist_mask

__all__ = [
    "Verdict",
    "intrinsics_covariance",
    "projection_uncertainty",
    "projection_difference",
    "residual_heatmap",
    "corner_coverage",
    "ros_coverage",
    "cross_validate",
    "assess",
    "POSE_HINTS",
    "VIRTUAL_POSE_HINT",
    "RMS_GOOD_PX",
    "RMS_WARN_PX",
]

log = logging.getLogger(__name__)

RMS_GOOD_PX = 0.3
RMS_WARN_PX = 0.5
PARAM_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")


@dataclass(frozen=True)
class Verdict:
    """One line: which figure, its level (good/fair/warn) and the sentence."""

    figure: str
    level: str
    text: str

    def line(self) -> str:
        return f"[{self.level:>4}] {self.figure}: {self.text}"


def _grid(size: tuple[int, int], nx: int = 32, ny: int = 24) -> tuple[np.ndarray, np.ndarray]:
    w, h = size
    xs = np.linspace(0, w - 1, nx)
    ys = np.linspace(0, h - 1, ny)
    return np.meshgrid(xs, ys)


def _intrinsic_jacobian(jac: np.ndarray, n_dist: int, dist_mask: np.ndarray) -> np.ndarray:
    """Columns of projectPoints' Jacobian for [fx fy cx cy dist[mask]] (2N, 4 + k)."""
    cols = [6, 7, 8, 9] + [10 + i for i in range(n_dist) if dist_mask[i]]
    return jac[:, cols]


def intrinsics_covariance(result: IntrinsicsResult) -> tuple[np.ndarray, list[str]]:
    """Covariance of the estimated intrinsics and their names.

    Built from the Jacobian of all corner projections over intrinsics and every view's pose;
    the poses are marginalised per view (Schur complement); scaled by the residual variance.
    """

    n_dist = len(result.dist)
    mask = estimated_dist_mask(result.model, n_dist)
    names = ["fx", "fy", "cx", "cy"] + [PARAM_NAMES[4 + i] if 4 + i < len(PARAM_NAMES) else f"d{i}" for i in range(n_dist) if mask[i]]
    n_in = len(names)
    H = np.zeros((n_in, n_in))
    sq = 0.0
    n_obs = 0
    for d, r, t in zip(result.detections, result.rvecs, result.tvecs):
        proj, jac = cv2.projectPoints(d.object_m, r, t, result.K, result.dist)
        res = d.corners_px - proj.reshape(-1, 2)
        sq += float(np.sum(res**2))
        n_obs += res.size
        Ji = _intrinsic_jacobian(jac, n_dist, mask)
        Je = jac[:, :6]
        Hee = Je.T @ Je
        Hie = Ji.T @ Je
        H += Ji.T @ Ji - Hie @ np.linalg.solve(Hee + 1e-12 * np.eye(6), Hie.T)
    dof = max(1, n_obs - n_in - 6 * len(result.detections))
    sigma2 = sq / dof
    cov = sigma2 * np.linalg.pinv(H)
    return cov, names


def _unproject(result_K: np.ndarray, dist: np.ndarray, pts: np.ndarray) -> np.ndarray:
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-9)
    n = cv2.undistortPoints(pts.reshape(-1, 1, 2).astype(np.float64), result_K, dist, None, None, None, crit).reshape(-1, 2)
    return np.concatenate([n, np.ones((len(n), 1))], axis=1)


def projection_uncertainty(result: IntrinsicsResult, cov: np.ndarray | None = None, nx: int = 32, ny: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1-sigma projection uncertainty (px, sqrt of the 2-D covariance's trace) on an (ny, nx) grid.

    Returns (xs, ys, sigma_px), each (ny, nx).
    """

    if cov is None:
        cov, _ = intrinsics_covariance(result)
    xs, ys = _grid(result.image_size, nx, ny)
    rays = _unproject(result.K, result.dist, np.stack([xs.ravel(), ys.ravel()], axis=1))
    _, jac = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), result.K, result.dist)
    J = _intrinsic_jacobian(jac, len(result.dist), estimated_dist_mask(result.model, len(result.dist)))
    Jx, Jy = J[0::2], J[1::2]
    var = np.einsum("ij,jk,ik->i", Jx, cov, Jx) + np.einsum("ij,jk,ik->i", Jy, cov, Jy)
    return xs, ys, np.sqrt(np.maximum(var, 0)).reshape(ny, nx)


def projection_difference(a: IntrinsicsResult, b: IntrinsicsResult, nx: int = 32, ny: int = 24) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|q_b - q_a| in px on a grid: pixels unprojected with ``a`` and projected with ``b``."""

    xs, ys = _grid(a.image_size, nx, ny)
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1)
    rays = _unproject(a.K, a.dist, pts)
    q, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), b.K, b.dist)
    return xs, ys, np.linalg.norm(q.reshape(-1, 2) - pts, axis=1).reshape(ny, nx)


def residual_heatmap(result: IntrinsicsResult, nx: int = 16, ny: int = 12) -> np.ndarray:
    """Mean residual length (px) of the corners in each of (ny, nx) image cells; NaN where none."""
    w, h = result.image_size
    pts = np.concatenate([d.corners_px for d in result.detections])
    res = np.linalg.norm(np.concatenate(result.residuals()), axis=1)
    ix = np.clip((pts[:, 0] / w * nx).astype(int), 0, nx - 1)
    iy = np.clip((pts[:, 1] / h * ny).astype(int), 0, ny - 1)
    total = np.zeros((ny, nx))
    count = np.zeros((ny, nx))
    np.add.at(total, (iy, ix), res)
    np.add.at(count, (iy, ix), 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / count, np.nan)


_ZONE_NAMES = (
    ("top-left corner", "top edge", "top-right corner"),
    ("left edge", "centre", "right edge"),
    ("bottom-left corner", "bottom edge", "bottom-right corner"),
)


def corner_coverage(detections: Sequence[Detection], size: tuple[int, int], nx: int = 8, ny: int = 6) -> dict:
    """Fraction of (ny, nx) image cells holding a corner, and the uncovered zones in words.

    Zones are the four quarters and a 3x3 split (corners, edges, centre) of the image.
    """
    w, h = size
    pts = np.concatenate([d.corners_px for d in detections]) if detections else np.zeros((0, 2))
    grid = np.zeros((ny, nx), dtype=int)
    ix = np.clip((pts[:, 0] / w * nx).astype(int), 0, nx - 1)
    iy = np.clip((pts[:, 1] / h * ny).astype(int), 0, ny - 1)
    np.add.at(grid, (iy, ix), 1)
    gaps = []
    for qy, vname in enumerate(("top", "bottom")):
        for qx, hname in enumerate(("left", "right")):
            inq = (pts[:, 0] >= qx * w / 2) & (pts[:, 0] < (qx + 1) * w / 2) & (pts[:, 1] >= qy * h / 2) & (pts[:, 1] < (qy + 1) * h / 2)
            if not inq.any():
                gaps.append(f"no corners in the {vname}-{hname} quarter")
    for zy in range(3):
        for zx in range(3):
            inz = (pts[:, 0] >= zx * w / 3) & (pts[:, 0] < (zx + 1) * w / 3) & (pts[:, 1] >= zy * h / 3) & (pts[:, 1] < (zy + 1) * h / 3)
            if not inz.any():
                gaps.append(f"no corners near the {_ZONE_NAMES[zy][zx]}")
    return {"cells": grid.tolist(), "fraction": float((grid > 0).mean()), "gaps": gaps}


def ros_coverage(detections: Sequence[Detection]) -> dict:
    """ROS camera_calibration's progress per figure (x, y, size, skew in 0..1) over the views.

    The same definition as ``mbrig capture intrinsics`` uses (:mod:`mbrig.calibrate.coverage`):
    from the detected corners of each view.
    """
    return coverage_progress(view_coverage(d.corners_px, d.object_m, d.image_size) for d in detections)


def cross_validate(result: IntrinsicsResult, nx: int = 32, ny: int = 24) -> dict | None:
    """Calibrate the even and the odd views separately and compare their projections.

    Returns the difference map and the sum of the halves' uncertainties (px, (ny, nx)), with
    medians; None when there are too few views to split.
    """
    dets = list(result.detections)
    if len(dets) < 10:
        return None
    try:
        a = calibrate_detections(dets[0::2], model=result.model, image_size=result.image_size, reject=False)
        b = calibrate_detections(dets[1::2], model=result.model, image_size=result.image_size, reject=False)
    except Exception as exc:  # a half may be degenerate; report, do not fail the calibration
        log.warning("cross-validation failed: %s", exc)
        return None
    xs, ys, diff = projection_difference(a, b, nx, ny)
    _, _, ua = projection_uncertainty(a, nx=nx, ny=ny)
    _, _, ub = projection_uncertainty(b, nx=nx, ny=ny)
    expected = ua + ub
    return {
        "xs": xs,
        "ys": ys,
        "diff_px": diff,
        "expected_px": expected,
        "median_diff_px": float(np.median(diff)),
        "max_diff_px": float(np.max(diff)),
        "median_expected_px": float(np.median(expected)),
        "ratio": float(np.median(diff) / max(np.median(expected), 1e-9)),
    }


#: What a lab user does for a pose-coverage figure that falls short (ROS's four figures).
POSE_HINTS: dict[str, str] = {"x": "move the board to the left and right edges", "y": "move it to the top and bottom edges",
                              "size": "bring it closer and further", "skew": "tilt it more"}
#: The same on the virtual rig, where the randomiser places the board: what its user can change.
VIRTUAL_POSE_HINT = ("the virtual rig places the board itself: capture more views (`mbrig capture intrinsics --rig sim "
                     "--out SESSION --resume --count N` with a larger N), or start a session with another --seed "
                     "for other poses")


def assess(result: IntrinsicsResult, cross: dict | None = None, coverage: dict | None = None, ros: dict | None = None,
           virtual: bool = False) -> tuple[dict, list[Verdict]]:
    """All quality figures (JSON-ready) and one verdict per figure; ``virtual``: the views come from
    the virtual rig, so the advice names what its user can change (:data:`VIRTUAL_POSE_HINT`)."""
    cov, names = intrinsics_covariance(result)
    std = np.sqrt(np.maximum(np.diag(cov), 0))
    coverage = coverage or corner_coverage(result.detections, result.image_size)
    ros = ros or ros_coverage(result.detections)
    _, _, unc = projection_uncertainty(result, cov)
    verdicts: list[Verdict] = []
    rms = result.rms_px
    level = "good" if rms <= RMS_GOOD_PX else ("fair" if rms <= RMS_WARN_PX else "warn")
    verdicts.append(Verdict("RMS reprojection", level, f"{rms:.3f} px over {result.n_corners} corners in {result.n_views} views (good <= {RMS_GOOD_PX}, warn > {RMS_WARN_PX})"))
    pv = result.per_view_rms_px
    worst = int(np.argmax(pv))
    ratio = float(pv[worst] / max(np.median(pv), 1e-9))
    verdicts.append(
        Verdict(
            "per-view error",
            "good" if ratio <= 2.0 else "warn",
            f"worst {pv[worst]:.3f} px ({result.detections[worst].source}), {ratio:.1f}x the median {np.median(pv):.3f} px (warn > 2x)",
        )
    )
    frac = coverage["fraction"]
    gaps = coverage["gaps"]
    text = f"{100 * frac:.0f}% of image cells hold corners (good >= 70%)" + (f"; {'; '.join(gaps)}" if gaps else "")
    verdicts.append(Verdict("corner coverage", "good" if frac >= 0.7 and not gaps else ("fair" if frac >= 0.5 else "warn"), text))
    lacking = [k for k, v in ros.items() if v < 1.0]
    text = ", ".join(f"{k} {v:.2f}" for k, v in ros.items()) + " (ROS style, 1.00 = enough)"
    if lacking:
        text += "; " + (VIRTUAL_POSE_HINT if virtual else "; ".join(POSE_HINTS[k] for k in lacking))
    verdicts.append(Verdict("pose coverage", "good" if not lacking else ("fair" if min(ros.values()) >= 0.5 else "warn"), text))
    std_map = dict(zip(names, std))
    f_rel = max(std_map["fx"] / result.K[0, 0], std_map["fy"] / result.K[1, 1])
    c_std = max(std_map["cx"], std_map["cy"])
    verdicts.append(
        Verdict(
            "parameter uncertainty",
            "good" if f_rel <= 0.002 and c_std <= 1.0 else ("fair" if f_rel <= 0.005 and c_std <= 3.0 else "warn"),
            f"sigma fx {std_map['fx']:.2f} px ({100 * f_rel:.2f}%), cx {std_map['cx']:.2f} px, cy {std_map['cy']:.2f} px, k1 {std_map.get('k1', 0):.4f} (good <= 0.2% and <= 1 px)",
        )
    )
    verdicts.append(
        Verdict(
            "projection uncertainty",
            "good" if np.max(unc) <= 0.5 else ("fair" if np.max(unc) <= 1.0 else "warn"),
            f"median {np.median(unc):.3f} px, worst {np.max(unc):.3f} px over the image (good <= 0.5 px)",
        )
    )
    if cross is not None:
        r = cross["ratio"]
        verdicts.append(
            Verdict(
                "cross-validation",
                "good" if r <= 2.0 and cross["max_diff_px"] <= 1.0 else ("fair" if r <= 4.0 else "warn"),
                f"even/odd halves differ by median {cross['median_diff_px']:.3f} px (max {cross['max_diff_px']:.3f}); "
                f"their uncertainties sum to {cross['median_expected_px']:.3f} px, ratio {r:.2f} (good <= 2)",
            )
        )
    else:
        verdicts.append(Verdict("cross-validation", "fair", "skipped: fewer than 10 views"))
    figures = {
        "rms_px": rms,
        "n_views": result.n_views,
        "n_corners": result.n_corners,
        "n_corners_rejected": result.n_corners_rejected,
        "per_view_rms_px": {d.source: float(e) for d, e in zip(result.detections, pv)},
        "std": {k: float(v) for k, v in std_map.items()},
        "std_opencv": {PARAM_NAMES[i]: float(result.std_intrinsics[i]) for i in range(min(len(PARAM_NAMES), len(result.std_intrinsics)))},
        "projection_uncertainty_px": {"median": float(np.median(unc)), "max": float(np.max(unc))},
        "coverage": coverage,
        "ros_coverage": ros,
        "cross_validation": None
        if cross is None
        else {k: cross[k] for k in ("median_diff_px", "max_diff_px", "median_expected_px", "ratio")},
        "dropped": [{"source": d.source, "reason": d.reason} for d in result.dropped],
        "verdicts": [v.line() for v in verdicts],
    }
    return figures, verdicts
