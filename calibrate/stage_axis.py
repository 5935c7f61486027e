"""The stage axis, the stage scale and the true baselines from ``capture stage`` views.

The board stays fixed while the camera visits many stage positions. Per view, solvePnP (IPPE,
then LM refinement) gives the board pose; a line fit of the camera centres against the stage
positions initialises a joint least-squares refinement over all views with the intrinsics
fixed (the shared intrinsics of ``calibrate intrinsics``)::

    X_cam(set j, position p) = dR(p) (R_j X_board + t_j - p v)

with one board pose (R_j, t_j) per capture, one stage vector ``v`` (metres per commanded mm,
camera frame at position 0) and a small camera rotation dR(p) per distinct position (stage
pitch / yaw / roll; the reference position has none). The stage axis is v / |v|, the scale
|v| in mm per mm, a baseline of the plan scale * (p_k - p_0); sigmas come from the
covariance of the fit. The RMS is recomputed here from the residuals of real corners only.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
from scipy.optimize import least_squares

from mbrig.calibrate.detect import Detection, DetectionFailure, board_size_hint, detect_images
from mbrig.calibrate.errors import CalibrationError
from mbrig.formats.board import BoardSpec
from mbrig.formats.errors import SessionFormatError
from mbrig.formats.session import SessionFolder

__all__ = ["rotations_at", "StageView", "StageResult", "read_stage_captures", "calibrate_stage", "calibrate_stage_views", "pose_from_detection"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class StageView:
    """One stage-calibration image: its capture id, file, commanded and read-back position (mm)."""

    capture: int
    path: str
    commanded_mm: float
    readback_mm: float


@dataclass(frozen=True)
class StageResult:
    """The fitted stage.

    ``axis_cam`` (3,) unit vector in the camera frame at the reference position;
    ``scale`` measured mm of travel per commanded mm; ``positions_mm`` the distinct commanded
    positions; ``rotation_dev_urad`` (n_positions, 3) camera rotation (rx pitch, ry yaw, rz
    roll, microradians) at each position relative to the reference, with ``rotation_sigma_urad``.
    """

    axis_cam: np.ndarray
    scale: float
    scale_sigma: float
    v_m_per_mm: np.ndarray
    v_cov: np.ndarray
    positions_mm: np.ndarray
    rotation_dev_urad: np.ndarray
    rotation_sigma_urad: np.ndarray
    rms_px: float
    n_views: int
    n_captures: int
    board_poses: tuple = field(default_factory=tuple)
    dropped: tuple = field(default_factory=tuple)

    def baselines_mm(self, plan_mm: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
        """True baselines of the plan's views from its first (mm) and their sigmas."""
        plan = np.asarray(plan_mm, dtype=np.float64)
        travel = plan - plan[0]
        return self.scale * travel, self.scale_sigma * np.abs(travel)

    def camera_centres_mm(self, plan_mm: Sequence[float]) -> np.ndarray:
        """Camera centres of the plan's views in the camera frame of its first view, (n, 3) mm."""
        plan = np.asarray(plan_mm, dtype=np.float64)
        return (plan - plan[0])[:, None] * self.scale * self.axis_cam[None, :]

    def view_rotations(self, plan_mm: Sequence[float], min_sigmas: float = 3.0) -> list[np.ndarray]:
        """Rotation R_i (camera i relative to the plan's first view) per plan position.

        Rotations are interpolated over the measured positions; a rotation smaller than
        ``min_sigmas`` of its uncertainty is taken as none (not measurable).
        """
        return rotations_at(self.positions_mm, self.rotation_dev_urad, self.rotation_sigma_urad, plan_mm, min_sigmas)


def rotations_at(
    positions_mm: Sequence[float],
    dev_urad: np.ndarray,
    sigma_urad: np.ndarray,
    query_mm: Sequence[float],
    min_sigmas: float = 3.0,
) -> list[np.ndarray]:
    """Camera rotations at ``query_mm`` relative to the first query position.

    ``dev_urad``/``sigma_urad`` (n, 3) are the measured rotations at ``positions_mm``; they are
    interpolated linearly; a component below ``min_sigmas`` of its sigma counts as zero.
    """

    pos = np.asarray(positions_mm, np.float64)
    dev = np.asarray(dev_urad, np.float64).reshape(-1, 3) * 1e-6
    sig = np.asarray(sigma_urad, np.float64).reshape(-1, 3) * 1e-6
    dev = np.where(np.abs(dev) > min_sigmas * np.maximum(sig, 1e-12), dev, 0.0)
    order = np.argsort(pos)
    pos = pos[order]
    out = []
    ref = None
    for p in query_mm:
        rv = np.array([np.interp(p, pos, dev[order, k]) for k in range(3)])
        R = cv2.Rodrigues(rv)[0]
        if ref is None:
            ref = R
        out.append(R @ ref.T)
    return out


