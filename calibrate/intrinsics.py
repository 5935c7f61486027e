"""Camera intrinsics from ChArUco views with ``cv2.calibrateCameraExtended``.

One pass calibrates on every usable view, rejects outlier corners (residual above 4 robust
sigma) and outlier views (RMS above 3x the median view), then recalibrates; what was dropped
is listed with a reason. Distortion models: ``standard`` (k1 k2 p1 p2 k3, the default),
``rational`` (adds k4 k5 k6), ``simple`` (k1 k2 p1 p2, k3 fixed at 0).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from mbrig.calibrate.detect import (
    MIN_CORNERS,
    Detection,
    DetectionFailure,
    board_size_hint,
    detect_images,
    split_results,
)
from mbrig.calibrate.errors import CalibrationError
from mbrig.formats.board import BoardSpec
from mbrig.formats.rigfile import Rig

__all__ = [
    "estimated_dist_mask",
    "MODELS",
    "MIN_VIEWS",
    "Dropped",
    "IntrinsicsResult",
    "OutlierRejection",
    "calibrate_detections",
    "calibrate_intrinsics",
    "model_flags",
    "reprojection_residuals",
    "robust_sigma",
]

log = logging.getLogger(__name__)

MIN_VIEWS = 5
MODELS = ("standard", "rational", "simple")


def model_flags(model: str) -> int:
    """OpenCV calibration flags of a distortion model name."""

    flags = {"standard": 0, "rational": cv2.CALIB_RATIONAL_MODEL, "simple": cv2.CALIB_FIX_K3}
    if model not in flags:
        raise CalibrationError(f"unknown distortion model {model!r}; choose one of {', '.join(MODELS)}")
    return flags[model]


def estimated_dist_mask(model: str, n_dist: int) -> np.ndarray:
    """Which distortion coefficients a model estimates (bool, length ``n_dist``)."""
    mask = np.zeros(n_dist, dtype=bool)
    if model == "standard":
        mask[:5] = True
    elif model == "rational":
        mask[:8] = True
    elif model == "simple":
        mask[:4] = True
    return mask


@dataclass(frozen=True)
class Dropped:
    """A view or corners left out, and why."""

    source: str
    reason: str
    n_corners: int = 0


@dataclass(frozen=True)
class IntrinsicsResult:
    """A calibrated camera.

    ``K`` (3, 3) px; ``dist`` OpenCV coefficients; ``rvecs``/``tvecs`` (n, 3) board-to-camera
    poses (rad, m) of the ``detections`` used (after outlier rejection); ``per_view_rms_px``
    (n,); ``std_intrinsics`` (18,) OpenCV's order fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6 s1..s4 tx ty.
    """

    image_size: tuple[int, int]
    K: np.ndarray
    dist: np.ndarray
    model: str
    rms_px: float
    detections: tuple[Detection, ...]
    rvecs: np.ndarray
    tvecs: np.ndarray
    per_view_rms_px: np.ndarray
    std_intrinsics: np.ndarray
    dropped: tuple[Dropped, ...] = field(default_factory=tuple)
    n_corners_rejected: int = 0

    @property
    def camera(self) -> Rig:
        """The calibrated camera as a :class:`~mbrig.formats.rigfile.Rig` (``size``, ``K``, ``dist``, ``model``):
        what ``mbrig calibrate intrinsics`` writes to rig.json, with the fit's figures in ``quality``."""
        return Rig.from_camera(self.K, self.dist, tuple(self.image_size), self.model)

    @property
    def n_views(self) -> int:
        return len(self.detections)

    @property
    def n_corners(self) -> int:
        return int(sum(d.n_corners for d in self.detections))

    def residuals(self) -> list[np.ndarray]:
        """Per view, observed minus projected corner positions, (N_i, 2) px."""
        return reprojection_residuals(self.detections, self.K, self.dist, self.rvecs, self.tvecs)


def reprojection_residuals(
    detections: Sequence[Detection], K: np.ndarray, dist: np.ndarray, rvecs: np.ndarray, tvecs: np.ndarray
) -> list[np.ndarray]:
    """Observed minus projected corners for each view, (N_i, 2) px each."""

    out = []
    for d, r, t in zip(detections, rvecs, tvecs):
        proj, _ = cv2.projectPoints(d.object_m, np.asarray(r, np.float64), np.asarray(t, np.float64), K, dist)
        out.append(d.corners_px - proj.reshape(-1, 2))
    return out


def robust_sigma(residuals: np.ndarray) -> float:
    """Per-axis standard deviation from the median absolute deviation of (N, 2) residuals."""
    r = np.asarray(residuals, dtype=np.float64).ravel()
    mad = np.median(np.abs(r - np.median(r)))
    return float(1.4826 * mad) if mad > 0 else float(np.std(r))


