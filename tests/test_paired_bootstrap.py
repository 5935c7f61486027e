"""The paired bootstrap of :mod:`mbrig.train.paired_bootstrap` against hand computations."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from mbrig.train.paired_bootstrap import (
    Interval,
    best_of_ratio_interval,
    gain_word,
    ratio_interval,
    resample_indices,
    verdict_word,
)


def test_two_scenes_give_the_three_hand_computed_ratios_with_their_probabilities():
    # a = [1, 3], b = [2, 2]: the resamples (0,0), (0,1), (1,0), (1,1) give 1/2, 1, 1, 3/2 with
    # probability 1/4 each, so the 2.5 % and 97.5 % points are 0.5 and 1.5 and the ratio of means is 1
    iv = ratio_interval(np.array([1.0, 3.0]), np.array([2.0, 2.0]), n_boot=4000, seed=1)
    assert iv.value == pytest.approx(1.0)
    assert iv.lo == pytest.approx(0.5) and iv.hi == pytest.approx(1.5)
    si, ci = resample_indices(1, 2, 4000, seed=1)
    means = np.array([1.0, 3.0])[ci].mean(axis=1) / 2.0
    for v, p in ((0.5, 0.25), (1.0, 0.5), (1.5, 0.25)):
        assert np.mean(np.isclose(means, v)) == pytest.approx(p, abs=0.03)


def test_seeds_are_resampled_too_and_with_one_scene_only_seeds_move():
    iv = ratio_interval(np.array([[1.0], [3.0]]), np.array([[2.0], [2.0]]), n_boot=4000, seed=2)
    assert (iv.n_seeds, iv.n_scenes) == (2, 1)
    assert iv.lo == pytest.approx(0.5) and iv.hi == pytest.approx(1.5)


def test_the_interval_equals_an_exhaustive_enumeration_on_a_three_scene_table():
    a, b = np.array([0.30, 0.20, 0.50]), np.array([0.25, 0.30, 0.40])
    ratios = sorted(a[list(ix)].mean() / b[list(ix)].mean() for ix in itertools.product(range(3), repeat=3))
    exact_lo, exact_hi = np.quantile(ratios, [0.025, 0.975], method="inverted_cdf")  # the 27 are equally likely
    iv = ratio_interval(a, b, n_boot=40000, seed=3)
    # every bootstrap value is one of the 27 enumerated ones; its quantiles are those of the enumeration
    assert iv.value == pytest.approx(a.mean() / b.mean())
    assert iv.lo == pytest.approx(exact_lo, abs=0.02) and iv.hi == pytest.approx(exact_hi, abs=0.02)


def test_pairing_removes_the_shared_scene_difficulty():
    rng = np.random.default_rng(0)
    b = rng.uniform(0.1, 1.0, size=50)  # scenes of very different difficulty
    iv = ratio_interval(2.0 * b, b, n_boot=2000)
    assert iv.lo == pytest.approx(2.0) and iv.hi == pytest.approx(2.0)
    # unpaired (b's scenes shuffled against a's) the same data would give a wide interval
    wide = ratio_interval(2.0 * b, rng.permutation(b), n_boot=2000)
    assert wide.hi - wide.lo > 0.3


def test_nan_scenes_are_dropped_for_every_model():
    a = np.array([1.0, np.nan, 3.0])
    b = np.array([2.0, 5.0, 2.0])
    assert ratio_interval(a, b, n_boot=500).value == pytest.approx(1.0)
    with pytest.raises(ValueError, match="shape"):
        ratio_interval(np.ones(3), np.ones(4))


def test_best_of_takes_the_best_model_within_each_replicate():
    a = np.array([1.0, 1.0])
    others = {"x": np.array([1.0, 3.0]), "y": np.array([3.0, 1.0])}
    iv, name = best_of_ratio_interval(a, others, n_boot=4000, seed=4)
    # full sample: both have mean 2 (x named first wins the tie); replicate (0,0): best is x at 1 -> 1/1;
    # (1,1): y at 1 -> 1; (0,1)/(1,0): both 2 -> 0.5
    assert name == "x" and iv.value == pytest.approx(0.5)
    assert iv.lo == pytest.approx(0.5) and iv.hi == pytest.approx(1.0)
    hi_iv, _ = best_of_ratio_interval(np.array([0.5, 0.5]), {"x": np.array([0.4, 0.6])}, lower_is_better=False,
                                      n_boot=500)
    assert hi_iv.value == pytest.approx(1.0)


def test_words_follow_the_interval_against_the_goal():
    iv = Interval(0.85, 0.80, 0.90, 0.95, 100, 1, 10)
    assert verdict_word(iv, 0.76) == "not met" and verdict_word(iv, 0.95) == "met"
    assert verdict_word(iv, 0.85) == "undecided"
    assert gain_word(iv) == "better" and gain_word(Interval(1.0, 0.9, 1.1, 0.95, 1, 1, 1)) == "undecided"
    assert gain_word(Interval(1.2, 1.1, 1.3, 0.95, 1, 1, 1)) == "worse"
    assert verdict_word(Interval(1.0, 0.96, 1.02, 0.95, 1, 1, 1), 0.95, lower_is_better=False) == "met"
    assert gain_word(Interval(1.02, 1.01, 1.03, 0.95, 1, 1, 1), lower_is_better=False) == "better"
    assert iv.text() == "0.850 [0.800, 0.900]"


def test_the_difference_of_two_unpaired_comparisons():
    """One scene per preset: every replicate draws it, so the interval is the point, and the
    point is the hand-computed difference of the two best-of ratios."""
    from mbrig.train.paired_bootstrap import difference_interval

    first = (np.array([0.30]), {"small": np.array([0.32]), "wide": np.array([0.40])})  # 0.30 / 0.32
    second = (np.array([0.27]), {"small": np.array([0.36]), "wide": np.array([0.30])})  # 0.27 / 0.30
    iv = difference_interval(first, second, n_boot=200)
    assert iv.value == pytest.approx(0.9 - 0.9375) and iv.lo == pytest.approx(iv.value) and iv.hi == pytest.approx(iv.value)
    rng = np.random.default_rng(1)
    a = rng.uniform(0.2, 0.4, 50)
    same = (a, {"b": a + rng.uniform(0.0, 0.1, 50)})  # the same comparison twice, resampled apart
    iv = difference_interval(same, same, n_boot=2000)
    assert iv.value == pytest.approx(0.0, abs=1e-12) and iv.lo < 0 < iv.hi
