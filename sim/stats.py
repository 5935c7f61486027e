"""What a virtual-rig data set asks of a depth network: occlusion, disparity and depth statistics.

For a preset, a render size and the rig's stage positions (L, R1, R2), each scene is taken as
``mbrig bench depth`` renders it (:func:`bench_scene`: ``make_scene(preset, seed)`` with an ideal
mount at the training size, the set of ``write_virtual_set``), and for each pair (small = L with
R1, wide = L with R2) every pixel of the reference view L is classified exactly:

* its scene point ``P = Z (x_n, y_n, 1)`` (the renderer's pixel-centre ray and depth) is moved
  into the other view's camera frame; it is **out of frame** when it projects outside that view's
  pixel area (``u`` or ``v`` beyond ``[-0.5, size - 0.5]``) or lies behind it;
* else it is **occluded** when the first surface along the other camera's ray towards ``P``
  (the renderer's own intersections, :func:`mbrig.sim.scene.render.cast_depth`) is nearer than
  ``P`` by more than ``tolerance`` (relative; default 1e-3). This is the other view's depth at
  ``P``'s sub-pixel position, without resampling a depth map.

The disparity of a pixel is ``u_L - u_R`` (px) of its scene point (for the ideal mount exactly
``f B / Z``, the training target), pooled over every pixel of every scene for the percentiles; the depth
histogram counts L pixels in fixed bins (m). All pure numpy on the renderer's geometry: no
image is shaded, so a 256x128 scene takes a few milliseconds.

:func:`preset_stats` (a preset's scenes), :func:`virtual_set_stats` (the scenes of a set
folder written by ``write_virtual_set``, from its recorded preset, seed and positions),
:func:`collect` (any scenes) return :class:`SetStats`; :func:`summary_line` is its one line.
"""

from __future__ import annotations

import logging
import math
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mbrig.errors import UsageError
from mbrig.formats.rectified import RectifiedSet
from mbrig.formats.rigfile import load_rig
from mbrig.formats.session import SessionFolder
from mbrig.sim.scene.model import Scene
from mbrig.sim.scene.presets import PRESETS, make_scene
from mbrig.sim.scene.primitives import NEAR_M
from mbrig.sim.scene.rays import camera_rays, distort_normalized
from mbrig.sim.scene.render import cast_depth, render_depth

__all__ = [
    "PRESET_POSITIONS_MM", "DEPTH_BINS_M", "DEFAULT_DEPTH_BINS_M", "PERCENTILES", "OCCLUSION_TOLERANCE", "PAIRS",
    "PairVisibility", "SceneStats", "SetStats", "bench_scene", "pair_visibility", "scene_stats", "collect",
    "preset_stats", "virtual_set_stats", "summary_line",
]

log = logging.getLogger(__name__)

#: The rig's stage positions (mm) of L, R1, R2 per preset, as ``mbrig bench depth`` uses them.
PRESET_POSITIONS_MM: dict[str, tuple[float, float, float]] = {
    "small-objects": (0.0, 2.0, 10.0), "cluttered": (0.0, 2.0, 10.0), "street": (0.0, 100.0, 540.0),
    "charuco": (0.0, 2.0, 10.0)}
_NEAR_BINS = (0.0, 0.1, 0.15, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.0, math.inf)
#: Depth histogram bin edges (m, ``[lo, hi)``) per preset: the edges of its Table I ranges and more.
DEPTH_BINS_M: dict[str, tuple[float, ...]] = {
    "small-objects": _NEAR_BINS, "cluttered": _NEAR_BINS, "charuco": _NEAR_BINS,
    "street": (0.0, 1.6, 3.0, 5.0, 10.0, 20.0, 40.0, 80.0, math.inf)}
#: The bins of scenes of no known preset.
DEFAULT_DEPTH_BINS_M = (0.0, 0.1, 0.15, 0.2, 0.3, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 40.0, 80.0, math.inf)
PERCENTILES = (1.0, 5.0, 50.0, 95.0, 99.0)
#: A surface nearer than the point by more than this fraction of its depth hides it.
OCCLUSION_TOLERANCE = 1e-3
PAIRS = ("small", "wide")  # L with R1, L with R2


@dataclass(frozen=True, eq=False)
class PairVisibility:
    """The L pixels of one pair: ``occluded``, ``out_of_frame`` (HxW bool, disjoint) and the
    horizontal disparity ``disparity_px`` (HxW float32, ``u_L - u_R``; NaN behind the other camera)."""

    occluded: np.ndarray
    out_of_frame: np.ndarray
    disparity_px: np.ndarray


