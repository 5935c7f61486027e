"""mbrig.train.recipe: the switches of ``--recipe fast`` (issue 12)."""
from __future__ import annotations

import math

import pytest
import torch

from mbrig.train.config import ConfigError, LossConfig, ModelConfig
from mbrig.train.losses import compute_loss
from mbrig.train.models import build_model
from mbrig.train.recipe import Recipe, RecipeSchedule, init_heads, presmooth, recipe_by_name
from mbrig.train.train_config import TrainConfig, step_lr_factor
from mbrig.train.warp import reconstruct_left


def _batch(d_px: float, w: int = 64, h: int = 32) -> dict:
    g = torch.Generator().manual_seed(0)
    base = torch.rand(1, 3, h, w + 16, generator=g)
    base = torch.nn.functional.avg_pool2d(base, 3, 1, 1)
    L = base[..., 8:8 + w]
    # R_B(x) = L(x + d_B): shift right views by whole pixels
    R1 = base[..., 8 + 1:8 + 1 + w]
    R2 = base[..., 8 + 5:8 + 5 + w]
    return {"L": L, "R1": R1, "R2": R2}


def test_defaults_are_the_paper_and_round_trip() -> None:
    assert Recipe().is_paper and not Recipe.fast().is_paper
    assert recipe_by_name("fast") == Recipe.fast()
    cfg = TrainConfig(recipe=Recipe.fast())
    assert TrainConfig.from_dict(cfg.to_dict()) == cfg
    assert TrainConfig.from_dict({k: v for k, v in TrainConfig().to_dict().items() if k != "recipe"}).recipe == Recipe()
    with pytest.raises(ConfigError):
        Recipe(lr_mult=0)
    with pytest.raises(ConfigError):
        recipe_by_name("turbo")


def test_paper_recipe_leaves_the_loss_unchanged() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(kind="multi", encoder="resnet18", max_disp_small=0.02, max_disp_wide=0.1)
    model = build_model(cfg)
    b = _batch(1.0)
    out = model(b["L"])
    a, _ = compute_loss(cfg, LossConfig(), out, b)
    c, _ = compute_loss(cfg, LossConfig(), out, b, recipe=Recipe())
    assert float(a.detach()) == float(c.detach())


@pytest.mark.parametrize("kind", ["multi", "single"])
def test_mix_per_scale_is_the_mean_of_the_full_resolution_and_the_per_scale_loss(kind: str) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(kind=kind, encoder="resnet18", max_disp_small=0.02, max_disp_wide=0.1)
    model = build_model(cfg)
    b = _batch(1.0)
    out = model(b["L"])
    full, logs_full = compute_loss(cfg, LossConfig(), out, b, recipe=Recipe(full_res_loss=True))
    per_scale, logs_per_scale = compute_loss(cfg, LossConfig(), out, b, recipe=Recipe())
    mixed, logs = compute_loss(cfg, LossConfig(), out, b, recipe=Recipe(full_res_loss=True, mix_per_scale=True))
    assert float(full.detach()) != pytest.approx(float(per_scale.detach()), rel=1e-3)  # the two losses differ here
    assert float(mixed.detach()) == pytest.approx((float(full.detach()) + float(per_scale.detach())) / 2, rel=1e-6)
    assert logs.keys() == logs_full.keys()
    for k in logs:
        assert logs[k] == pytest.approx((logs_full[k] + logs_per_scale[k]) / 2, rel=1e-6, abs=1e-9)
    with pytest.raises(ConfigError, match="full_res_loss"):
        Recipe(mix_per_scale=True)


