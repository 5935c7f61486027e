"""The Monodepth2-style stereo baseline of the street comparison (issue 29, item 7): the recipe's
``automask`` switch against a hand computation, the ``monodepth2`` recipe, the benchmark's
``monodepth2_wide`` model, and its row in the verdict."""

from __future__ import annotations

import argparse
import csv

import numpy as np
import pytest
import torch

from mbrig.errors import UsageError
from mbrig.tools.bench import bench_depth, depth_plan
from mbrig.tools.bench.depth_verdict import MONODEPTH2, compute_verdict, load_table, summary_words, verdict_markdown
from mbrig.tools.depth_experiment import MODELS_ALL, MONODEPTH2_WIDE, ModelSpec, TrainBudget, _train_config
from mbrig.train.config import LossConfig, ModelConfig
from mbrig.train.losses import appearance_loss, automasked_appearance_loss, compute_loss
from mbrig.train.models import build_model
from mbrig.train.predict import LoadedModel
from mbrig.train.recipe import Recipe, recipe_by_name
from mbrig.train.train_config import TrainConfig


def test_automask_takes_the_lower_of_the_warped_and_the_unwarped_error_per_pixel():
    # L1 only (ssim_weight 0), one channel, 1x4: warped errors |t - e| = .1 .5 .2 .4, unwarped |t - s| = .3 .1 .2 0
    t = torch.tensor([[[[0.5, 0.5, 0.5, 0.5]]]])
    e = torch.tensor([[[[0.6, 0.0, 0.3, 0.9]]]])
    s = torch.tensor([[[[0.2, 0.4, 0.7, 0.5]]]])
    got = float(automasked_appearance_loss(t, e, s, ssim_weight=0.0))
    assert got == pytest.approx((0.1 + 0.1 + 0.2 + 0.0) / 4)
    assert float(appearance_loss(t, e, 0.0)) == pytest.approx((0.1 + 0.5 + 0.2 + 0.4) / 4)
    # channels are averaged before the minimum (as monodepth2's reprojection error is)
    t3, e3, s3 = (x.expand(1, 3, 1, 4).clone() for x in (t, e, s))
    s3[:, 1] = 1.0  # one channel of the unwarped view far off: the identity error rises on every pixel
    ident = (np.abs(0.5 - np.array([[0.2, 0.4, 0.7, 0.5], [1, 1, 1, 1], [0.2, 0.4, 0.7, 0.5]]))).mean(0)
    want = np.minimum(np.array([0.1, 0.5, 0.2, 0.4]), ident).mean()
    assert float(automasked_appearance_loss(t3, e3, s3, 0.0)) == pytest.approx(want)
    with pytest.raises(ValueError, match="shape"):
        automasked_appearance_loss(t, e, s[..., :3], 0.0)


