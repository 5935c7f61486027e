"""Paired bootstrap intervals for comparing depth models over test scenes and training seeds.

The table's value of a model in a depth range is the mean over test scenes of the per-image
error (:mod:`mbrig.train.metrics`), so a comparison of two models is a ratio of means. Its
uncertainty comes from two sources: which scenes were drawn for the test split, and which
training seed each model happened to get. :func:`ratio_interval` resamples both, paired: one
replicate draws ``S`` seeds with replacement from the ``S`` seeds and ``N`` scenes with
replacement from the ``N`` scenes, and takes the *same* draws for every model, so that a scene
that is hard for one model is hard for the other in the same replicate (the pairing removes the
scene-difficulty variance the two models share). With one seed only scenes are resampled: the
interval then says nothing about the seed-to-seed spread.

Against the better of several models ("the best single baseline") each replicate takes the
better of them *in that replicate* (:func:`best_of_ratio_interval`), so the interval carries the
choice of the best one too (a fixed choice made on the full sample would be optimistic).

The interval is the percentile one (2.5 and 97.5 % of the replicates for 95 %). Everything is
numpy and deterministic for a given ``seed``.

Arrays: ``values`` (S, N) float, one row per training seed, one column per test scene, the same
scenes in the same order for every model; NaN marks a scene with no valid pixel in the range (it
is then dropped for every model, as the table drops it).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

__all__ = ["Interval", "ratio_interval", "best_of_ratio_interval", "difference_interval", "verdict_word", "gain_word", "resample_indices"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Interval:
    """A ratio of means (``value``, on the full sample) with its bootstrap interval [lo, hi] at
    ``level`` (e.g. 0.95), from ``n_boot`` replicates over ``n_seeds`` x ``n_scenes``."""

    value: float
    lo: float
    hi: float
    level: float
    n_boot: int
    n_seeds: int
    n_scenes: int

    def text(self, digits: int = 3) -> str:
        """``0.872 [0.801, 0.944]``."""
        return f"{self.value:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]"


def _as_2d(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"values must be (seeds, scenes) with at least one of each, got shape {a.shape}")
    return a


def _paired(arrays: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The arrays with the scenes that are NaN in any of them dropped (same shape required)."""
    out = {k: _as_2d(v) for k, v in arrays.items()}
    shapes = {v.shape for v in out.values()}
    if len(shapes) != 1:
        raise ValueError(f"paired values need one shape (seeds, scenes); got {sorted(shapes)}")
    keep = np.all(np.stack([np.all(np.isfinite(v), axis=0) for v in out.values()]), axis=0)
    if not keep.any():
        raise ValueError("no scene has a finite value for every model")
    return {k: v[:, keep] for k, v in out.items()}


