"""Rectifying a session's scenes, and checking the rectification.

``rectify_session`` writes the rectified set (:mod:`mbrig.formats.rectified`:
``SESSION/rectified/NNNN/{L,R1,R2}.png``, and ``depth.png``, uint16 mm of L, 0 = invalid, from the virtual rig's ground truth, remapped by nearest neighbour and
converted to the rectified camera's z-depth). It runs scenes in parallel threads with a
progress bar and is resumable: a scene whose outputs all exist and decode whole at the rectified
size is skipped (a corrupt one is redone), unless the rig file changed since
(``rectified/rectify.json`` records its SHA-256), which redoes every scene. Stale temporary files
a killed run left in ``rectified/`` are removed first.

``check_views`` measures the vertical disparity dy of board corners (calibration views) or
matched features (scene views) after rectification: RMS and max |dy| in px (Middlebury's
dyavg / dymax), and ``epipolar_picture`` draws a rectified triplet with horizontal lines.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from mbrig.calibrate.detect import Detection, detect_images
from mbrig.calibrate.errors import CalibrationError
from mbrig.calibrate.rectify import depth_factor_map, float_maps, rectify_points, view_maps
from mbrig.calibrate.stage_axis import read_stage_captures, rotations_at
from mbrig.fileio import refuse_links_out, remove_stale_temps, sha256_file
from mbrig.formats.board import BoardSpec
from mbrig.formats.rectified import VIEW_NAMES, RectifiedSet, encode_depth_mm, png_decodes, png_problem
from mbrig.formats.rigfile import RIG_FILE, Rig
from mbrig.formats.session import SessionFolder

__all__ = ["SceneJob", "scene_jobs", "check_inputs", "Rectifier", "rectify_session", "dy_stats", "check_board_views", "check_stage_captures", "check_scene_features", "epipolar_picture"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SceneJob:
    """One scene: its name (NNNN), view files (plan order) and ground-truth depth of L or None."""

    name: str
    views: tuple[Path, ...]
    depth: Path | None


def scene_jobs(session: str | os.PathLike[str], n_views: int = 3) -> list[SceneJob]:
    """The completed scenes of a session (journal-aware), each with its first ``n_views`` views."""
    session = Path(session)
    jobs: list[SceneJob] = []
    folder = SessionFolder(session)
    if folder.is_journaled():
        for i in folder.completed_scenes():
            views = folder.scene_views(i)
            depths = folder.scene_depths(i)
            jobs.append(SceneJob(folder.id_name(i), tuple(views), depths[0] if depths and depths[0].name == "depth0.npy" else None))
    else:
        if not folder.scene_dir(0).parent.is_dir():
            raise CalibrationError(f"{session}: no scenes/ folder; capture scenes first (`mbrig capture scenes --out {session}`)")
        for i in folder.unjournaled_ids("scene"):
            views, depth = folder.unjournaled_scene(i)
            jobs.append(SceneJob(folder.id_name(i), tuple(views), depth))
    if not jobs:
        resume = " --resume" if folder.exists() else ""
        raise CalibrationError(f"{session}: no completed scenes to rectify; capture some (`mbrig capture scenes --out {session}{resume}`)")
    for j in jobs:
        if len(j.views) < n_views:
            raise CalibrationError(f"{session}/scenes/{j.name}: {len(j.views)} views, the rig needs {n_views}; re-capture it or remove it")
    return [SceneJob(j.name, j.views[:n_views], j.depth) for j in jobs]


class Rectifier:
    """Remap tables for every view, built once; thread-safe to use."""

    def __init__(self, rig: Rig, names: Sequence[str] = VIEW_NAMES) -> None:
        self.rig = rig
        self.names = tuple(names[: rig.n_views])
        self.maps = [view_maps(rig, i) for i in range(len(self.names))]
        self._depth: tuple[tuple[np.ndarray, np.ndarray], np.ndarray] | None = None
        self._lock = threading.Lock()

    def depth_tables(self) -> tuple[tuple[np.ndarray, np.ndarray], np.ndarray]:
        """Float remap tables of L and the depth factor map, built once (thread-safe)."""
        with self._lock:
            if self._depth is None:
                self._depth = (float_maps(self.rig, 0), depth_factor_map(self.rig, 0))
            return self._depth

    def remap(self, i: int, image: np.ndarray) -> np.ndarray:
        m1, m2 = self.maps[i]
        return cv2.remap(image, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)

    def remap_depth_mm(self, depth_m: np.ndarray) -> np.ndarray:
        """Ground-truth z-depth of L (m, float) to rectified uint16 mm (0 = invalid)."""

        (m1, m2), factor = self.depth_tables()
        d = np.where(np.isfinite(depth_m) & (depth_m > 0), depth_m, 0).astype(np.float32)
        r = cv2.remap(d, m1, m2, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return encode_depth_mm(np.where(r > 0, r * factor, 0))

    def run_scene(self, job: SceneJob, out: RectifiedSet, check_size: bool = True) -> None:
        """Rectify one scene into ``out`` (its views, and depth.png where there is ground truth)."""

        w, h = self.rig.size
        images = []
        for path in job.views:
            img = cv2.imread(os.fspath(path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise CalibrationError(f"{path}: not a readable image (corrupt?); re-capture scene {job.name}")
            if check_size and (img.shape[1], img.shape[0]) != (w, h):
                raise CalibrationError(
                    f"{path} is {img.shape[1]}x{img.shape[0]} but {RIG_FILE} is for {w}x{h}; use a rig calibrated at this resolution"
                )
            images.append(img)
        depth = None
        if job.depth is not None:
            try:
                depth = np.load(job.depth, allow_pickle=False)
            except Exception as exc:  # a corrupt .npy raises several kinds
                raise CalibrationError(f"{job.depth}: unreadable depth ({exc}); re-capture scene {job.name}") from exc
            if depth.shape[:2] != (h, w):
                raise CalibrationError(f"{job.depth}: depth is {depth.shape[1]}x{depth.shape[0]} but the views are {w}x{h}; re-capture scene {job.name}")
        # depth first, R views, L last: a reader that sees L.png sees a scene whose views are all there
        views = {self.names[i]: self.remap(i, images[i]) for i in list(range(1, len(self.names))) + [0]}
        out.write_scene(job.name, views, None if depth is None else self.remap_depth_mm(depth))


def _outputs(job: SceneJob, out: RectifiedSet, names: Sequence[str]) -> list[Path]:
    return out.scene_files(job.name, tuple(names), depth=job.depth is not None)


def _scenes_to_do(jobs: Sequence[SceneJob], out: RectifiedSet, names: Sequence[str], size: tuple[int, int],
                  workers: int) -> list[SceneJob]:
    """The scenes to (re)write: an output missing, or one that does not decode whole at the
    rectified size (a corrupt file from an earlier run is redone, with one warning)."""
    def needed(j: SceneJob) -> bool:
        files = _outputs(j, out, names)
        return not all(p.is_file() for p in files) or not all(png_decodes(p, size) for p in files)

    def corrupt(j: SceneJob) -> bool:
        return all(p.is_file() for p in _outputs(j, out, names))

    if workers > 1 and len(jobs) > 1:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            flags = list(pool.map(needed, jobs))
    else:
        flags = [needed(j) for j in jobs]
    todo = [j for j, f in zip(jobs, flags) if f]
    bad = [j.name for j in todo if corrupt(j)]
    if bad:
        log.warning("%s: %d rectified scene(s) with a corrupt file, redone: %s", out.path, len(bad),
                    ", ".join(bad[:8]) + (" ..." if len(bad) > 8 else ""))
    return todo


def check_inputs(jobs: Sequence[SceneJob], size: tuple[int, int]) -> None:
    """Every view and depth file the scenes will read, checked cheaply before anything is removed
    or written (a PNG's header, size and end; a depth map's header and shape): the first bad one is
    a :class:`CalibrationError` naming it, and nothing has changed yet."""
    w, h = size
    for j in jobs:
        for path in j.views:
            png = path.suffix.lower() == ".png"
            problem = png_problem(path) if png else (None if path.is_file() and path.stat().st_size > 0 else "missing or empty")
            if problem is not None:
                raise CalibrationError(f"{path}: {problem}; re-capture scene {j.name} or remove it from the session "
                                       "(nothing was rectified or removed)")
            if png:
                with open(path, "rb") as f:
                    head = f.read(24)
                pw, ph = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
                if (pw, ph) != (w, h):
                    raise CalibrationError(f"{path} is {pw}x{ph} but {RIG_FILE} is for {w}x{h}; use a rig calibrated "
                                           "at this resolution (nothing was rectified or removed)")
        if j.depth is not None:
            try:
                shape = np.load(j.depth, mmap_mode="r", allow_pickle=False).shape
            except Exception as exc:  # a corrupt .npy raises several kinds
                raise CalibrationError(f"{j.depth}: unreadable depth ({exc}); re-capture scene {j.name} "
                                       "(nothing was rectified or removed)") from None
            if tuple(shape[:2]) != (h, w):
                raise CalibrationError(f"{j.depth}: depth is {shape[1] if len(shape) > 1 else '?'}x{shape[0]} but the "
                                       f"views are {w}x{h}; re-capture scene {j.name} (nothing was rectified or removed)")


def rectify_session(
    session: str | os.PathLike[str],
    rig: Rig,
    rig_path: str | os.PathLike[str] | None = None,
    workers: int | None = None,
    progress: bool = False,
    force: bool = False,
) -> dict:
    """Rectify every completed scene; returns counts {"done", "skipped", "total", "out"}.

    Validate first, then change: every output path is checked to stay inside the session (no
    symbolic link leading out), and every input to be read is checked, before any earlier
    output is removed or replaced."""
    session = Path(session)
    out = RectifiedSet(session)
    jobs = scene_jobs(session, rig.n_views)
    names = VIEW_NAMES[: rig.n_views]
    refuse_links_out(session, [out.path, out.stamp_path, *(p for j in jobs for p in
                                                           [out.scene_dir(j.name), *_outputs(j, out, names)])],
                     "session")
    check_inputs(jobs, tuple(rig.size))
    rectifier = Rectifier(rig)  # the remap tables: allocated before anything changes
    remove_stale_temps(out.path, "rectified set")  # what a killed run left mid-write
    stamp = {"rig_sha256": sha256_file(rig_path) if rig_path and Path(rig_path).is_file() else None, "rect_size": list(rig.rect_size), "mirrored": rig.mirrored}
    previous = out.read_stamp()
    redo_all = force or previous is None or previous.get("rig_sha256") != stamp["rig_sha256"]
    if previous is not None and redo_all and not force:
        log.warning("%s: the rig changed since the last rectification; redoing every scene", session)
    if redo_all:  # before the new stamp: a scene without L.png (written last) is redone, even after an interrupted run
        for j in jobs:
            out.view_path(j.name, VIEW_NAMES[0]).unlink(missing_ok=True)
    out.write_stamp(stamp)
    workers = max(1, min(workers or (os.cpu_count() or 1), len(jobs) or 1))
    todo = _scenes_to_do(jobs, out, rectifier.names, tuple(rig.rect_size), workers)
    workers = max(1, min(workers, len(todo) or 1))
    bar = None
    if progress:

        bar = tqdm(total=len(todo), desc="rectify", unit="scene", leave=False)
    try:
        if workers == 1:
            for j in todo:
                rectifier.run_scene(j, out)
                if bar:
                    bar.update(1)
        else:
            with ThreadPoolExecutor(max_workers=workers) as pool:
                for _ in pool.map(lambda j: rectifier.run_scene(j, out), todo):
                    if bar:
                        bar.update(1)
    finally:
        if bar:
            bar.close()
    return {"done": len(todo), "skipped": len(jobs) - len(todo), "total": len(jobs), "out": str(out.path)}


def dy_stats(dy: np.ndarray) -> dict:
    """dy figures (px): RMS, max |dy|, mean, mean |dy| (Middlebury's dyavg), and the RMS of the
    inliers within max(3 robust sigma, 0.5 px) of the median (mismatched features excluded)."""
    dy = np.asarray(dy, np.float64).ravel()
    if dy.size == 0:
        nan = float("nan")
        return {"n": 0, "dy_rms_px": nan, "dy_max_px": nan, "dy_mean_px": nan, "dy_avg_abs_px": nan, "dy_rms_inliers_px": nan, "n_inliers": 0}
    med = float(np.median(dy))
    sigma = 1.4826 * float(np.median(np.abs(dy - med)))
    inl = np.abs(dy - med) <= max(3.0 * sigma, 0.5)
    return {
        "n": int(dy.size),
        "dy_rms_px": float(np.sqrt(np.mean(dy**2))),
        "dy_max_px": float(np.max(np.abs(dy))),
        "dy_mean_px": float(np.mean(dy)),
        "dy_avg_abs_px": float(np.mean(np.abs(dy))),
        "dy_rms_inliers_px": float(np.sqrt(np.mean(dy[inl] ** 2))),
        "n_inliers": int(inl.sum()),
    }


def check_board_views(rig: Rig, views: Sequence[tuple[int, Detection]], ref: int = 0) -> dict:
    """dy of the same board corners seen from several views: (view index, Detection) pairs.

    Corners are rectified with each view's rotation; dy = y_view - y_ref per common id.
    """
    return dy_stats(_board_dys(rig, views, ref))


def _board_dys(rig: Rig, views: Sequence[tuple[int, Detection]], ref: int = 0) -> np.ndarray:
    """The raw dy (px) behind :func:`check_board_views`, one per corner id shared with the reference."""
    by_view = {i: d for i, d in views}
    if ref not in by_view:
        raise CalibrationError("the reference view has no detection")
    r_ref = rectify_points(rig, ref, by_view[ref].corners_px)
    ref_ids = {int(k): n for n, k in enumerate(by_view[ref].ids)}
    dys = []
    for i, d in views:
        if i == ref:
            continue
        r = rectify_points(rig, i, d.corners_px)
        for n, k in enumerate(d.ids):
            if int(k) in ref_ids:
                dys.append(r[n, 1] - r_ref[ref_ids[int(k)], 1])
    return np.array(dys)


def check_stage_captures(session: str | os.PathLike[str], rig: Rig, board: BoardSpec, workers: int | None = None) -> dict:
    """dy over the session's stage captures: each view rectified as a view at its stage position."""

    views = read_stage_captures(session)
    results = detect_images([v.path for v in views], board, workers=workers)
    table = rig.quality.get("stage", {}).get("rotations") if isinstance(rig.quality, dict) else None
    dys_all: list[float] = []
    per: dict[str, dict] = {}
    for cap in sorted({v.capture for v in views}):
        idx = [k for k, v in enumerate(views) if v.capture == cap and isinstance(results[k], Detection)]
        if len(idx) < 2:
            continue
        ref_k = min(idx, key=lambda k: abs(views[k].commanded_mm - rig.positions_mm[0]))
        others = [k for k in idx if k != ref_k]
        pos = [views[ref_k].commanded_mm] + [views[k].commanded_mm for k in others]
        if table:
            rots = rotations_at(table["positions_mm"], np.array(table["dev_urad"]), np.array(table["sigma_urad"]), pos)
        else:
            rots = [np.eye(3)] * len(pos)
        sub = rig.with_(view_rotations=[np.asarray(R, np.float64).tolist() for R in rots])
        dys = _board_dys(sub, [(0, results[ref_k])] + [(n + 1, results[k]) for n, k in enumerate(others)])
        per[f"{cap:04d}"] = dy_stats(dys)
        dys_all += dys.tolist()
    if not per:
        raise CalibrationError(f"{session}: no stage capture with the board found in two views; nothing to check")
    return {"kind": "board corners", **dy_stats(np.array(dys_all)), "captures": per}


def check_scene_features(images: Sequence[np.ndarray], max_dy_px: float = 4.0) -> dict:
    """dy of SIFT features matched from rectified L (images[0]) to each other view (ratio test 0.75)."""

    gray = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) if im.ndim == 3 else im for im in images]
    sift = cv2.SIFT_create(nfeatures=2000)
    kp0, des0 = sift.detectAndCompute(gray[0], None)
    out: dict = {}
    all_dy: list[float] = []
    if des0 is None:
        return {"kind": "features", **dy_stats(np.array([]))}
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    for i, g in enumerate(gray[1:], start=1):
        kp, des = sift.detectAndCompute(g, None)
        if des is None or len(des) < 2:
            continue
        dys = []
        for pair in matcher.knnMatch(des0, des, k=2):
            if len(pair) < 2 or pair[0].distance > 0.75 * pair[1].distance:
                continue
            p0 = kp0[pair[0].queryIdx].pt
            p1 = kp[pair[0].trainIdx].pt
            dy = p1[1] - p0[1]
            if abs(dy) <= max_dy_px and p0[0] - p1[0] >= -1.0:  # R views lie to the right: disparity >= 0
                dys.append(dy)
        out[VIEW_NAMES[i] if i < len(VIEW_NAMES) else str(i)] = dy_stats(np.array(dys))
        all_dy += dys
    return {"kind": "features", **dy_stats(np.array(all_dy)), "views": out}


def epipolar_picture(images: Sequence[np.ndarray], step_px: int = 32) -> np.ndarray:
    """The rectified views side by side with horizontal lines every ``step_px`` rows (BGR)."""

    ims = [cv2.cvtColor(im, cv2.COLOR_GRAY2BGR) if im.ndim == 2 else im.copy() for im in images]
    pic = np.hstack(ims)
    colours = ((0, 255, 0), (0, 0, 255), (255, 0, 0))
    for n, y in enumerate(range(step_px // 2, pic.shape[0], step_px)):
        cv2.line(pic, (0, y), (pic.shape[1] - 1, y), colours[n % 3], 1, cv2.LINE_AA)
    for k, name in enumerate(VIEW_NAMES[: len(ims)]):
        cv2.putText(pic, name, (k * ims[0].shape[1] + 10, 30), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (0, 255, 255), 2, cv2.LINE_AA)
    return pic