def _meta_views(meta: dict, folder: Path, capture: int) -> list[StageView]:
    views = []
    if isinstance(meta.get("views"), list):
        for v in meta["views"]:
            name = v.get("file") or f"pos{v['view']}.png"
            cmd = float(v["commanded_mm"])
            rb = float(v.get("readback_mm", cmd))
            views.append(StageView(capture, str(folder / Path(name).name), cmd, rb))
    elif isinstance(meta.get("positions_mm"), list):
        for k, p in enumerate(meta["positions_mm"]):
            views.append(StageView(capture, str(folder / f"pos{k}.png"), float(p), float(p)))
    return views


def read_stage_captures(session: str | os.PathLike[str]) -> list[StageView]:
    """Every view of the session's completed stage captures (journal-aware where there is one)."""
    session = Path(session)
    root = session / "calib" / "stage"
    if not root.is_dir():
        raise CalibrationError(f"{session}: no calib/stage/ captures; run `mbrig capture stage --out {session}` first (board fixed, camera moved)")
    ids: list[int]
    folder = SessionFolder(session)
    if folder.is_journaled():
        ids = folder.stage_captures()
    else:
        ids = folder.unjournaled_ids("stage")
    views: list[StageView] = []
    for i in ids:
        capture_dir = folder.stage_dir(i)
        meta_path = folder.meta_path(capture_dir)
        try:
            meta = folder.read_meta(capture_dir)
        except SessionFormatError as exc:
            raise CalibrationError(f"{exc}, or re-capture stage set {i:04d}") from exc
        got = _meta_views(meta, capture_dir, i)
        if not got:
            raise CalibrationError(f"{meta_path}: lists no views (\"views\" or \"positions_mm\"); re-capture stage set {i:04d}")
        views += got
    if not views:
        raise CalibrationError(f"{root}: no completed stage captures; run `mbrig capture stage --out {session}` (board fixed, camera moved) first")
    return views


