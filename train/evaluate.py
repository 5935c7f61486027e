"""Evaluation as the paper's Table I: runs x depth ranges, Eigen metrics, optional +pp rows.

For each model (a trained run or its baselines) and each test scene of the rectified sessions
given, the reference view L is resized to the model's training size, decoder 3 (or the single
model's decoder) predicts disparity as a fraction of width, the disparity is resized to the
ground truth's resolution and converted to metric depth with the session's rectified focal
length and the measured baseline of the model's disparity (the wide one for the multi model),
then compared with ``depth.png`` per range (see :mod:`mbrig.train.metrics`). A set whose ground
truth is disparity (``disparity.png``, no f * B known) is scored in disparity by the same metrics
(:mod:`mbrig.train.eval_disparity`); its rows' ranges are in px and its notes say so.

The result is one table (:func:`format_markdown`, best value of each column in bold within each
range; :func:`write_csv`) and the qualitative figure (:mod:`mbrig.train.eval_figure`).
"""

from __future__ import annotations

import csv
import io
import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mbrig.fileio import atomic_write_text
from mbrig.formats.rigfile import RIG_FILE
from mbrig.train.data import SceneRef, discover_scenes, read_depth_m, read_rgb, read_rig_info, resolve_split
from mbrig.train.errors import DatasetError
from mbrig.train.eval_disparity import DISPARITY, UNIT, DisparityScorer, disparity_notes, ground_truth_kind
from mbrig.train.geometry import RigGeometry
from mbrig.train.metrics import LOWER_IS_BETTER, METRIC_NAMES, DepthRange, MetricAccumulator, image_metrics
from mbrig.train.predict import LoadedModel, infer_disparity
from mbrig.train.references import GT_SATURATED_M, PriorReference

__all__ = [
    "EvalConfig",
    "EvalRow",
    "SceneRow",
    "EvalResult",
    "FigureSample",
    "session_geometry",
    "select_scenes",
    "evaluate_models",
    "format_markdown",
    "format_csv",
    "write_csv",
    "SCENE_CSV_FIELDS",
    "format_scene_csv",
    "write_scene_csv",
    "METRIC_HEADERS",
    "GT_SATURATED_M",
]

log = logging.getLogger(__name__)


#: Column headers of the table, as the paper prints them.
METRIC_HEADERS: dict[str, str] = {
    "abs_rel": "Abs Rel",
    "sq_rel": "Sq Rel",
    "rmse": "RMSE",
    "rmse_log": "RMSE log",
    "a1": "δ<1.25",
    "a2": "δ<1.25²",
    "a3": "δ<1.25³",
}


@dataclass(frozen=True)
class EvalConfig:
    """What an evaluation is asked (``mbrig eval``'s flags; the same for every model and reference).

    Scenes: ``split`` (test, val, train, all) of ``split_file`` (None: the run's split.json, else
    its seeded split; used by :func:`mbrig.train.eval_report.evaluate_runs`). Scoring:
    ``ranges`` (empty: the sessions' preset's, :func:`mbrig.train.eval_report.default_ranges`),
    ``pp`` (also the +pp rows), ``median_scaling`` (per image, a diagnostic), ``figure_scenes``
    (kept for the qualitative figure), ``size`` (H, W) the models run at (None: each its own),
    ``device``, and ``fx_px`` / ``baselines_mm`` in place of the rig's."""

    split: str = "test"
    split_file: str | Path | None = None
    ranges: tuple[DepthRange, ...] = ()
    pp: bool = False
    median_scaling: bool = False
    figure_scenes: int = 2
    size: tuple[int, int] | None = None
    device: str = "cpu"
    fx_px: float | None = None
    baselines_mm: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "ranges", tuple(self.ranges))
        if self.baselines_mm is not None:
            object.__setattr__(self, "baselines_mm", tuple(float(b) for b in self.baselines_mm))

    @property
    def pp_modes(self) -> tuple[bool, ...]:
        """(False,) for the plain rows only, (False, True) with the +pp rows."""
        return (False, True) if self.pp else (False,)