def _run_opencv(detections: Sequence[Detection], size: tuple[int, int], flags: int):
    obj = [d.object_m.astype(np.float32).reshape(-1, 1, 3) for d in detections]
    img = [d.corners_px.astype(np.float32).reshape(-1, 1, 2) for d in detections]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    try:
        rms, K, dist, rvecs, tvecs, std_in, _std_ex, per_view = cv2.calibrateCameraExtended(
            obj, img, size, None, None, flags=flags, criteria=crit
        )
    except cv2.error as exc:
        raise CalibrationError(f"OpenCV could not calibrate from {len(detections)} views ({exc.err}); capture more varied views") from exc
    rvecs = np.asarray(rvecs, dtype=np.float64).reshape(-1, 3)
    tvecs = np.asarray(tvecs, dtype=np.float64).reshape(-1, 3)
    return float(rms), K, dist.reshape(-1), rvecs, tvecs, np.asarray(std_in).reshape(-1), np.asarray(per_view).reshape(-1)


def _check_sizes(detections: Sequence[Detection]) -> tuple[int, int]:
    sizes: dict[tuple[int, int], list[str]] = {}
    for d in detections:
        sizes.setdefault(tuple(d.image_size), []).append(d.source)
    if len(sizes) > 1:
        (big, big_files), *others = sorted(sizes.items(), key=lambda kv: -len(kv[1]))
        odd = others[0]
        raise CalibrationError(
            f"mixed image sizes: {odd[1][0]} is {odd[0][0]}x{odd[0][1]} but {len(big_files)} views are {big[0]}x{big[1]}; "
            "calibrate one resolution at a time (move the odd files away)"
        )
    return next(iter(sizes))


@dataclass(frozen=True)
class OutlierRejection:
    """When :func:`calibrate_detections` (with ``reject``) drops a corner or a view.

    A corner is an outlier when its reprojection residual exceeds ``corner_sigma`` robust sigmas
    (:func:`robust_sigma` of every kept corner's residual, px) and at least ``min_outlier_px``
    pixels, so that a very clean calibration does not shed good corners; a view when its robust
    error (1.2 x its median residual, px) exceeds ``view_factor`` times the median view's.
    """

    corner_sigma: float = 4.0
    view_factor: float = 3.0
    min_outlier_px: float = 0.3


def calibrate_detections(
    detections: Sequence[Detection],
    model: str = "standard",
    image_size: tuple[int, int] | None = None,
    reject: bool = True,
    min_views: int = MIN_VIEWS,
    dropped: Sequence[Dropped] = (),
    rejection: OutlierRejection = OutlierRejection(),
) -> IntrinsicsResult:
    """Calibrate from detections; with ``reject``, drop outlier views, then outlier corners (the
    thresholds of ``rejection``), recalibrating after each. At least ``min_views`` views must
    remain; what goes is listed in the result's ``dropped``, after the given ``dropped``."""
    flags = model_flags(model)
    detections = [d for d in detections if d.n_corners >= MIN_CORNERS]
    if not detections:
        raise CalibrationError("no usable calibration views (none with >= 6 non-collinear corners); check the board spec and the images")
    size = image_size or _check_sizes(detections)
    dropped = list(dropped)
    if len(detections) < min_views:
        raise CalibrationError(f"too few usable views: {len(detections)} (need >= {min_views}); capture more views of the board at varied poses")
    fit = _run_opencv(detections, size, flags)
    n_rejected = 0
    if reject:
        # 1. views far worse than the median view go first (their poses would soak up errors)
        keep_views = _reject_views(detections, fit, rejection.view_factor, min_views, dropped)
        if len(keep_views) != len(detections):
            detections = keep_views
            fit = _run_opencv(detections, size, flags)
        # 2. outlier corners, re-evaluated against each new calibration until the set is stable
        detections, fit, n_rejected = _reject_corners(detections, fit, size, flags, corner_sigma=rejection.corner_sigma,
                                                      min_outlier_px=rejection.min_outlier_px, min_views=min_views, dropped=dropped)
    return _result(detections, fit, size, model, dropped, n_rejected)


def _reject_views(detections: list[Detection], fit: tuple, view_factor: float, min_views: int,
                  dropped: list[Dropped]) -> list[Detection]:
    """The views whose error is within ``view_factor`` times the median view's (the others go to
    ``dropped``). A view's error is robust: 1.2 x the median residual length (= the RMS for
    Gaussian noise), so that a few bad corners do not condemn a good view (corner rejection
    removes those)."""
    _, K, dist, rvecs, tvecs = fit[:5]
    res0 = reprojection_residuals(detections, K, dist, rvecs, tvecs)
    view_err = np.array([1.2 * float(np.median(np.linalg.norm(r, axis=1))) for r in res0])
    median = float(np.median(view_err))
    keep_views = []
    for d, v in zip(detections, view_err):
        if v > view_factor * median:
            dropped.append(Dropped(d.source, f"view error {v:.2f} px > {view_factor:g}x the median view ({median:.2f} px)", d.n_corners))
        else:
            keep_views.append(d)
    if len(keep_views) < min_views:
        raise CalibrationError(f"too few views left after rejecting outliers: {len(keep_views)} (need >= {min_views}); capture more, sharper views")
    return keep_views