def pose_from_detection(det: Detection, K: np.ndarray, dist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Board-to-camera pose (rvec, tvec) by IPPE, refined by Levenberg-Marquardt."""

    obj = det.object_m.astype(np.float64)
    img = det.corners_px.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        ok, rvec, tvec = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError(f"{det.source}: solvePnP found no board pose")
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, K, dist, rvec, tvec)
    return rvec.ravel(), tvec.ravel()


def _project(obj: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    rvec = cv2.Rodrigues(R)[0]
    q, _ = cv2.projectPoints(obj, rvec, t, K, dist)
    return q.reshape(-1, 2)


def calibrate_stage_views(
    views: Sequence[StageView],
    detections: Sequence[Detection],
    K: np.ndarray,
    dist: np.ndarray,
    rotations: str = "after",
) -> StageResult:
    """Fit the stage from matched ``views`` and ``detections`` (same order).

    ``rotations``: ``"after"`` (default) fits the translation model first and the per-position
    camera rotations afterwards with the stage vector fixed: the most precise axis and scale,
    but a pitch or yaw growing linearly with the position is taken for an axis tilt (for a
    board at one distance the two look alike); ``"joint"`` fits everything together, which
    separates them when the stage captures see the board at clearly different distances, at
    the price of a noisier axis; ``"none"`` fits no rotations.
    """
    if rotations not in ("after", "joint", "none"):
        raise ValueError(f"rotations must be 'after', 'joint' or 'none', not {rotations!r}")
    fit_rotations = rotations != "none"
    if len(views) != len(detections):
        raise ValueError("views and detections must match")
    K = np.asarray(K, np.float64)
    dist = np.asarray(dist, np.float64)
    captures = sorted({v.capture for v in views})
    pos_keys = sorted({round(v.commanded_mm, 4) for v in views})
    if len(pos_keys) < 2:
        raise CalibrationError("stage calibration needs views at >= 2 stage positions; capture the board at several positions")
    ref_key = min(pos_keys, key=abs)
    rot_keys = [p for p in pos_keys if p != ref_key] if fit_rotations else []
    v0, board_init = _initial_values(views, detections, K, dist, captures, ref_key)
    model = _StageModel(views, detections, K, dist, captures, rot_keys)
    x_boards = [np.concatenate(board_init[c]) for c in captures]
    fit = _fit_joint(model, v0, x_boards) if rotations == "joint" and rot_keys else _fit_after(model, v0, x_boards)
    return _stage_result(fit, model, pos_keys)


#: Rotation parameters in mrad keep the problem well scaled.
_SCALE_ROT = 1e-3


def _initial_values(views: Sequence[StageView], detections: Sequence[Detection], K: np.ndarray, dist: np.ndarray,
                    captures: list[int], ref_key: float) -> tuple[np.ndarray, dict[int, tuple[np.ndarray, np.ndarray]]]:
    """Initial values: per view PnP; per capture a line fit of camera centres (board frame).
    Returns the stage vector (camera frame, m per mm) and each capture's board pose at ``ref_key``."""

    v_inits, board_init = [], {}
    for c in captures:
        idx = [i for i, v in enumerate(views) if v.capture == c]
        if len({round(views[i].commanded_mm, 4) for i in idx}) < 2:
            raise CalibrationError(f"stage capture {c:04d} has views at only one position; re-capture it over the travel")
        poses = [pose_from_detection(detections[i], K, dist) for i in idx]
        Rs = [cv2.Rodrigues(r)[0] for r, _ in poses]
        centres = np.array([-R.T @ t for R, (_, t) in zip(Rs, poses)])
        p = np.array([views[i].readback_mm for i in idx])
        A = np.stack([np.ones_like(p), p], axis=1)
        coef, *_ = np.linalg.lstsq(A, centres, rcond=None)
        c0, w = coef[0], coef[1]  # board frame; metres, metres per mm
        k_ref = int(np.argmin(np.abs(p - ref_key)))
        R0 = Rs[k_ref]
        t0 = -R0 @ c0  # board pose seen from the camera at position 0
        board_init[c] = (cv2.Rodrigues(R0)[0].ravel(), t0)
        v_inits.append(R0 @ w)
    return np.mean(v_inits, axis=0), board_init


class _StageModel:
    """The reprojection model: a stage vector, a board pose per capture and (optionally) a camera
    rotation per stage position other than the reference one."""

    def __init__(self, views: Sequence[StageView], detections: Sequence[Detection], K: np.ndarray, dist: np.ndarray,
                 captures: list[int], rot_keys: list[float]) -> None:
        self.views, self.detections, self.K, self.dist = views, detections, K, dist
        self.nc, self.nr = len(captures), len(rot_keys)
        self.cap_index = {c: j for j, c in enumerate(captures)}
        self.rot_index = {p: j for j, p in enumerate(rot_keys)}

    def residuals(self, v: np.ndarray, boards: np.ndarray, rots: np.ndarray | None) -> np.ndarray:
        out = []
        for view, det in zip(self.views, self.detections):
            b = boards[self.cap_index[view.capture]]
            R = cv2.Rodrigues(b[:3])[0]
            t = b[3:] - view.readback_mm * v
            key = round(view.commanded_mm, 4)
            if rots is not None and key in self.rot_index:
                dR = cv2.Rodrigues(rots[self.rot_index[key]] * _SCALE_ROT)[0]
                R, t = dR @ R, dR @ t
            out.append((det.corners_px - _project(det.object_m, R, t, self.K, self.dist)).ravel())
        return np.concatenate(out)


@dataclass
class _StageFit:
    v: np.ndarray
    boards: np.ndarray
    rots: np.ndarray
    v_cov: np.ndarray
    rot_cov: np.ndarray
    residuals: np.ndarray


def _covariance(sol) -> np.ndarray:
    r, J = sol.fun, sol.jac
    sigma2 = float(r @ r) / max(1, r.size - len(sol.x))
    try:
        return sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return sigma2 * np.linalg.pinv(J.T @ J)


def _least_squares(fun, x0: np.ndarray):
    return least_squares(fun, x0, method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12, max_nfev=100 * len(x0))


def _fit_joint(model: _StageModel, v0: np.ndarray, x_boards: list[np.ndarray]) -> _StageFit:
    """Stage vector, board poses and per-position rotations fitted together."""
    nc, nr = model.nc, model.nr
    x0 = np.concatenate([v0] + x_boards + [np.zeros(3 * nr)])
    sol = _least_squares(
        lambda x: model.residuals(x[:3], x[3 : 3 + 6 * nc].reshape(nc, 6), x[3 + 6 * nc :].reshape(nr, 3)), x0)
    cov = _covariance(sol)
    rot_cov = np.zeros((nr, 3, 3))
    for j in range(nr):
        sl = slice(3 + 6 * nc + 3 * j, 3 + 6 * nc + 3 * j + 3)
        rot_cov[j] = cov[sl, sl]
    return _StageFit(v=sol.x[:3], boards=sol.x[3 : 3 + 6 * nc].reshape(nc, 6), rots=sol.x[3 + 6 * nc :].reshape(nr, 3),
                     v_cov=cov[:3, :3], rot_cov=rot_cov, residuals=sol.fun)


def _fit_after(model: _StageModel, v0: np.ndarray, x_boards: list[np.ndarray]) -> _StageFit:
    """Stage 1: the translation model (stage vector + board poses), no rotations: the stage's
    small rotations would otherwise trade off against the translation. Stage 2 (when there are
    rotations to fit): with the stage vector fixed, per-position camera rotations (and board poses)."""
    nc, nr = model.nc, model.nr
    x0 = np.concatenate([v0] + x_boards)
    sol = _least_squares(lambda x: model.residuals(x[:3], x[3:].reshape(nc, 6), None), x0)
    cov = _covariance(sol)
    v = sol.x[:3]
    fit = _StageFit(v=v, boards=sol.x[3:].reshape(nc, 6), rots=np.zeros((nr, 3)), v_cov=cov[:3, :3],
                    rot_cov=np.zeros((nr, 3, 3)), residuals=sol.fun)
    if nr:
        x1 = np.concatenate([fit.boards.ravel(), np.zeros(3 * nr)])
        sol2 = _least_squares(lambda x: model.residuals(v, x[: 6 * nc].reshape(nc, 6), x[6 * nc :].reshape(nr, 3)), x1)
        cov2 = _covariance(sol2)
        fit.boards = sol2.x[: 6 * nc].reshape(nc, 6)
        fit.rots = sol2.x[6 * nc :].reshape(nr, 3)
        for j in range(nr):
            sl = slice(6 * nc + 3 * j, 6 * nc + 3 * j + 3)
            fit.rot_cov[j] = cov2[sl, sl]
        fit.residuals = sol2.fun
    return fit


def _stage_result(fit: _StageFit, model: _StageModel, pos_keys: list[float]) -> StageResult:
    """Axis, scale and rotations (urad, per stage position) with their sigmas from a fit."""
    v, r = fit.v, fit.residuals
    rms = float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2))
    norm_v = float(np.linalg.norm(v))
    axis = v / norm_v
    scale = norm_v * 1e3
    scale_sigma = float(np.sqrt(max(axis @ fit.v_cov @ axis, 0.0))) * 1e3
    positions = np.array(pos_keys, dtype=np.float64)
    rot_dev = np.zeros((len(pos_keys), 3))
    rot_sig = np.zeros((len(pos_keys), 3))
    for p, j in model.rot_index.items():
        k = pos_keys.index(p)
        rot_dev[k] = fit.rots[j] * _SCALE_ROT * 1e6
        rot_sig[k] = np.sqrt(np.maximum(np.diag(fit.rot_cov[j]), 0)) * _SCALE_ROT * 1e6
    log.info("stage axis %s, scale %.5f +/- %.5f, RMS %.3f px", np.round(axis, 5), scale, scale_sigma, rms)
    return StageResult(
        axis_cam=axis,
        scale=scale,
        scale_sigma=scale_sigma,
        v_m_per_mm=v,
        v_cov=fit.v_cov,
        positions_mm=positions,
        rotation_dev_urad=rot_dev,
        rotation_sigma_urad=rot_sig,
        rms_px=rms,
        n_views=len(model.views),
        n_captures=model.nc,
        board_poses=tuple((b[:3].copy(), b[3:].copy()) for b in fit.boards),
    )