@dataclass(frozen=True)
class EvalRow:
    """One line of the table: a model variant in one depth range, averaged over images."""

    label: str  # the run's name
    model: str  # "multi", "single(small)", ...
    pp: bool
    median_scaling: bool
    depth_range: DepthRange
    metrics: dict[str, float]
    n_images: int
    source: str = ""

    @property
    def method(self) -> str:
        """``RUN (multi) +pp`` etc.; median-scaled rows end with ``, median``."""
        s = f"{self.label} ({self.model})"
        if self.pp:
            s += " +pp"
        if self.median_scaling:
            s += " [median-scaled]"
        return s


@dataclass(frozen=True)
class SceneRow:
    """One model variant's errors on one scene in one depth range: the per-image metrics whose
    mean over scenes is the table's :class:`EvalRow` (``n_pixels``: the valid ground-truth pixels
    of the range in that image). The rows a paired bootstrap resamples
    (:mod:`mbrig.train.paired_bootstrap`)."""

    label: str
    model: str
    pp: bool
    median_scaling: bool
    depth_range: DepthRange
    scene: str
    metrics: dict[str, float]
    n_pixels: int


@dataclass(frozen=True)
class FigureSample:
    """What the qualitative figure shows for one scene: the input, the ground truth, and for each
    model (by index) the disparity (fraction of width) and the depth (m), at the image size."""

    key: str
    image_rgb: np.ndarray
    gt_depth_m: np.ndarray
    disp_frac: list[np.ndarray]
    depth_m: list[np.ndarray]
    geometry: RigGeometry


@dataclass
class EvalResult:
    """All rows, in model order then variant then range, plus the figure samples."""

    rows: list[EvalRow]
    ranges: tuple[DepthRange, ...]
    scenes: list[str]
    models: list[str]
    figure_samples: list[FigureSample] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    scene_rows: list[SceneRow] = field(default_factory=list)


def session_geometry(session: str | Path, width_hint: int | None = None,
                     fx_px: float | None = None, baselines_mm: Sequence[float] | None = None) -> RigGeometry:
    """Rectified focal length and baselines of a session (rig.json / session.json plan).

    ``width_hint``: the rectified image width, used when rig.json has K_rect but no rect_size;
    ``fx_px`` / ``baselines_mm`` override what the files say (``--focal-px``, ``--baselines-mm``).
    """
    session = Path(session)
    info = read_rig_info(session).with_overrides(fx_px, baselines_mm)
    if info.focal_px is None or (info.rect_size is None and width_hint is None):
        raise DatasetError(f"{session}/{RIG_FILE}: no K_rect (rectified focal length); run `mbrig calibrate` or pass --focal-px")
    geometry = info.geometry(f"{session}/{RIG_FILE}", width_hint)
    if geometry is None:
        raise DatasetError(f"{session}: no baselines in {RIG_FILE} nor positions_mm in session.json; pass --baselines-mm SMALL,WIDE")
    return geometry


