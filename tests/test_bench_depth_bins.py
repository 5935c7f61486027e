"""docs/bench/experiments/depth_bins.py: per-depth-bin errors pooled over pixels, and the best-of-runs bound."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

_SCRIPT = Path(__file__).resolve().parents[1] / "docs" / "bench" / "experiments" / "depth_bins.py"


@pytest.fixture(scope="module")
def depth_bins():
    spec = importlib.util.spec_from_file_location("depth_bins", _SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_bins_split_the_pooled_abs_rel(depth_bins):
    gt = np.array([[1.0, 2.0, 4.0, 0.0]])  # the 0 is invalid
    pred = np.array([[2.0, 2.0, 3.0, 5.0]])
    table = depth_bins.BinTable([0.5, 1.5, 5.0])
    table.add(pred, gt)
    near, far = table.rows()
    assert near["share"] == pytest.approx(1 / 3) and far["share"] == pytest.approx(2 / 3)
    assert near["abs_rel"] == pytest.approx(1.0)          # 2 m for 1 m
    assert far["abs_rel"] == pytest.approx((0 + 0.25) / 2)
    assert near["too_far"] == 1.0 and near["too_near"] == 0.0
    assert far["too_far"] == 0.0 and far["too_near"] == 0.5  # 3 m for 4 m: ratio 0.75 < 1/1.25
    assert near["part"] + far["part"] == pytest.approx((1.0 + 0.0 + 0.25) / 3)
    assert near["median_ratio"] == pytest.approx(2.0)


def test_best_of_takes_the_better_run_per_bin(depth_bins):
    gt = np.array([[1.0, 4.0]])
    a = depth_bins.BinTable([0.5, 2.0, 5.0])
    b = depth_bins.BinTable([0.5, 2.0, 5.0])
    a.add(np.array([[1.0, 8.0]]), gt)   # right near, 1.0 off far
    b.add(np.array([[3.0, 4.0]]), gt)   # 2.0 off near, right far
    assert depth_bins.best_of([a, b]) == pytest.approx(0.0)
    assert depth_bins.best_of([a]) == pytest.approx(0.5)
