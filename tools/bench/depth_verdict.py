"""The verdict on the paper's claim from per-scene results: ratios with paired bootstrap intervals
over test scenes and training seeds, and one word per goal.

Input: the per-scene rows of one or more ``mbrig bench depth`` folders (``OUT/eval/scenes.csv``: a
``seed`` column, then :data:`mbrig.train.evaluate.SCENE_CSV_FIELDS`). Several folders combine when
they were scored on the same test scenes (the same rendered set and split) with different training
seeds, e.g. seeds trained in different sessions.

The comparisons (each a ratio of means over seeds x scenes, :mod:`mbrig.train.paired_bootstrap`):

- **full**: multi / the best single model over the full range (the best taken in each replicate);
  the paper's goal is 24 % lower abs_rel (ratio <= 0.76); for rmse_log and δ<1.25, a gain;
- **near**: multi / single(small) over the nearest sub-range; goal: within 5 % (ratio <= 1.05);
- **far**: multi / single(wide) over the farthest sub-range; goal: within 5 %;
- **monodepth2** (when the table holds the Monodepth2-style baseline ``monodepth2_wide``, e.g. on
  street): multi / that baseline over the full range, the paper's own comparison; goal 24 % lower
  abs_rel, as for full. The baseline is not one of the "singles" of full (the paper's two
  single-baseline models), so full reads the same with or without it.

Each is given for the three co-primary metrics: abs_rel, rmse_log (errors, a ratio below 1 is a
gain) and δ<1.25 (``a1``, an accuracy, a ratio above 1 is a gain; its 5 % goals read ratio >= 1 / 1.05). A goal's word
is ``met`` when the whole interval lies on the goal's side, ``not met`` when it lies wholly on the
other side, else ``undecided``. Also: each model against the best prior per range (does it beat
both image-free priors?), each seed's own ratios and the sign of its gain, and the median-scaled
full-range ratio as a diagnostic (it removes each image's scale error, which these models, knowing
their baseline, are not meant to need).
"""

from __future__ import annotations

import csv
import gzip
import logging
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mbrig.errors import UsageError
from mbrig.train.metrics import LOWER_IS_BETTER
from mbrig.train.paired_bootstrap import (
    Interval,
    best_of_ratio_interval,
    difference_interval,
    gain_word,
    ratio_interval,
    verdict_word,
)

__all__ = ["SceneTable", "Comparison", "Verdict", "read_scene_rows", "load_table", "compute_verdict", "preset_difference",
           "verdict_markdown", "summary_words", "COPRIMARY", "SINGLES", "MONODEPTH2", "GOALS"]

log = logging.getLogger(__name__)

#: The metrics the verdict weighs, in its table's order.
COPRIMARY: tuple[str, ...] = ("abs_rel", "rmse_log", "a1")
METRIC_TITLES = {"abs_rel": "abs_rel", "rmse_log": "rmse_log", "a1": "δ<1.25"}
SINGLES: tuple[str, ...] = ("single_small", "single_wide")
#: the Monodepth2-style stereo baseline (``mbrig bench depth --models ...,monodepth2_wide``)
MONODEPTH2 = "monodepth2_wide"
TITLES = {"multi": "multi", "single_small": "single(small)", "single_wide": "single(wide)",
          "supervised": "supervised (oracle)", MONODEPTH2: "monodepth2-style(wide)"}
#: comparison -> (the other model(s), range role, error-ratio goal); the accuracy goal is 1 / it for
#: near and far (within 5 %), and 1 (a gain) for the full range, where the paper gives abs_rel only
GOALS: dict[str, tuple[tuple[str, ...], str, float]] = {
    "full": (SINGLES, "full", 0.76),
    "near": (("single_small",), "near", 1.05),
    "far": (("single_wide",), "far", 1.05),
    "monodepth2": ((MONODEPTH2,), "full", 0.76),
}
PRIOR_PREFIX = "prior"

Key = tuple[str, bool, bool, str]  # (run, pp, median_scaling, range label)