def _views(w: int = 64, h: int = 32) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    base = torch.nn.functional.avg_pool2d(torch.rand(1, 3, h, w + 16, generator=g), 3, 1, 1)
    left = base[..., 8:8 + w].clone()
    r2 = base[..., 8 + 5:8 + 5 + w].clone()
    r2[..., :, : w // 2] = left[..., :, : w // 2]  # half the frame the same in both views (static, as at infinity)
    return {"L": left, "R1": base[..., 9:9 + w].clone(), "R2": r2}


def test_automask_lowers_the_single_loss_where_the_views_agree():
    torch.manual_seed(0)
    cfg = ModelConfig(kind="single", pair="wide", encoder="resnet18", max_disp_small=0.05, max_disp_wide=0.2)
    net = build_model(cfg)
    batch = _views()
    out = net(batch["L"])
    plain, _ = compute_loss(cfg, LossConfig(), out, batch, recipe=Recipe(full_res_loss=True))
    masked, logs = compute_loss(cfg, LossConfig(), out, batch, recipe=Recipe.monodepth2())
    assert float(masked.detach()) < float(plain.detach())
    assert set(logs) == {"loss", "ap_left", "ap_right", "smooth", "lr"}
    # multi ignores automask (as single ignores min_pairs): its loss is the full-resolution one
    mcfg = ModelConfig(kind="multi", encoder="resnet18", max_disp_small=0.05, max_disp_wide=0.2)
    mnet = build_model(mcfg)
    mout = mnet(batch["L"])
    a, _ = compute_loss(mcfg, LossConfig(), mout, batch, recipe=Recipe(full_res_loss=True))
    b, _ = compute_loss(mcfg, LossConfig(), mout, batch, recipe=Recipe.monodepth2())
    assert float(a.detach()) == float(b.detach())


def test_the_monodepth2_recipe_is_named_and_saved_with_the_run():
    assert recipe_by_name("monodepth2") == Recipe(full_res_loss=True, automask=True)
    cfg = TrainConfig(recipe=Recipe.monodepth2())
    assert TrainConfig.from_dict(cfg.to_dict()).recipe == Recipe.monodepth2()
    assert LoadedModel(torch.nn.Identity(), "single", "wide", "resnet18", None, 32, style="monodepth2").description \
        == "monodepth2-style(wide), resnet18"
    assert LoadedModel(torch.nn.Identity(), "single", "wide", "vgg", None, 128).description == "single(wide)"


def _plan_args(models: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    bench_depth.register(parser)
    return parser.parse_args(["--tiny", "--models", models, "--no-supervised", "--out", "unused"])


def test_the_benchmark_trains_the_baseline_with_its_own_recipe_whatever_the_budgets(tmp_path):
    assert MONODEPTH2_WIDE.name == "monodepth2_wide" and MONODEPTH2_WIDE.title == "monodepth2-style(wide)"
    assert [m.saved() for m in MODELS_ALL] == [{"kind": "multi", "pair": "wide"}, {"kind": "single", "pair": "small"},
                                                {"kind": "single", "pair": "wide"}]  # as benchmarks before it saved
    assert ModelSpec(**MONODEPTH2_WIDE.saved()) == MONODEPTH2_WIDE
    plan = depth_plan.settings_plan(_plan_args("multi,single_wide,monodepth2_wide"))
    assert [m.name for m in plan.models] == ["multi", "single_wide", "monodepth2_wide"]
    budget = TrainBudget(recipe="fast")
    assert _train_config(MONODEPTH2_WIDE, budget, []).recipe == Recipe.monodepth2()
    assert _train_config(ModelSpec("single", "wide"), budget, []).recipe == Recipe.fast()
    with pytest.raises(UsageError, match="monodepth2_wide"):
        depth_plan.settings_plan(_plan_args("multi,monodepth3_wide"))
    with pytest.raises(UsageError, match="single_small or single_wide"):  # the baseline is no stand-in for them
        depth_plan.settings_plan(_plan_args("multi,monodepth2_wide"))


def _write_scenes(path, values: dict[str, list[float]], seeds=(0, 1)) -> None:
    """A per-scene table: full range 0.1-2 m and the sub-ranges, abs_rel = value (+ a seed offset)."""
    fields = ["seed", "run", "model", "pp", "median_scaling", "range_min_m", "range_max_m", "scene", "abs_rel",
              "rmse_log", "a1"]
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fields)
        w.writeheader()
        for seed in seeds:
            for run, vals in values.items():
                for lo, hi in ((0.1, 2.0), (0.1, 0.5), (0.5, 2.0)):
                    for k, v in enumerate(vals):
                        w.writerow({"seed": seed, "run": run, "model": run, "pp": 0, "median_scaling": 0,
                                    "range_min_m": lo, "range_max_m": hi, "scene": f"s/{k:04d}",
                                    "abs_rel": v + 0.01 * seed, "rmse_log": v, "a1": 1 - v})


def test_the_verdict_compares_multi_with_the_baseline_and_leaves_best_single_alone(tmp_path):
    values = {"multi": [0.30, 0.20, 0.25, 0.35], "single_small": [0.40, 0.30, 0.35, 0.45],
              "single_wide": [0.50, 0.40, 0.45, 0.55], MONODEPTH2: [0.20, 0.10, 0.15, 0.25]}
    _write_scenes(tmp_path / "with.csv", values)
    _write_scenes(tmp_path / "without.csv", {k: v for k, v in values.items() if k != MONODEPTH2})
    v = compute_verdict(load_table([tmp_path / "with.csv"]), n_boot=300)
    md2 = v.cell("monodepth2")
    want = np.mean([x + d for d in (0, 0.01) for x in values["multi"]]) / \
        np.mean([x + d for d in (0, 0.01) for x in values[MONODEPTH2]])
    assert md2 is not None and md2.interval.value == pytest.approx(want) and md2.goal_word == "not met"
    assert md2.gain == "worse"
    full = v.cell("full")
    assert full.other == "single_small"  # the baseline, better than both, is not one of the paper's singles
    v0 = compute_verdict(load_table([tmp_path / "without.csv"]), n_boot=300)
    assert v0.cell("monodepth2") is None and v0.cell("full").interval == full.interval
    assert "multi / monodepth2-style(wide)" in verdict_markdown(v)
    assert "multi/monodepth2-style(wide)" in summary_words(v) and "monodepth2" not in summary_words(v0)