def select_scenes(sessions: Sequence[str | Path], split: str = "test", split_file: str | Path | None = None,
                  data_cfg: Any = None) -> list[SceneRef]:
    """The scenes to evaluate: ``split`` ("test", "val", "train" or "all") of the sessions.

    With a split file, its lists; without, the trainer's automatic by-scene split with the run's
    seed and fractions (``data_cfg``: its DataConfig), which reproduces the training split when the
    same sessions are given. Only scenes with ground truth (``depth.png`` or
    ``disparity.png``) are kept.
    """
    scenes: list[SceneRef] = []
    for s in sessions:
        scenes.extend(discover_scenes(s))
    if split != "all":
        kw: dict[str, Any] = {}
        if data_cfg is not None:
            kw = dict(seed=int(getattr(data_cfg, "split_seed", 0)),
                      val_fraction=float(getattr(data_cfg, "val_fraction", 0.1)),
                      test_fraction=float(getattr(data_cfg, "test_fraction", 0.1)))
        parts = resolve_split(scenes, split_file, **kw)
        if split not in parts:
            raise DatasetError(f"split {split!r} is unknown: use test, val, train or all", field="split")
        if not parts[split]:
            raise DatasetError(
                f"the {split} split of {', '.join(map(str, sessions))} holds no scene ({len(scenes)} scene(s) in all, too "
                "few for the automatic split, or none listed in the split file); use --split all or more scenes")
        scenes = parts[split]
    with_gt = [s for s in scenes if s.depth is not None or s.disparity is not None]
    if len(with_gt) < len(scenes):
        log.warning("%d of %d scenes have no ground truth (depth.png, disparity.png) and are skipped",
                    len(scenes) - len(with_gt), len(scenes))
    if not with_gt:
        which = "" if split == "all" else f"{split} "
        raise DatasetError(
            f"no {which}scene with ground truth (rectified/NNNN/depth.png) in {', '.join(map(str, sessions))}; "
            "evaluate on a virtual-rig session or one with measured depth"
            + ("" if split == "all" else ", or use --split all"))
    return with_gt


def _scene_inputs(scene: SceneRef, geo_cache: dict[Path, RigGeometry], fx_px: float | None,
                  baselines_mm: Sequence[float] | None) -> tuple[np.ndarray, np.ndarray, RigGeometry]:
    """(L image, ground-truth depth with the saturated values made invalid, geometry at its width)."""
    image = read_rgb(scene.L)
    assert scene.depth is not None
    gt = read_depth_m(scene.depth)
    # 65535 mm is the format's ceiling: a saturated value, not a measurement (street scenes)
    gt[gt >= GT_SATURATED_M] = 0.0
    if scene.session not in geo_cache:
        geo_cache[scene.session] = session_geometry(scene.session, image.shape[1], fx_px, baselines_mm)
    # the rectified focal length at the ground truth's width
    return image, gt, geo_cache[scene.session].at_width(gt.shape[1])


def _valid_pixels(gt: np.ndarray, r: DepthRange) -> int:
    """The ground-truth pixels :func:`mbrig.train.metrics.image_metrics` scores in range ``r``."""
    return int(np.count_nonzero(np.isfinite(gt) & (gt > 0) & (gt >= r.min_m) & (gt <= r.max_m)))


class _SceneAcc:
    """The table's accumulator plus the per-scene record: ``add(key, scene, gt, range, metrics)``."""

    def __init__(self) -> None:
        self.acc = MetricAccumulator()
        self.per_scene: list[tuple[Any, str, DepthRange, dict[str, float], int]] = []

    def add(self, key: Any, scene: str, gt: np.ndarray, r: DepthRange, metrics: dict[str, float] | None) -> None:
        self.acc.add(key, metrics)
        if metrics is not None:
            m = {k: v for k, v in metrics.items() if k != "scale"}
            self.per_scene.append((key, scene, r, m, _valid_pixels(gt, r)))


def _score_models(models: Sequence[LoadedModel], image: np.ndarray, gt: np.ndarray,
                  convert: Callable[[np.ndarray, str], np.ndarray], config: EvalConfig, acc: "_SceneAcc", scene: str,
                  keep: bool) -> tuple[list[np.ndarray], list[np.ndarray]] | None:
    """Add every model variant's metrics of one scene to ``acc`` (keys (model index, pp, range));
    ``convert(disp_frac, pair)``: the ground truth's quantity (depth in m, or disparity in px); with
    ``keep``, return the plain variants' (disparities, depths) for the figure."""
    fig_disp: list[np.ndarray] = []
    fig_depth: list[np.ndarray] = []
    for mi, m in enumerate(models):
        for pp in config.pp_modes:
            disp = infer_disparity(m, image, pp=pp, size=config.size)
            if disp.shape != gt.shape:
                disp = cv2.resize(disp, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_LINEAR)
            depth = convert(disp, m.depth_pair)
            for r in config.ranges:
                acc.add((mi, pp, r), scene, gt, r, image_metrics(depth, gt, r, median_scaling=config.median_scaling))
            if keep and not pp:
                fig_disp.append(disp)
                fig_depth.append(depth)
    return (fig_disp, fig_depth) if keep and len(fig_disp) == len(models) else None


