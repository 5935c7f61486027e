"""Eigen metrics against hand-computed values; ranges; disparity <-> depth; the +pp ramps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from mbrig.errors import UsageError
from mbrig.train.metrics import (
    PRESET_RANGES,
    DepthRange,
    MetricAccumulator,
    compute_depth_errors,
    image_metrics,
    parse_ranges,
)
from mbrig.train.postprocess import blend_flipped, infer_with_pp, ramp_masks


def test_errors_by_hand():
    gt = np.array([1.0, 2.0, 4.0, 10.0])
    pred = np.array([1.0, 2.5, 2.0, 13.0])
    # by hand: diffs 0, -0.5, 2, -3
    abs_rel = (0 + 0.5 / 2 + 2 / 4 + 3 / 10) / 4  # 0.2625
    sq_rel = (0 + 0.25 / 2 + 4 / 4 + 9 / 10) / 4  # 0.50625
    rmse = math.sqrt((0 + 0.25 + 4 + 9) / 4)
    rmse_log = math.sqrt((0 + math.log(2 / 2.5) ** 2 + math.log(2) ** 2 + math.log(10 / 13) ** 2) / 4)
    # ratios max(g/p, p/g): 1, 1.25, 2, 1.3 -> < 1.25: only the first (1.25 is not < 1.25)
    e = compute_depth_errors(gt, pred)
    assert e["abs_rel"] == pytest.approx(abs_rel, rel=1e-12)
    assert e["abs_rel"] == pytest.approx(0.2625)
    assert e["sq_rel"] == pytest.approx(sq_rel, rel=1e-12)
    assert e["sq_rel"] == pytest.approx(0.50625)
    assert e["rmse"] == pytest.approx(rmse, rel=1e-12)
    assert e["rmse_log"] == pytest.approx(rmse_log, rel=1e-12)
    assert e["a1"] == pytest.approx(0.25)
    # 1.25^2 = 1.5625: ratios 1, 1.25, 1.3 pass, 2 does not
    assert e["a2"] == pytest.approx(0.75)
    # 1.25^3 = 1.953125: 2 still fails
    assert e["a3"] == pytest.approx(0.75)


def test_all_equal_predictions_are_perfect():
    gt = np.array([0.3, 0.7, 1.9, 1.9])
    e = compute_depth_errors(gt, gt.copy())
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert e[k] == 0.0
    assert e["a1"] == e["a2"] == e["a3"] == 1.0


def test_constant_prediction_by_hand():
    # all-equal predictions against varied ground truth
    gt = np.array([1.0, 2.0])
    pred = np.full(2, 1.5)
    e = compute_depth_errors(gt, pred)
    assert e["abs_rel"] == pytest.approx((0.5 / 1 + 0.5 / 2) / 2)
    assert e["rmse"] == pytest.approx(0.5)
    # ratios max(g/p, p/g): 1.5 and 1.333, both >= 1.25, both < 1.5625
    assert e["a1"] == 0.0
    assert e["a2"] == 1.0
    assert e["sq_rel"] == pytest.approx((0.25 / 1 + 0.25 / 2) / 2)


def test_delta_thresholds_are_strict():
    gt = np.ones(3)
    pred = np.array([1.25, 1.25**2, 1.25**3])
    e = compute_depth_errors(gt, pred)
    # each ratio equals a threshold exactly (in floating point the powers are exact for 1.25)
    assert e["a1"] == 0.0
    assert e["a2"] == pytest.approx(1 / 3)
    assert e["a3"] == pytest.approx(2 / 3)
    # just below the thresholds passes; symmetric in over/under-estimation
    e2 = compute_depth_errors(gt, 1.0 / (pred * (1 - 1e-9)))
    assert e2["a1"] == pytest.approx(1 / 3)
    assert e2["a2"] == pytest.approx(2 / 3)
    assert e2["a3"] == pytest.approx(1.0)


def test_errors_reject_bad_input():
    with pytest.raises(ValueError):
        compute_depth_errors(np.array([]), np.array([]))
    with pytest.raises(ValueError):
        compute_depth_errors(np.array([1.0]), np.array([0.0]))
    with pytest.raises(ValueError):
        compute_depth_errors(np.ones(2), np.ones(3))


def test_image_metrics_masks_range_and_clamps_prediction():
    gt = np.array([[0.0, 0.2, 0.4], [0.6, 1.0, 3.0]])  # 0 invalid; 3.0 outside 0.1-2
    pred = np.array([[5.0, 0.05, 0.4], [0.6, 4.0, 3.0]])
    r = DepthRange(0.1, 2.0)
    m = image_metrics(pred, gt, r)
    # valid gt: 0.2, 0.4, 0.6, 1.0; preds 0.05 -> clamped to 0.1, 0.4, 0.6, 4.0 -> clamped to 2.0
    want = compute_depth_errors(np.array([0.2, 0.4, 0.6, 1.0]), np.array([0.1, 0.4, 0.6, 2.0]))
    for k, v in want.items():
        assert m[k] == pytest.approx(v)
    # near range: only 0.2 and 0.4
    near = image_metrics(pred, gt, DepthRange(0.1, 0.5))
    want = compute_depth_errors(np.array([0.2, 0.4]), np.array([0.1, 0.4]))
    assert near["abs_rel"] == pytest.approx(want["abs_rel"])
    # a range without any ground truth pixel gives None (the image does not count)
    assert image_metrics(pred, gt, DepthRange(5.0, 10.0)) is None


def test_median_scaling_fixes_a_global_scale():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.2, 1.8, size=(8, 8))
    pred = gt * 3.0
    plain = image_metrics(pred, gt, DepthRange(0.1, 80.0))
    scaled = image_metrics(pred, gt, DepthRange(0.1, 80.0), median_scaling=True)
    assert plain["abs_rel"] == pytest.approx(2.0)
    assert scaled["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert scaled["scale"] == pytest.approx(1 / 3)


def test_mean_over_images_not_pixels():
    acc = MetricAccumulator()
    # image 1: 1 pixel, abs_rel 0.5; image 2: 3 pixels, abs_rel 0 -> per-image mean 0.25
    r = DepthRange(0.1, 10)
    acc.add("r", image_metrics(np.array([[1.5]]), np.array([[1.0]]), r))
    acc.add("r", image_metrics(np.ones((1, 3)), np.ones((1, 3)), r))
    acc.add("r", image_metrics(np.ones((1, 3)), np.full((1, 3), 20.0), r))  # None: out of range
    m = acc.mean("r")
    assert m["n_images"] == 2
    assert m["abs_rel"] == pytest.approx(0.25)
    assert acc.mean("other")["n_images"] == 0


def test_disp_depth_round_trip_and_formula():
    from mbrig.train.errors import DatasetError
    from mbrig.train.geometry import depth_from_disparity, disparity_from_depth

    f_px, b_m, w = 500.0, 0.010, 640
    depth = np.array([0.1, 0.5, 2.0])
    disp = disparity_from_depth(depth, fx_px=f_px, width_px=w, baseline_m=b_m)
    # d_px = f B / Z: 50 px at 0.1 m
    assert disp[0] * w == pytest.approx(50.0)
    assert depth_from_disparity(disp, fx_px=f_px, width_px=w, baseline_m=b_m) == pytest.approx(depth)
    # resolution independence: the same disp_frac at half width with half focal length
    assert depth_from_disparity(disp, fx_px=f_px / 2, width_px=w // 2, baseline_m=b_m) == pytest.approx(depth)
    with pytest.raises(DatasetError):
        depth_from_disparity(disp, fx_px=0.0, width_px=w, baseline_m=b_m)
    with pytest.raises(TypeError):  # keyword-only: the argument order cannot be mixed up
        depth_from_disparity(disp, f_px, w, b_m)


def test_ranges_parse_and_presets():
    assert [r.label for r in PRESET_RANGES["small-objects"]] == ["0.1-0.5 m", "0.5-2 m", "0.1-2 m"]
    assert [r.label for r in PRESET_RANGES["street"]] == ["0.1-10 m", "10-80 m", "0.1-80 m"]
    assert parse_ranges("0.1-0.5, 0.5-2m") == (DepthRange(0.1, 0.5), DepthRange(0.5, 2.0))
    assert parse_ranges("street") == PRESET_RANGES["street"]
    for bad in ("1", "a-b", "2-1", "0-1", ""):
        with pytest.raises(UsageError):
            parse_ranges(bad)


# ------------------------------------------------------------------ post-processing (+pp)

def test_ramp_masks_shape_and_values():
    left, right = ramp_masks(101, 3, dtype=torch.float64)
    assert left.shape == (3, 101)
    x = np.linspace(0, 1, 101)
    want = 1.0 - np.clip(20 * (x - 0.05), 0, 1)
    np.testing.assert_allclose(left[0].numpy(), want, atol=1e-12)
    # 1 on the leftmost 5 %, 0 from 10 % on; the right mask is the mirror
    assert left[0, :6].eq(1).all() and left[0, 10:].eq(0).all()
    assert 0 < left[0, 7] < 1
    np.testing.assert_allclose(right.numpy(), left.flip(-1).numpy())
    assert torch.all(left + right <= 1)


def test_blend_uses_flipped_on_the_left_plain_on_the_right_mean_between():
    w = 200
    d = torch.full((1, 1, 4, w), 1.0)
    d_of_flipped = torch.full((1, 1, 4, w), 3.0)
    out = blend_flipped(d, d_of_flipped)
    assert out[0, 0, 0, 0] == pytest.approx(3.0)  # left border: the mirrored run
    assert out[0, 0, 0, -1] == pytest.approx(1.0)  # right border: the plain run
    assert out[0, 0, 0, w // 2] == pytest.approx(2.0)  # middle: the mean
    # the flipped run's disparity is mirrored back before blending
    ramp = torch.linspace(0, 1, w).expand(1, 1, 4, w)
    out = blend_flipped(ramp, ramp.flip(-1))
    torch.testing.assert_close(out, ramp)
    with pytest.raises(ValueError):
        blend_flipped(d, d[..., :-1])


def test_infer_with_pp_on_a_mirror_symmetric_net_is_identity():
    torch.manual_seed(0)
    calls = []

    def net(x):
        calls.append(x.shape[0])
        return x.mean(dim=1, keepdim=True)  # commutes with flipping

    img = torch.rand(2, 3, 8, 40)
    out = infer_with_pp(net, img)
    assert calls == [4]  # one batched run of the image and its mirror
    torch.testing.assert_close(out, img.mean(dim=1, keepdim=True))


def test_figure_crops_find_the_near_boundary_and_the_far_region():
    """The qualitative figure's zoomed crops: one around a near object's edge, one on the far wall."""
    from mbrig.train.eval_figure import far_region_crop, near_boundary_crop

    h, w = 100, 200
    gt = np.full((h, w), 2.0)
    gt[:, 150:] = 8.0  # a far region on the right
    gt[30:70, 20:60] = 0.3  # a near box on the left
    gt[0:5, :] = 0.0  # invalid rows
    x0, y0, cw, ch = near_boundary_crop(gt)
    assert (cw, ch) == (60, 30)
    inside = np.zeros((h, w), bool)
    inside[y0 : y0 + ch, x0 : x0 + cw] = True
    assert inside[30:70, 20:60].any() and (~inside[30:70, 20:60]).any()  # it cuts the box: an edge
    assert not inside[:, 150:].any()  # the far step edge (2 m -> 8 m) is not a near boundary
    fx0, fy0, fcw, fch = far_region_crop(gt)
    assert fx0 >= 140 and fx0 + fcw <= w and fy0 >= 5  # on the 8 m wall, clear of the invalid rows