@pytest.mark.parametrize("kind,pair", [("multi", "wide"), ("single", "small"), ("single", "wide")])
def test_fast_recipe_loss_is_lowest_at_the_true_disparity(kind: str, pair: str) -> None:
    cfg = ModelConfig(kind=kind, pair=pair, encoder="resnet18", max_disp_small=0.05, max_disp_wide=0.2)
    b = _batch(1.0)
    w = b["L"].shape[-1]

    def outputs(scale: float) -> dict:
        sizes = [(32 // 2**i, w // 2**i) for i in range(4)]
        d1, d5 = scale * 1.0 / w, scale * 5.0 / w
        mk = lambda v: [torch.full((1, 1, *s), v) for s in sizes]  # noqa: E731
        if kind == "multi":
            return {"d_s": mk(d1), "d_l": mk(d5), "d_r": mk(d5), "d_m": mk(d5)}
        v = d1 if pair == "small" else d5
        return {"d_l": mk(v), "d_r": mk(v)}

    rec = Recipe.fast()
    losses = {s: float(compute_loss(cfg, LossConfig(), outputs(s), b, recipe=rec)[0]) for s in (0.0, 0.5, 1.0, 1.5)}
    assert losses[1.0] == min(losses.values())


def test_init_heads_starts_at_the_disparity_of_init_depth() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(kind="single", pair="wide", encoder="resnet18", max_disp_wide=0.1)
    model = build_model(cfg)
    for head in model.decoder.heads.values():  # only the bias speaks: a zero-weight head
        torch.nn.init.zeros_(head.weight)
    init_heads(model, Recipe(init_depth_m=1.0), focal_frac=0.866, baselines_mm=(2.0, 10.0))
    d = model.infer(torch.rand(1, 3, 64, 128))
    assert torch.allclose(d, torch.full_like(d, 0.866 * 0.01 / 1.0), rtol=1e-4)


def test_init_heads_never_starts_a_head_saturated(caplog) -> None:
    """1 m on a 54 cm rig is 0.47 W, beyond a 0.3 W head: the head starts at its middle (the
    sigmoid's steepest point), not at its top where the gradient vanishes (the street bench's
    multi model stayed at one constant disparity so)."""
    torch.manual_seed(0)
    cfg = ModelConfig(kind="single", pair="wide", encoder="resnet18", max_disp_wide=0.3)
    model = build_model(cfg)
    for head in model.decoder.heads.values():
        torch.nn.init.zeros_(head.weight)
    init_heads(model, Recipe(init_depth_m=1.0), focal_frac=0.866, baselines_mm=(100.0, 540.0))
    d = model.infer(torch.rand(1, 3, 64, 128))
    assert torch.allclose(d, torch.full_like(d, 0.15), rtol=1e-4)
    assert "starting at its middle" in caplog.text


def test_init_heads_warns_once_for_the_decoders_that_share_a_range(caplog) -> None:
    torch.manual_seed(0)
    model = build_model(ModelConfig(kind="multi", encoder="resnet18", max_disp_wide=0.3))
    init_heads(model, Recipe(init_depth_m=1.0), focal_frac=0.866, baselines_mm=(100.0, 540.0))
    lines = [r.getMessage() for r in caplog.records if "starting at its middle" in r.getMessage()]
    # the small head (0.08 W) is capped too; the two wide decoders share one line
    assert len(lines) == 2 and "(decoder small)" in lines[0] and "(decoder wide, multi)" in lines[1], lines


def test_schedule_warmup_and_multiplier() -> None:
    s = RecipeSchedule(100, (0.6, 0.8), (0.5, 0.25), warmup_steps=9, lr_mult=3.0)
    assert math.isclose(s(0), 0.3) and math.isclose(s(9), 3.0) and math.isclose(s(70), 1.5)
    plain = RecipeSchedule(100, (0.6, 0.8), (0.5, 0.25))
    assert all(plain(k) == step_lr_factor(k, 100, (0.6, 0.8), (0.5, 0.25)) for k in range(100))


def test_cosine_decay_runs_from_the_base_rate_to_the_step_schedules_final_factor() -> None:
    s = RecipeSchedule(100, (0.6, 0.8), (0.5, 0.25), warmup_steps=10, lr_mult=2.0, decay="cosine")
    assert math.isclose(s(0), 2.0 * 1 / 11) and math.isclose(s(10), 2.0)  # the warm-up, then the base rate
    assert math.isclose(s(55), 2.0 * 0.625)  # halfway: the mean of 1 and 1/4
    assert math.isclose(s(100), 0.5) and math.isclose(s(250), 0.5)  # the final factor, kept by an extended run
    factors = [s(k) for k in range(10, 101)]
    assert all(a > b for a, b in zip(factors, factors[1:]))  # falls at every step, with no cut
    plain = RecipeSchedule(100, (0.6, 0.8), (0.5, 0.25), decay="cosine")
    assert plain(0) == 1.0 and math.isclose(plain(100), 0.25) and plain(99) > 0.25
    with pytest.raises(ValueError, match="linear"):
        RecipeSchedule(100, (0.6, 0.8), (0.5, 0.25), decay="linear")
    with pytest.raises(ConfigError, match="lr_decay"):
        Recipe(lr_decay="linear")


def test_presmooth_keeps_constants_and_shape() -> None:
    x = torch.full((2, 3, 16, 20), 0.4)
    y = presmooth(x, 1.0)
    assert y.shape == x.shape and torch.allclose(y, x)