@dataclass
class SceneTable:
    """Per-scene values: ``data[(run, pp, median, range)][seed][scene] = {metric: value}``;
    ``ranges``: {label: (min, max)}; ``sources``: the files read."""

    data: dict[Key, dict[int, dict[str, dict[str, float]]]] = field(default_factory=dict)
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    sources: list[str] = field(default_factory=list)

    def role(self, which: str) -> str:
        """The label of the ``full`` (widest), ``near`` or ``far`` range."""
        labels = sorted(self.ranges, key=lambda k: (self.ranges[k][1] - self.ranges[k][0], self.ranges[k][0]))
        if not labels:
            raise UsageError("the per-scene table holds no depth range")
        full = labels[-1]
        parts = sorted(labels[:-1], key=lambda k: self.ranges[k][0]) or [full]
        return {"full": full, "near": parts[0], "far": parts[-1]}[which]

    def seeds(self, run: str) -> list[int]:
        found = {s for (r, pp, med, _), by_seed in self.data.items() if r == run and not pp and not med
                 for s in by_seed}
        return sorted(found)

    def runs(self) -> list[str]:
        return list(dict.fromkeys(k[0] for k in self.data))

    def values(self, run: str, range_label: str, metric: str, seeds: Sequence[int], *, median: bool = False,
               scenes: Sequence[str] | None = None) -> tuple[np.ndarray, list[str]]:
        """((len(seeds), scenes) array, scene keys): a run scored once (the priors) repeats for every seed."""
        by_seed = self.data.get((run, False, median, range_label), {})
        if not by_seed:
            raise UsageError(f"the per-scene table has no plain rows of {run!r} in {range_label}")
        keys = sorted(set().union(*[set(v) for v in by_seed.values()])) if scenes is None else list(scenes)
        rows = []
        for s in seeds:
            got = by_seed.get(s, by_seed[next(iter(by_seed))] if len(by_seed) == 1 else None)
            if got is None:
                raise UsageError(f"the per-scene table has no seed {s} of {run!r}")
            rows.append([got.get(k, {}).get(metric, math.nan) for k in keys])
        return np.asarray(rows, dtype=np.float64), keys