@dataclass(frozen=True, eq=False)
class SceneStats:
    """One scene: L's depth (HxW float32, m) and a :class:`PairVisibility` per pair (small, wide)."""

    seed: int
    depth_m: np.ndarray
    pairs: tuple[PairVisibility, ...]


def bench_scene(preset: str, seed: int, size: tuple[int, int]) -> Scene:
    """Scene ``seed`` of ``preset`` as ``write_virtual_set`` (``mbrig bench depth``) renders it:
    an ideal mount (rectified by construction) at ``size`` = (width, height) px."""
    return make_scene(preset, seed=int(seed)).with_ideal_mount().with_resolution(int(size[0]), int(size[1]))


def pair_visibility(scene: Scene, depth_m: np.ndarray, ref_mm: float, other_mm: float,
                    tolerance: float = OCCLUSION_TOLERANCE) -> PairVisibility:
    """Classify the pixels of the view at ``ref_mm`` (its exact depth ``depth_m``, HxW m, from
    :func:`render_depth`) against the view at ``other_mm``: out of the other frame, occluded in it
    (a surface nearer by more than ``tolerance`` x depth along the other camera's ray to the
    point), and their disparity (px)."""
    cam = scene.camera
    h, w = cam.height, cam.width
    xn, yn = camera_rays(cam)
    z = depth_m.astype(np.float64)
    p_ref = np.stack([z * xn, z * yn, z], axis=-1)  # the renderer's hit points, camera frame at ref_mm
    R0, t0 = scene.world_to_camera(ref_mm)
    R1, t1 = scene.world_to_camera(other_mm)
    M = R1 @ R0.T
    p = p_ref @ M.T + (t1 - M @ t0)
    z1 = p[..., 2]
    ahead = z1 > NEAR_M
    safe_z = np.where(ahead, z1, 1.0)
    x1, y1 = p[..., 0] / safe_z, p[..., 1] / safe_z
    xd, yd = distort_normalized(x1, y1, cam)
    u = cam.fx * xd + cam.cx
    v = cam.fy * yd + cam.cy
    out = ~ahead | (u < -0.5) | (u > w - 0.5) | (v < -0.5) | (v > h - 0.5)
    inside = np.flatnonzero(~out.ravel())
    occluded = np.zeros(h * w, bool)
    if inside.size:
        hit = cast_depth(scene, other_mm, x1.ravel()[inside], y1.ravel()[inside])
        occluded[inside] = hit < z1.ravel()[inside] * (1.0 - float(tolerance))
    u_ref = cam.fx * distort_normalized(xn.astype(np.float64), yn.astype(np.float64), cam)[0] + cam.cx  # the pixel centre, to ~1e-5 px
    disparity = np.where(ahead, u_ref - u, np.nan).astype(np.float32)
    return PairVisibility(occluded=occluded.reshape(h, w), out_of_frame=out, disparity_px=disparity)


def scene_stats(scene: Scene, positions_mm: Sequence[float], seed: int = -1,
                tolerance: float = OCCLUSION_TOLERANCE) -> SceneStats:
    """L (``positions_mm[0]``) against each other position: its depth and the pairs' visibility."""
    if len(positions_mm) < 2:
        raise UsageError(f"positions_mm: need the reference and at least one other position, got {list(positions_mm)}",
                         field="positions_mm")
    depth, _ = render_depth(scene, float(positions_mm[0]))
    pairs = tuple(pair_visibility(scene, depth, float(positions_mm[0]), float(p), tolerance) for p in positions_mm[1:])
    return SceneStats(seed=int(seed), depth_m=depth, pairs=pairs)