def _mean_row(acc: MetricAccumulator, key: Any, label: str, model: str, pp: bool, median_scaling: bool,
              r: DepthRange, source: str) -> EvalRow:
    mean = acc.mean(key)
    n_img = int(mean.pop("n_images"))
    mean.pop("scale", None)
    return EvalRow(label, model, pp, median_scaling, r, mean, n_img, source)


def evaluate_models(models: Sequence[LoadedModel], scenes: Sequence[SceneRef], config: EvalConfig, *,
                    progress: Callable[[Iterable[Any]], Iterable[Any]] | None = None,
                    references: Sequence[PriorReference] = ()) -> EvalResult:
    """Evaluate every model variant on every scene; per-image metrics averaged per range of
    ``config.ranges`` (which must be given here).

    ``config.pp``: the +pp rows too. ``config.figure_scenes`` scenes (spread over the list) keep
    their predictions for the qualitative figure. ``references``: prior-only predictors
    (:mod:`mbrig.train.references`, fitted on the training split) scored by the same code after
    the models, one plain row per range each (Method ``prior (...)``).
    """
    if not models and not references:
        raise DatasetError("no model to evaluate: pass at least one RUN")
    if not config.ranges:
        raise DatasetError("no depth range to evaluate in: give the ranges (e.g. 0.1-0.5,0.5-2)")
    ranges, median_scaling, figure_scenes = config.ranges, config.median_scaling, config.figure_scenes
    rec = _SceneAcc()
    acc = rec.acc
    geo_cache: dict[Path, RigGeometry] = {}
    n = len(scenes)
    pick = set(np.linspace(0, n - 1, num=min(figure_scenes, n)).round().astype(int).tolist()) if figure_scenes > 0 and models else set()
    samples: list[FigureSample] = []
    it: Iterable[Any] = list(enumerate(scenes))
    if progress is not None:
        it = progress(it)
    far_end = max(r.max_m for r in ranges)
    counts = np.zeros(2, np.int64)  # valid ground-truth pixels, those beyond every range
    scorer = _disparity_scorer(scenes, ranges, config)
    for i, scene in it:
        if scorer is not None:
            image, gt, ratio = scorer.inputs(scene)
            geo_gt, convert = None, (lambda d, pair, r=ratio: scorer.wide_px(d, pair, r))
            counts += scorer.outside(gt, ranges)
        else:
            image, gt, geo_gt = _scene_inputs(scene, geo_cache, config.fx_px, config.baselines_mm)
            convert = geo_gt.depth
            counts += (np.count_nonzero(gt > 0), np.count_nonzero(gt > far_end))
        fig = _score_models(models, image, gt, convert, config, rec, scene.key, i in pick and geo_gt is not None)
        for ri, ref in enumerate(references):
            depth = ref.predict(gt.shape)
            for r in ranges:
                rec.add(("ref", ri, r), scene.key, gt, r, image_metrics(depth, gt, r, median_scaling=median_scaling))
        if fig is not None and geo_gt is not None:
            samples.append(FigureSample(scene.key, image, gt, fig[0], fig[1], geo_gt))
    rows = [_mean_row(acc, (mi, pp, r), m.label, m.description, pp, median_scaling, r, m.source)
            for mi, m in enumerate(models) for pp in config.pp_modes for r in ranges]
    rows += [_mean_row(acc, ("ref", ri, r), ref.label, ref.model, False, median_scaling, r, ref.source)
             for ri, ref in enumerate(references) for r in ranges]
    notes = _notes(acc, geo_cache, ranges, models, references, median_scaling)
    if scorer is not None:  # the depth notes' first lines (the conversion, median scaling) do not apply
        notes = disparity_notes(scorer, median_scaling) + notes[2:]
    if counts[1]:
        notes.append(scorer.outside_note(counts, ranges) if scorer is not None else
                     f"{counts[1] / counts[0]:.1%} of the valid ground-truth pixels lie beyond {far_end:g} m, the end of "
                     "the farthest range, and are not scored (give --ranges to include them)")
        log.warning("%s", notes[-1])
    return EvalResult(rows, ranges, [s.key for s in scenes], [m.label for m in models], samples, notes,
                      _scene_rows(rec, models, references, median_scaling))