def read_scene_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of a per-scene CSV (``OUT/eval/scenes.csv``, or a gzipped copy ``.csv.gz``); a missing
    or foreign file is a UsageError."""
    path = Path(path)
    try:
        opener = gzip.open if path.suffix == ".gz" else open  # the copies kept in docs/bench are gzipped
        with opener(path, "rt", newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise UsageError(f"{path}: cannot read the per-scene results ({exc.strerror}); run `mbrig bench depth` "
                         "first, or give its OUT folder") from None
    need = {"seed", "run", "pp", "median_scaling", "range_min_m", "range_max_m", "scene", *COPRIMARY}
    if not rows or not need <= set(rows[0]):
        raise UsageError(f"{path}: not a per-scene result file of `mbrig bench depth` (needs columns "
                         f"{', '.join(sorted(need))})")
    return rows


def load_table(paths: Iterable[str | Path]) -> SceneTable:
    """One table from several per-scene files (a folder means its eval/scenes.csv). The same
    (run, seed, range, scene) in two files is a UsageError: a seed counts once."""
    table = SceneTable()
    for p in paths:
        p = Path(p)
        path = p / "eval" / "scenes.csv" if p.is_dir() else p
        table.sources.append(str(path))
        for row in read_scene_rows(path):
            _add_row(table, row, path)
    return table


def _add_row(table: SceneTable, row: dict[str, str], path: Path) -> None:
    lo, hi = float(row["range_min_m"]), float(row["range_max_m"])
    label = f"{lo:g}-{hi:g} {row.get('range_unit') or 'm'}"  # (files before the column: m)
    table.ranges[label] = (lo, hi)
    run = row["run"] if not row["run"].startswith(PRIOR_PREFIX) else f"{row['run']} ({row.get('model', '')})"
    key = (run, row["pp"] == "1", row["median_scaling"] == "1", label)
    seed = int(row["seed"])
    scenes = table.data.setdefault(key, {}).setdefault(seed, {})
    if row["scene"] in scenes:
        raise UsageError(f"{path}: {row['run']} seed {seed}, {label}, scene {row['scene']} is in two of the files "
                         "given; a training seed counts once")
    scenes[row["scene"]] = {m: float(row[m]) for m in COPRIMARY}


@dataclass(frozen=True)
class Comparison:
    """One cell of the verdict: ``name`` (full|near|far) for ``metric``, the interval, the goal on
    the ratio, its word, whether multi is better, and the other model (the best single for full)."""

    name: str
    metric: str
    range_label: str
    other: str
    interval: Interval
    goal: float
    goal_word: str
    gain: str
    means: tuple[float, float] = (math.nan, math.nan)  # (multi, the other) over seeds x scenes


@dataclass
class Verdict:
    """Everything :func:`compute_verdict` measured."""

    seeds: list[int]
    n_scenes: int
    comparisons: list[Comparison]
    per_seed: list[dict[str, Any]]
    priors: list[dict[str, Any]]
    diagnostic: Comparison | None
    n_boot: int
    missing: list[str] = field(default_factory=list)

    def cell(self, name: str, metric: str = "abs_rel") -> Comparison | None:
        return next((c for c in self.comparisons if c.name == name and c.metric == metric), None)


def _goal(name: str, metric: str) -> float:
    """The goal on the ratio: the paper's 24 % is an abs_rel figure, so over the full range the other
    metrics' goal is a gain (1); near and far, within 5 % (1.05 for an error, 1 / 1.05 for δ)."""
    goal = GOALS[name][2]
    if GOALS[name][1] == "full" and metric != "abs_rel":
        return 1.0
    return goal if LOWER_IS_BETTER[metric] else 1.0 / goal


def _compare(table: SceneTable, name: str, metric: str, seeds: Sequence[int], n_boot: int,
             median: bool = False, singles: tuple[str, ...] = SINGLES) -> Comparison:
    others, role, _ = GOALS[name]
    others = singles if name == "full" else others
    label = table.role(role)
    a, keys = table.values("multi", label, metric, seeds, median=median)
    lower = LOWER_IS_BETTER[metric]
    vals = {o: table.values(o, label, metric, seeds, median=median, scenes=keys)[0] for o in others}
    if len(vals) > 1:
        iv, best = best_of_ratio_interval(a, vals, lower_is_better=lower, n_boot=n_boot)
    else:
        best = others[0]
        iv = ratio_interval(a, vals[best], n_boot=n_boot)
    goal = _goal(name, metric)
    means = (float(np.nanmean(a)), float(np.nanmean(vals[best])))
    return Comparison(name, metric, label, best, iv, goal, verdict_word(iv, goal, lower), gain_word(iv, lower), means)


def compute_verdict(table: SceneTable, n_boot: int = 10000) -> Verdict:
    """The verdict over the seeds every compared model has (a seed that lacks a model is listed
    in ``missing`` and left out)."""
    present = [r for r in ("multi", *SINGLES, MONODEPTH2) if table.seeds(r)]
    if "multi" not in present or not any(s in present for s in SINGLES):
        raise UsageError("the verdict needs per-scene rows of multi and at least one single model "
                         f"(found {', '.join(table.runs()) or 'none'})")
    common = sorted(set.intersection(*[set(table.seeds(r)) for r in present]))
    missing = [f"{r} seed {s}" for r in present for s in table.seeds(r) if s not in common]
    if not common:
        raise UsageError(f"no training seed has all of {', '.join(present)}")
    singles = tuple(s for s in SINGLES if s in present)
    comps = [_compare(table, name, m, common, n_boot, singles=singles) for name in GOALS for m in COPRIMARY
             if all(o in present for o in GOALS[name][0]) or name == "full"]
    n_scenes = comps[0].interval.n_scenes
    diag = None
    if table.data.get(("multi", False, True, table.role("full"))):
        diag = _compare(table, "full", "abs_rel", common, n_boot, median=True, singles=singles)
    return Verdict(common, n_scenes, comps, _per_seed(table, common, singles), _priors(table, common, n_boot), diag,
                   n_boot, missing)