def calibrate_stage(
    session: str | os.PathLike[str],
    K: np.ndarray,
    dist: np.ndarray,
    board: BoardSpec,
    size: tuple[int, int] | None = None,
    workers: int | None = None,
    progress: bool = False,
    rotations: str = "after",
) -> StageResult:
    """Detect the board in the session's stage captures and fit the stage (see calibrate_stage_views)."""
    views = read_stage_captures(session)
    results = detect_images([v.path for v in views], board, workers=workers, progress=progress, desc="stage views")
    keep_v, keep_d, dropped = [], [], []
    small_frame: tuple[int, int] | None = None
    for v, r in zip(views, results):
        if isinstance(r, DetectionFailure):
            dropped.append((v.path, r.reason))
            small_frame = small_frame or r.image_size
            continue
        if size is not None and tuple(r.image_size) != tuple(size):
            raise CalibrationError(
                f"{v.path} is {r.image_size[0]}x{r.image_size[1]} but the intrinsics are for {size[0]}x{size[1]}; "
                "calibrate intrinsics at the stage captures' resolution"
            )
        keep_v.append(v)
        keep_d.append(r)
    if len(keep_v) < 2:

        why = f" (e.g. {dropped[0][0]}: {dropped[0][1]})" if dropped else ""
        hint = board_size_hint(board, small_frame) if small_frame is not None else None
        raise CalibrationError(f"{session}: the board was found in {len(keep_v)} stage view(s){why}; need >= 2 positions"
                               + (f"; {hint}" if hint else ""))
    result = calibrate_stage_views(keep_v, keep_d, K, dist, rotations=rotations)

    return replace(result, dropped=tuple(dropped))