def _reject_corners(detections: list[Detection], fit: tuple, size: tuple[int, int], flags: int, *,
                    corner_sigma: float, min_outlier_px: float, min_views: int,
                    dropped: list[Dropped]) -> tuple[list[Detection], tuple, int]:
    """Drop corners whose residual exceeds ``corner_sigma`` robust sigmas (and ``min_outlier_px``),
    recalibrating until the set is stable (at most 3 rounds); a view left with too few corners
    goes. Returns the detections that remain (their kept corners), the last fit and the number of
    corners rejected; what went is appended to ``dropped``."""
    _, K, dist, rvecs, tvecs = fit[:5]
    full = list(detections)
    masks = [np.ones(d.n_corners, dtype=bool) for d in full]
    for _ in range(3):
        res = reprojection_residuals(full, K, dist, rvecs, tvecs)  # every corner, kept or not
        sigma = robust_sigma(np.concatenate([r[m] for r, m in zip(res, masks)]))
        limit = max(corner_sigma * sigma, min_outlier_px)
        new_masks = [np.linalg.norm(r, axis=1) <= limit for r in res]
        if all(np.array_equal(a, b) for a, b in zip(masks, new_masks)):
            break
        masks = new_masks
        usable = [(d, m) for d, m in zip(full, masks) if m.sum() >= MIN_CORNERS]
        if len(usable) < min_views:
            raise CalibrationError(f"too few views left after rejecting outliers: {len(usable)} (need >= {min_views}); capture more, sharper views")
        full = [d for d, _ in usable]
        masks = [m for _, m in usable]
        for d0 in detections:
            if all(d0 is not d for d in full):
                if not any(x.source == d0.source for x in dropped):
                    dropped.append(Dropped(d0.source, "fewer than 6 corners left after rejecting outliers", d0.n_corners))
        detections = full
        fit = _run_opencv([d.subset(m) for d, m in zip(full, masks)], size, flags)
        _, K, dist, rvecs, tvecs = fit[:5]
    n_rejected = 0
    for d, m in zip(full, masks):
        if not m.all():
            n_rejected += int((~m).sum())
            dropped.append(Dropped(d.source, f"{int((~m).sum())} corner(s) with residual > {limit:.2f} px ({corner_sigma:g} sigma)", int((~m).sum())))
    return [d.subset(m) for d, m in zip(full, masks)], fit, n_rejected


def _result(detections: list[Detection], fit: tuple, size: tuple[int, int], model: str, dropped: list[Dropped],
            n_rejected: int) -> IntrinsicsResult:
    """The result of the final fit, with the RMS recomputed from its residuals (OpenCV's is the
    same here, but be explicit about what it is)."""
    _, K, dist, rvecs, tvecs, std_in = fit[:6]
    res = reprojection_residuals(detections, K, dist, rvecs, tvecs)
    all_r = np.concatenate(res)
    rms = float(np.sqrt(np.mean(np.sum(all_r**2, axis=1))))
    per_view = np.array([np.sqrt(np.mean(np.sum(r**2, axis=1))) for r in res])
    log.info("calibrated %d views, RMS %.3f px, fx %.2f fy %.2f", len(detections), rms, K[0, 0], K[1, 1])
    return IntrinsicsResult(
        image_size=tuple(int(v) for v in size),
        K=np.asarray(K, dtype=np.float64),
        dist=np.asarray(dist, dtype=np.float64),
        model=model,
        rms_px=rms,
        detections=tuple(detections),
        rvecs=rvecs,
        tvecs=tvecs,
        per_view_rms_px=per_view,
        std_intrinsics=std_in,
        dropped=tuple(dropped),
        n_corners_rejected=n_rejected,
    )


def calibrate_intrinsics(
    images: Sequence[str | os.PathLike[str]],
    board: BoardSpec,
    model: str = "standard",
    workers: int | None = None,
    progress: bool = False,
    reject: bool = True,
) -> IntrinsicsResult:
    """Detect the board in ``images`` (in parallel) and calibrate; failures are listed in ``dropped``."""
    model_flags(model)  # fail early on a bad model name
    if not images:
        raise CalibrationError("no calibration images given")
    results = detect_images(images, board, workers=workers, progress=progress)
    good, bad = split_results(results)
    dropped = [Dropped(f.source, f.reason) for f in bad]
    hint = _size_hint(board, bad)
    if not good:
        reasons = sorted({f.reason for f in bad})
        raise CalibrationError(
            f"the board was found in none of the {len(images)} images (e.g. {bad[0].source}: {reasons[0]}); "
            + (hint or "check the board spec (--board) and the images")
        )
    if len(good) < MIN_VIEWS:
        raise CalibrationError(
            f"too few usable views: {len(good)} of {len(images)} images (need >= {MIN_VIEWS}); "
            + (hint or (f"e.g. {bad[0].source}: {bad[0].reason}" if bad else "capture more views"))
        )
    return calibrate_detections(good, model=model, reject=reject, dropped=dropped)


def _size_hint(board: BoardSpec, bad: Sequence[DetectionFailure]) -> str | None:
    """What works, when the failed images are too small for the board (see ``board_size_hint``)."""

    sizes = [f.image_size for f in bad if f.image_size is not None]
    if not sizes:
        return None
    return board_size_hint(board, min(sizes, key=lambda s: s[0]))