def _per_seed(table: SceneTable, seeds: Sequence[int], singles: tuple[str, ...]) -> list[dict[str, Any]]:
    """Each seed's full-sample means per model and range (abs_rel) and its full/near/far ratios
    (NaN where the model of a ratio is not in the table)."""
    out = []
    for s in seeds:
        means: dict[tuple[str, str], float] = {}
        for run in ("multi", *singles):
            for role in ("full", "near", "far"):
                v, _ = table.values(run, table.role(role), "abs_rel", [s])
                means[(run, role)] = float(np.nanmean(v))
        best = min(singles, key=lambda r: means[(r, "full")])
        full = means[("multi", "full")] / means[(best, "full")]

        def ratio(role: str, other: str) -> float:
            return means[("multi", role)] / means[(other, role)] if (other, role) in means else math.nan

        out.append({"seed": s, "means": means, "best_single": best, "full": full,
                    "near": ratio("near", "single_small"), "far": ratio("far", "single_wide"), "gain": full < 1.0})
    return out


def _priors(table: SceneTable, seeds: Sequence[int], n_boot: int) -> list[dict[str, Any]]:
    """Each trained model / the best prior per range (abs_rel), the best prior taken per replicate."""
    priors = [r for r in table.runs() if r.startswith(PRIOR_PREFIX)]
    if not priors:
        return []
    out = []
    for run in [r for r in ("multi", *SINGLES, MONODEPTH2, "supervised") if table.seeds(r)]:
        run_seeds = [s for s in seeds if s in table.seeds(run)] or table.seeds(run)[:1]
        for role in ("near", "far", "full"):
            label = table.role(role)
            a, keys = table.values(run, label, "abs_rel", run_seeds)
            refs = {p: table.values(p, label, "abs_rel", run_seeds, scenes=keys)[0] for p in priors}
            iv, best = best_of_ratio_interval(a, refs, n_boot=n_boot)
            out.append({"run": run, "range": label, "role": role, "best_prior": best, "interval": iv,
                        "word": gain_word(iv), "seeds": list(run_seeds)})
    return out


_NAMES = {"full": "full range: multi / best single", "near": "near: multi / single(small)",
          "far": "far: multi / single(wide)", "monodepth2": "full range: multi / monodepth2-style(wide)"}


def _goal_text(c: Comparison) -> str:
    if GOALS[c.name][1] == "full" and c.metric != "abs_rel":
        return ("< 1" if LOWER_IS_BETTER[c.metric] else "> 1") + " (a gain)"
    return f"{'<=' if LOWER_IS_BETTER[c.metric] else '>='} {c.goal:.3g}"