def _disparity_scorer(scenes: Sequence[SceneRef], ranges: Sequence[DepthRange], config: EvalConfig) -> DisparityScorer | None:
    """A scorer when the scenes' ground truth is disparity (ranges then in px), else None. A focal
    length or baselines given for a disparity set would do nothing there (no f * B is used), so they
    are refused rather than ignored."""
    disparity = ground_truth_kind(scenes) == DISPARITY
    if any((r.unit == UNIT) != disparity for r in ranges):
        want = "disparity ranges in px (--ranges is read as px there)" if disparity else "depth ranges in m"
        raise DatasetError(f"the ground truth is {'disparity' if disparity else 'depth'}: give {want}", field="ranges")
    given = [name for name in ("fx_px", "baselines_mm") if getattr(config, name) is not None]
    if disparity and given:
        raise DatasetError("the ground truth is disparity, scored with no focal length or baseline in mm: a focal "
                           "length or baselines given would change nothing; leave them out", field=given[0])
    return DisparityScorer() if disparity else None


def _scene_rows(rec: "_SceneAcc", models: Sequence[LoadedModel], references: Sequence[PriorReference],
                median_scaling: bool) -> list[SceneRow]:
    """The per-scene record as rows, in the table's row order (model, variant, range), then scene order."""
    def who(key: Any) -> tuple[str, str, bool]:
        if key[0] == "ref":
            ref = references[key[1]]
            return ref.label, ref.model, False
        m = models[key[0]]
        return m.label, m.description, bool(key[1])

    order = {k: i for i, k in enumerate(dict.fromkeys(k for k, *_ in rec.per_scene))}
    ranked = sorted(enumerate(rec.per_scene), key=lambda t: (order[t[1][0]], t[0]))
    return [SceneRow(*who(key), median_scaling, r, scene, m, n) for _, (key, scene, r, m, n) in ranked]


def _notes(acc: MetricAccumulator, geo_cache: dict[Path, RigGeometry], ranges: Sequence[DepthRange],
           models: Sequence[LoadedModel], references: Sequence[PriorReference], median_scaling: bool) -> list[str]:
    notes = [f"{g.source}: f = {g.fx_px:.2f} px at width {g.width_px}, baselines {g.small_mm:g} / {g.wide_mm:g} mm"
             for g in geo_cache.values()]
    notes.append("depth = f_px * B / (disp_frac * W); B = the wide baseline for multi, single(wide) and the "
                 "supervised oracle, the small one for single(small)")
    notes.append("median scaling: ON (per image, marked [median-scaled])" if median_scaling else "no median scaling (metric depth from the measured baselines)")
    for ref in references:
        notes.append(f"{ref.method}: never sees the test image, fitted on the {ref.source}")
    keys = [(mi, False) for mi in range(len(models))] + [("ref", ri) for ri in range(len(references))]
    empty = [r for r in ranges if all(acc.count((*k, r)) == 0 for k in keys)]
    for r in empty:
        notes.append(f"range {r.label}: no ground-truth pixel of any test image falls in it")
    return notes


def _fmt(v: float) -> str:
    if not math.isfinite(v):
        return "-"
    return f"{v:.4f}" if abs(v) < 10 else f"{v:.3f}"