@dataclass(frozen=True, eq=False)
class SetStats:
    """Statistics of a set of scenes, per pair (index 0 small = L-R1, 1 wide = L-R2).

    ``occluded``, ``out_of_frame``: (n_scenes, n_pairs) fractions of L's pixels;
    ``disparity_percentiles_px``: (n_pairs, len(percentiles)) over every pixel of every scene,
    with ``disparity_max_px`` (n_pairs,); ``depth_counts``: L pixels per ``depth_bins_m`` bin."""

    preset: str | None
    size: tuple[int, int]
    positions_mm: tuple[float, ...]
    seeds: tuple[int, ...]
    occluded: np.ndarray
    out_of_frame: np.ndarray
    percentiles: tuple[float, ...]
    disparity_percentiles_px: np.ndarray
    disparity_max_px: np.ndarray
    depth_bins_m: tuple[float, ...]
    depth_counts: np.ndarray
    depth_min_m: float
    tolerance: float = OCCLUSION_TOLERANCE
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def baselines_mm(self) -> tuple[float, ...]:
        return tuple(abs(p - self.positions_mm[0]) for p in self.positions_mm[1:])

    def to_dict(self) -> dict[str, Any]:
        """Plain data for JSON (per scene and aggregated; infinite bin edges as null)."""
        pairs = []
        for k, name in enumerate(PAIRS[:len(self.baselines_mm)]):
            occ, oof = self.occluded[:, k], self.out_of_frame[:, k]
            pairs.append({
                "pair": name, "baseline_mm": self.baselines_mm[k],
                "occluded_mean": float(occ.mean()), "occluded_max": float(occ.max()),
                "occluded_max_seed": int(self.seeds[int(occ.argmax())]),
                "out_of_frame_mean": float(oof.mean()), "out_of_frame_max": float(oof.max()),
                "disparity_px": {f"p{q:g}": float(v) for q, v in zip(self.percentiles, self.disparity_percentiles_px[k])},
                "disparity_max_px": float(self.disparity_max_px[k]),
                "per_scene": [{"seed": s, "occluded": float(a), "out_of_frame": float(b)} for s, a, b in zip(self.seeds, occ, oof)],
            })
        total = max(int(self.depth_counts.sum()), 1)
        bins = [{"lo_m": lo, "hi_m": hi if math.isfinite(hi) else None, "pixels": int(c), "fraction": int(c) / total}
                for lo, hi, c in zip(self.depth_bins_m[:-1], self.depth_bins_m[1:], self.depth_counts)]
        return {"preset": self.preset, "size": list(self.size), "positions_mm": list(self.positions_mm),
                "scenes": len(self.seeds), "tolerance": self.tolerance, "pairs": pairs, "depth_histogram": bins,
                "depth_min_m": self.depth_min_m, **self.extra}


def _percentiles(values: np.ndarray, percentiles: Sequence[float]) -> tuple[np.ndarray, float]:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return np.full(len(percentiles), np.nan), math.nan
    return np.percentile(finite, list(percentiles)), float(finite.max())


def collect(scenes: Iterable[tuple[int, Scene]], positions_mm: Sequence[float], *, preset: str | None = None,
            bins_m: Sequence[float] | None = None, percentiles: Sequence[float] = PERCENTILES,
            tolerance: float = OCCLUSION_TOLERANCE) -> SetStats:
    """:class:`SetStats` of ``(seed, scene)`` pairs (all of one size) seen from ``positions_mm``
    (L first). Keeps one float32 disparity map per pair and scene for the pooled percentiles
    (256 KB a scene at 256x128)."""
    bins = tuple(float(b) for b in (bins_m or DEPTH_BINS_M.get(preset or "", DEFAULT_DEPTH_BINS_M)))
    seeds: list[int] = []
    occ: list[list[float]] = []
    oof: list[list[float]] = []
    disp: list[list[np.ndarray]] = [[] for _ in positions_mm[1:]]
    counts = np.zeros(len(bins) - 1, np.int64)
    depth_min = math.inf
    size: tuple[int, int] | None = None
    for seed, scene in scenes:
        s = scene_stats(scene, positions_mm, seed, tolerance)
        size = size or (scene.camera.width, scene.camera.height)
        seeds.append(int(seed))
        occ.append([float(p.occluded.mean()) for p in s.pairs])
        oof.append([float(p.out_of_frame.mean()) for p in s.pairs])
        for k, p in enumerate(s.pairs):
            disp[k].append(p.disparity_px.ravel())
        counts += np.histogram(s.depth_m, bins=np.asarray(bins))[0]
        depth_min = min(depth_min, float(s.depth_m.min()))
    if not seeds or size is None:
        raise UsageError("no scenes to take statistics of")
    pct = [_percentiles(np.concatenate(d), percentiles) for d in disp]
    return SetStats(preset=preset, size=size, positions_mm=tuple(float(p) for p in positions_mm), seeds=tuple(seeds),
                    occluded=np.asarray(occ), out_of_frame=np.asarray(oof), percentiles=tuple(float(q) for q in percentiles),
                    disparity_percentiles_px=np.stack([p[0] for p in pct]), disparity_max_px=np.asarray([p[1] for p in pct]),
                    depth_bins_m=bins, depth_counts=counts, depth_min_m=depth_min, tolerance=float(tolerance))