def verdict_markdown(v: Verdict) -> str:
    """The verdict as markdown: the goals table, each seed's ratios, the models against the priors."""
    seeds = ",".join(map(str, v.seeds))
    lines = [f"Paired bootstrap, {v.n_boot} replicates over {len(v.seeds)} training seed(s) ({seeds}) x "
             f"{v.n_scenes} test scenes; 95 % percentile intervals of the ratio of means.", "",
             "| comparison | range | metric | ratio [95 % interval] | goal | goal | multi is |",
             "|---|---|---|---:|---|---|---|"]
    for c in v.comparisons:
        other = f" ({TITLES.get(c.other, c.other)})" if c.name == "full" else ""
        lines.append(f"| {_NAMES[c.name]}{other} | {c.range_label} | {METRIC_TITLES[c.metric]} | {c.interval.text()} | "
                     f"{_goal_text(c)} | **{c.goal_word}** | {c.gain} |")
    if v.diagnostic is not None:
        d = v.diagnostic
        lines.append(f"| diagnostic, median-scaled: multi / best single ({TITLES.get(d.other, d.other)}) | "
                     f"{d.range_label} | abs_rel | {d.interval.text()} | - | - | {d.gain} |")
    lines += ["", "| training seed | multi / best single (full) | best single | near ratio | far ratio | gain |",
              "|---:|---:|---|---:|---:|---|"]
    for p in v.per_seed:
        lines.append(f"| {p['seed']} | {p['full']:.3f} | {TITLES[p['best_single']]} | {p['near']:.3f} | {p['far']:.3f} | "
                     f"{'multi better' if p['gain'] else 'multi worse'} |")
    if v.priors:
        lines += ["", "| model | range | model / best prior, abs_rel [95 % interval] | best prior | beats the priors |",
                  "|---|---|---:|---|---|"]
        for p in v.priors:
            word = {"better": "yes", "worse": "no"}.get(p["word"], "undecided")
            lines.append(f"| {TITLES.get(p['run'], p['run'])} | {p['range']} | {p['interval'].text()} | "
                         f"{p['best_prior']} | {word} |")
    if v.missing:
        lines += ["", f"Left out (a seed without every compared model): {', '.join(v.missing)}."]
    return "\n".join(lines) + "\n"


def summary_words(v: Verdict, change: str = "") -> str:
    """The SUMMARY line's verdict: the full-range ratio with its interval (``change``: e.g. "12.8 %
    lower"), each of the paper's three goals (abs_rel) with its word, the near and far ratios, and
    the co-primary metrics' gain words on the full range."""
    full, near, far = v.cell("full"), v.cell("near"), v.cell("far")
    parts = [f"{full.interval.text()} ({change + '; ' if change else ''}goal 24 % lower: {full.goal_word})"]
    for name, c in (("near multi/single(small)", near), ("far multi/single(wide)", far)):
        if c is not None:
            parts.append(f"{name} {c.interval.text()} (goal within 5 %: {c.goal_word})")
    if (md2 := v.cell("monodepth2")) is not None:
        parts.append(f"multi/monodepth2-style(wide) {md2.interval.text()} (goal 24 % lower: {md2.goal_word})")
    co = [f"{METRIC_TITLES[m]} {c.gain}" for m in COPRIMARY if (c := v.cell("full", m)) is not None]
    return "; ".join(parts) + f"; multi vs best single: {', '.join(co)}; {len(v.seeds)} seed(s) x {v.n_scenes} test scenes"


def _full_range_sides(table: SceneTable, metric: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(multi, {single: values}) over the full range, on the seeds every one of them has."""
    present = [r for r in ("multi", *SINGLES) if table.seeds(r)]
    if "multi" not in present or len(present) < 2:
        raise UsageError("a comparison needs per-scene rows of multi and a single model in each table")
    seeds = sorted(set.intersection(*[set(table.seeds(r)) for r in present]))
    label = table.role("full")
    a, keys = table.values("multi", label, metric, seeds)
    return a, {o: table.values(o, label, metric, seeds, scenes=keys)[0] for o in present[1:]}


def preset_difference(table: SceneTable, other: SceneTable, metric: str = "abs_rel",
                      n_boot: int = 10000) -> tuple[Interval, Interval, Interval]:
    """(this table's full-range multi / best single, the other's, this minus the other) for two
    benchmarks on different scenes (e.g. the cluttered preset against small-objects), each
    resampled on its own (:func:`mbrig.train.paired_bootstrap.difference_interval`). For an error
    metric, a difference below 0 means multi gains more here than in the other table."""
    here, there = _full_range_sides(table, metric), _full_range_sides(other, metric)
    lower = LOWER_IS_BETTER[metric]
    return (best_of_ratio_interval(*here, lower_is_better=lower, n_boot=n_boot)[0],
            best_of_ratio_interval(*there, lower_is_better=lower, n_boot=n_boot)[0],
            difference_interval(there, here, lower_is_better=lower, n_boot=n_boot))