def _best_printed(printed: Sequence[dict[str, str]]) -> dict[str, float]:
    """The best printed value of each metric column (lower or higher is better as it says)."""
    best: dict[str, float] = {}
    for name in METRIC_NAMES:
        vals = [float(p[name]) for p in printed if p[name] != "-"]
        if vals:
            best[name] = min(vals) if LOWER_IS_BETTER[name] else max(vals)
    return best


def format_markdown(result: EvalResult) -> str:
    """The table in markdown: a block per depth range, the best of each column in bold.

    Values are compared as printed (4 decimals), so ties are all bold; a block of one row has
    no bold.
    """
    header = ["Range", "Method", *[METRIC_HEADERS[m] for m in METRIC_NAMES], "Images"]
    arrows = ["", "", *["↓" if LOWER_IS_BETTER[m] else "↑" for m in METRIC_NAMES], ""]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * 2 + ["---:"] * (len(header) - 2)) + "|",
             "| " + " | ".join(arrows) + " |"]
    for r in result.ranges:
        block = [row for row in result.rows if row.depth_range == r]
        printed = [{m: _fmt(row.metrics.get(m, float("nan"))) for m in METRIC_NAMES} for row in block]
        best = _best_printed(printed)
        for row, p in zip(block, printed):
            cells = []
            for m in METRIC_NAMES:
                s = p[m]
                if len(block) > 1 and s != "-" and float(s) == best.get(m):
                    s = f"**{s}**"
                cells.append(s)
            lines.append(f"| {r.label} | {row.method} | " + " | ".join(cells) + f" | {row.n_images} |")
    return "\n".join(lines) + "\n"


#: ``range_min_m`` / ``range_max_m`` are the range's ends in ``range_unit``: m, or px for a set
#: without metric depth (:mod:`mbrig.train.eval_disparity`); files written before 2026-12-25 have
#: no ``range_unit`` column (their disparity rows held px all the same).
CSV_FIELDS: tuple[str, ...] = ("run", "model", "pp", "median_scaling", "range_min_m", "range_max_m", "range_unit",
                               *METRIC_NAMES, "n_images", "checkpoint")


def format_csv(result: EvalResult) -> str:
    """The table as CSV: one line per (model, variant, range), full precision."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for row in result.rows:
        w.writerow([row.label, row.model, int(row.pp), int(row.median_scaling), f"{row.depth_range.min_m:g}",
                    f"{row.depth_range.max_m:g}", row.depth_range.unit, *[repr(float(row.metrics.get(m, float("nan")))) for m in METRIC_NAMES],
                    row.n_images, row.source])
    return buf.getvalue()


def write_csv(result: EvalResult, path: str | Path) -> Path:
    """Write :func:`format_csv` atomically."""
    return atomic_write_text(path, format_csv(result))


SCENE_CSV_FIELDS: tuple[str, ...] = ("run", "model", "pp", "median_scaling", "range_min_m", "range_max_m", "range_unit",
                                     "scene", *METRIC_NAMES, "n_pixels")


def format_scene_csv(result: EvalResult, extra: dict[str, str] | None = None) -> str:
    """The per-scene rows as CSV (one line per model variant x range x scene, full precision); the
    mean of a metric over the scenes of one (run, model, pp, median_scaling, range) is the table's
    value. ``extra``: constant columns put first (e.g. {"seed": "0"})."""
    extra = dict(extra or {})
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow([*extra, *SCENE_CSV_FIELDS])
    for row in result.scene_rows:
        w.writerow([*extra.values(), row.label, row.model, int(row.pp), int(row.median_scaling),
                    f"{row.depth_range.min_m:g}", f"{row.depth_range.max_m:g}", row.depth_range.unit, row.scene,
                    *[repr(float(row.metrics.get(m, float("nan")))) for m in METRIC_NAMES], row.n_pixels])
    return buf.getvalue()


def write_scene_csv(result: EvalResult, path: str | Path, extra: dict[str, str] | None = None) -> Path:
    """Write :func:`format_scene_csv` atomically."""
    return atomic_write_text(path, format_scene_csv(result, extra))