def _check_request(preset: str, n_scenes: int, size: tuple[int, int], positions_mm: Sequence[float] | None) -> tuple[float, ...]:
    if preset not in PRESETS:
        raise UsageError(f"preset {preset!r} unknown; one of {', '.join(PRESETS)}", field="preset")
    if int(n_scenes) <= 0:
        raise UsageError(f"scenes must be > 0, got {n_scenes}", field="scenes")
    if int(size[0]) <= 0 or int(size[1]) <= 0:
        raise UsageError(f"size must be positive (width, height) px, got {size[0]}x{size[1]}", field="size")
    positions = tuple(float(p) for p in (positions_mm if positions_mm is not None else PRESET_POSITIONS_MM[preset]))
    if len(positions) != 3 or not all(math.isfinite(p) for p in positions):
        raise UsageError(f"positions_mm must be three finite stage positions (L, R1, R2), got {list(positions)}",
                         field="positions_mm")
    return positions


def preset_stats(preset: str, n_scenes: int, size: tuple[int, int] = (256, 128), seed: int = 0,
                 positions_mm: Sequence[float] | None = None, *, bins_m: Sequence[float] | None = None,
                 tolerance: float = OCCLUSION_TOLERANCE) -> SetStats:
    """Statistics of scenes ``seed .. seed + n_scenes - 1`` of ``preset`` at ``size`` = (width,
    height) from ``positions_mm`` (default :data:`PRESET_POSITIONS_MM`): the scenes of
    ``write_virtual_set(out, n_scenes, preset, size, seed, positions_mm)``."""
    positions = _check_request(preset, n_scenes, size, positions_mm)
    scenes = ((seed + i, bench_scene(preset, seed + i, size)) for i in range(int(n_scenes)))
    return collect(scenes, positions, preset=preset, bins_m=bins_m, tolerance=tolerance)


def virtual_set_stats(session: str | os.PathLike[str], scenes: Sequence[int] | None = None, *,
                      tolerance: float = OCCLUSION_TOLERANCE) -> SetStats:
    """Statistics of a set folder written by ``write_virtual_set``: its scene folders ``i`` (or
    those of ``scenes``) are scenes ``seed + i`` of the preset, size and positions it records
    (recomputed from the scene descriptions: the folder keeps L's depth only)."""
    folder = SessionFolder(session)
    info = folder.session_info
    preset, seed = info.get("preset"), info.get("seed")
    if preset not in PRESETS or not isinstance(seed, int):
        raise UsageError(f"{folder.session_json}: not a virtual-rig set (no preset and seed recorded; "
                         "write one with write_virtual_set or mbrig bench depth)")
    rect_size = load_rig(folder.rig_path, require_camera=False).rect_size
    if rect_size is None:
        raise UsageError(f"{folder.rig_path}: no rect_size (not a set written by write_virtual_set)")
    size = (int(rect_size[0]), int(rect_size[1]))
    if scenes is None:
        scenes = [int(n) for n in RectifiedSet(folder.path).scene_names(digits_only=True)]
    positions = _check_request(preset, len(scenes), size, folder.positions_mm)
    stats = collect(((seed + i, bench_scene(preset, seed + i, size)) for i in scenes), positions, preset=preset,
                    tolerance=tolerance)
    stats.extra["set"] = str(folder.path)
    return stats


def summary_line(stats: SetStats) -> str:
    """One line: per pair the mean occluded % (max), out-of-frame % and disparity p50 / p99 (px),
    e.g. ``small 2 mm: occluded 0.03 % (max 0.4 %), out of frame 0.4 %, disparity p50 1.1 p99 3.6 px; wide ...``."""
    parts = []
    p50 = stats.percentiles.index(50.0) if 50.0 in stats.percentiles else None
    p99 = stats.percentiles.index(99.0) if 99.0 in stats.percentiles else None
    for k, b in enumerate(stats.baselines_mm):
        name = PAIRS[k] if k < len(PAIRS) else f"pair{k + 1}"
        text = (f"{name} {b:g} mm: occluded {100 * stats.occluded[:, k].mean():.2f} % (max {100 * stats.occluded[:, k].max():.2f} %), "
                f"out of frame {100 * stats.out_of_frame[:, k].mean():.2f} %")
        if p50 is not None and p99 is not None:
            d = stats.disparity_percentiles_px[k]
            text += f", disparity p50 {d[p50]:.2f} p99 {d[p99]:.2f} px"
        parts.append(text)
    return "; ".join(parts)
