"""Prior-only references (train/references.py): hand-computed values on toy depth maps."""

from __future__ import annotations

import numpy as np
import pytest

from mbrig.train.metrics import DepthRange, image_metrics
from mbrig.train.references import (PriorReference, best_constant_depth, fit_priors, per_pixel_median,
                                    valid_depth, weighted_median)

# three 2x2 training maps (m); 0 = invalid
D1 = np.array([[1.0, 2.0], [4.0, 0.0]])
D2 = np.array([[3.0, 2.0], [2.0, 8.0]])
D3 = np.array([[2.0, 1.0], [1.0, 0.0]])


def test_per_pixel_median_takes_the_valid_values_of_each_pixel():
    # (0,0): 1,3,2 -> 2; (0,1): 2,2,1 -> 2; (1,0): 4,2,1 -> 2; (1,1): only 8 is valid -> 8
    np.testing.assert_array_equal(per_pixel_median([D1, D2, D3]), [[2.0, 2.0], [2.0, 8.0]])
    # a pixel no map covers takes the fill value
    np.testing.assert_array_equal(per_pixel_median([D1, D3], fill=0.5), [[1.5, 1.5], [2.5, 0.5]])


def test_weighted_median_is_where_half_the_weight_is_reached():
    assert weighted_median(np.array([3.0, 1.0, 2.0]), np.array([5.0, 1.0, 1.0])) == 3.0
    assert weighted_median(np.array([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 1.0])) == 2.0
    with pytest.raises(ValueError):
        weighted_median(np.array([1.0]), np.array([0.0]))


def test_best_constant_minimises_the_mean_abs_rel_by_hand():
    # one map, valid 1, 2, 4 m: abs_rel(c=1) = (0 + 1/2 + 3/4) / 3 = 0.4167 < abs_rel(c=2) = (1 + 0 + 1/2) / 3 = 0.5
    assert best_constant_depth([D1]) == 1.0
    # abs_rel is averaged per image first: D1 (1, 2, 4) and D2 (3, 2, 2, 8) -> c = 2
    assert best_constant_depth([D1, D2]) == 2.0


def test_best_constant_beats_every_other_constant_on_random_maps():
    rng = np.random.default_rng(0)
    maps = [rng.uniform(0.1, 2.0, (6, 5)) * (rng.random((6, 5)) > 0.2) for _ in range(4)]
    c = best_constant_depth(maps)
    r = DepthRange(0.01, 100.0)

    def mean_abs_rel(v: float) -> float:
        return float(np.mean([image_metrics(np.full(m.shape, v), m, r)["abs_rel"] for m in maps]))

    best = mean_abs_rel(c)
    assert all(best <= mean_abs_rel(v) + 1e-12 for v in np.linspace(0.1, 2.0, 400))


def test_invalid_and_saturated_depths_are_ignored():
    sat = np.array([[65.535, np.nan], [-1.0, 0.5]])
    assert valid_depth(sat).tolist() == [[False, False], [False, True]]
    assert best_constant_depth([sat]) == 0.5
    with pytest.raises(ValueError):
        best_constant_depth([np.zeros((2, 2))])


def test_fitted_priors_predict_at_the_ground_truths_size():
    median, const = fit_priors([D1, D2, D3])
    assert (median.method, const.method) == ("prior (per-pixel median)", "prior (best constant)")
    np.testing.assert_array_equal(median.predict((2, 2)), [[2.0, 2.0], [2.0, 8.0]])
    assert median.predict((4, 4)).shape == (4, 4) and median.predict((4, 4))[3, 3] == 8.0
    assert const.predict((3, 2)).tolist() == [[const.constant] * 2] * 3
    assert PriorReference("x", constant=1.5).predict((1, 1))[0, 0] == 1.5