def resample_indices(n_seeds: int, n_scenes: int, n_boot: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(seed draws (n_boot, n_seeds), scene draws (n_boot, n_scenes)): indices drawn with
    replacement, shared by every model of a comparison. With one seed its draws are all 0."""
    rng = np.random.default_rng(seed)
    seeds = rng.integers(0, n_seeds, size=(n_boot, n_seeds)) if n_seeds > 1 else np.zeros((n_boot, 1), dtype=np.int64)
    scenes = rng.integers(0, n_scenes, size=(n_boot, n_scenes))
    return seeds, scenes


def _replicate_means(values: np.ndarray, seed_idx: np.ndarray, scene_idx: np.ndarray) -> np.ndarray:
    """(n_boot,) mean of ``values`` (S, N) over each replicate's drawn seeds x drawn scenes."""
    # mean over drawn seeds of (mean over drawn scenes): the drawn scenes are the same for each seed
    per_seed = np.stack([values[s][scene_idx].mean(axis=-1) for s in range(values.shape[0])])  # (S, n_boot)
    return np.take_along_axis(per_seed.T, seed_idx, axis=1).mean(axis=1)


def _interval(value: float, reps: np.ndarray, level: float, n_seeds: int, n_scenes: int) -> Interval:
    alpha = (1.0 - level) / 2.0
    finite = reps[np.isfinite(reps)]  # a replicate whose denominator is 0 (e.g. a δ of 0) has no ratio
    if finite.size < reps.size:
        log.warning("%d of %d bootstrap replicates have no finite ratio and are left out", reps.size - finite.size,
                    reps.size)
    lo, hi = np.quantile(finite, [alpha, 1.0 - alpha]) if finite.size else (math.nan, math.nan)
    return Interval(float(value), float(lo), float(hi), level, int(finite.size), n_seeds, n_scenes)


def ratio_interval(a: np.ndarray, b: np.ndarray, *, n_boot: int = 10000, level: float = 0.95,
                   seed: int = 0) -> Interval:
    """mean(a) / mean(b) with its paired bootstrap interval; ``a``, ``b``: (S, N) or (N,)."""
    vals = _paired({"a": a, "b": b})
    s, n = vals["a"].shape
    si, ci = resample_indices(s, n, n_boot, seed)
    ra, rb = _replicate_means(vals["a"], si, ci), _replicate_means(vals["b"], si, ci)
    with np.errstate(divide="ignore", invalid="ignore"):
        return _interval(vals["a"].mean() / vals["b"].mean(), ra / rb, level, s, n)


def _best_of_replicates(a: np.ndarray, others: Mapping[str, np.ndarray], lower_is_better: bool, n_boot: int,
                        seed: int) -> tuple[float, np.ndarray, str, int, int]:
    """(full-sample ratio, replicate ratios (n_boot,), the best other's name, seeds, scenes) of
    mean(a) / the best mean among ``others``, the best taken within each replicate."""
    if not others:
        raise ValueError("best_of_ratio_interval needs at least one other model")
    vals = _paired({"__a__": a, **others})
    s, n = vals["__a__"].shape
    si, ci = resample_indices(s, n, n_boot, seed)
    ra = _replicate_means(vals["__a__"], si, ci)
    names = list(others)
    reps = np.stack([_replicate_means(vals[k], si, ci) for k in names])  # (models, n_boot)
    full = np.array([vals[k].mean() for k in names])
    best = int(np.argmin(full) if lower_is_better else np.argmax(full))
    best_rep = reps.min(axis=0) if lower_is_better else reps.max(axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        return float(vals["__a__"].mean() / full[best]), ra / best_rep, names[best], s, n


def best_of_ratio_interval(a: np.ndarray, others: Mapping[str, np.ndarray], *, lower_is_better: bool = True,
                           n_boot: int = 10000, level: float = 0.95, seed: int = 0) -> tuple[Interval, str]:
    """mean(a) / the best mean among ``others`` (lowest when ``lower_is_better``, else highest),
    the best taken within each replicate; returns (interval, the name best on the full sample)."""
    value, reps, best, s, n = _best_of_replicates(a, others, lower_is_better, n_boot, seed)
    return _interval(value, reps, level, s, n), best


def difference_interval(first: tuple[np.ndarray, Mapping[str, np.ndarray]],
                        second: tuple[np.ndarray, Mapping[str, np.ndarray]], *, lower_is_better: bool = True,
                        n_boot: int = 10000, level: float = 0.95, seed: int = 0) -> Interval:
    """second's best-of ratio minus first's (each ``(a, others)`` as :func:`best_of_ratio_interval`),
    for two comparisons on *different* scenes (two presets): each is resampled on its own, and
    the interval is that of the difference of their replicates. Below 0: the second ratio is lower."""
    v1, r1, _, s1, n1 = _best_of_replicates(*first, lower_is_better, n_boot, seed)
    v2, r2, _, s2, n2 = _best_of_replicates(*second, lower_is_better, n_boot, seed + 1)
    return _interval(v2 - v1, r2 - r1, level, min(s1, s2), min(n1, n2))


def verdict_word(iv: Interval, goal: float, lower_is_better: bool = True) -> str:
    """``met`` when the whole interval is on the goal's side (<= goal for an error ratio, >= for
    an accuracy ratio), ``not met`` when it is wholly on the other side, else ``undecided``."""
    if lower_is_better:
        return "met" if iv.hi <= goal else ("not met" if iv.lo > goal else "undecided")
    return "met" if iv.lo >= goal else ("not met" if iv.hi < goal else "undecided")


def gain_word(iv: Interval, lower_is_better: bool = True) -> str:
    """Whether the first model is better than the other: ``better``, ``worse`` or ``undecided``
    (the interval straddles 1)."""
    word = verdict_word(iv, 1.0, lower_is_better)
    return {"met": "better", "not met": "worse"}.get(word, "undecided")
