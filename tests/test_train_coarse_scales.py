"""The recipe's ``coarse_scales``: the per-scale photometric terms at extra pyramid levels below the
coarsest output (the street preset's near crates, docs/bench/depth-street-cpu.md)."""
from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from mbrig.tools.recipe_flags import recipe_with_switches
from mbrig.train.config import ConfigError, LossConfig, ModelConfig
from mbrig.train.losses import appearance_loss, compute_loss, training_loss
from mbrig.train.models import build_model
from mbrig.train.recipe import Recipe
from mbrig.train.warp import reconstruct_left, reconstruct_right

H, W = 64, 128


def _views(shift_px: int = 24) -> dict[str, torch.Tensor]:
    """Fine noise over a long sinusoid; R_B(x) = L(x + d_B) with d = 4 px (R1) and ``shift_px`` (R2)."""
    g = torch.Generator().manual_seed(0)
    x = torch.arange(W + shift_px + 8).float()
    fine = torch.rand(1, 3, H, W + shift_px + 8, generator=g)
    wave = torch.sin(2 * math.pi * x / 90)[None, None, None, :] * torch.tensor([1.0, 0.6, 0.3])[None, :, None, None]
    base = (0.5 * fine + 0.5 * (0.5 + 0.4 * wave)).clamp(0, 1)
    return {"L": base[..., :W], "R1": base[..., 4:4 + W], "R2": base[..., shift_px:shift_px + W]}


def _uniform(keys: tuple[str, ...], d: float) -> dict[str, list[torch.Tensor]]:
    return {k: [torch.full((1, 1, H // 2**i, W // 2**i), d) for i in range(4)] for k in keys}


def _down(t: torch.Tensor, k: int) -> torch.Tensor:
    return F.interpolate(t, size=(t.shape[-2] // 2**k, t.shape[-1] // 2**k), mode="area")


def test_recipe_field_flag_and_range() -> None:
    assert Recipe().coarse_scales == 0
    assert recipe_with_switches("paper", {"coarse_scales": 2}) == Recipe(coarse_scales=2)
    for bad in (-1, 4):
        with pytest.raises(ConfigError, match="coarse_scales"):
            Recipe(coarse_scales=bad)


def test_single_adds_the_terms_of_the_levels_below_the_coarsest() -> None:
    torch.manual_seed(0)
    batch = _views()
    cfg = ModelConfig(kind="single", pair="wide", encoder="resnet18")
    out = {k: [torch.rand(1, 1, H // 2**i, W // 2**i) * 0.3 for i in range(4)] for k in ("d_l", "d_r")}
    _, paper = compute_loss(cfg, LossConfig(), out, batch, Recipe())
    _, coarse = compute_loss(cfg, LossConfig(), out, batch, Recipe(coarse_scales=2))
    left, right = _down(batch["L"], 3), _down(batch["R2"], 3)
    d_l, d_r = out["d_l"][3], out["d_r"][3]
    extra_l = sum(float(appearance_loss(_down(left, k), reconstruct_left(_down(right, k), _down(d_l, k))))
                  for k in (1, 2))
    extra_r = sum(float(appearance_loss(_down(right, k), reconstruct_right(_down(left, k), _down(d_r, k))))
                  for k in (1, 2))
    assert coarse["ap_left"] == pytest.approx(paper["ap_left"] + extra_l, rel=1e-5)
    assert coarse["ap_right"] == pytest.approx(paper["ap_right"] + extra_r, rel=1e-5)
    assert coarse["smooth"] == pytest.approx(paper["smooth"], rel=1e-6)  # no smoothness term below


def test_multi_adds_the_small_pairs_term_below_the_coarsest() -> None:
    torch.manual_seed(1)
    batch = _views()
    cfg = ModelConfig(kind="multi", encoder="resnet18")
    out = {k: [torch.rand(1, 1, H // 2**i, W // 2**i) * 0.3 for i in range(4)] for k in ("d_s", "d_l", "d_r", "d_m")}
    _, paper = compute_loss(cfg, LossConfig(), out, batch, Recipe())
    _, coarse = compute_loss(cfg, LossConfig(), out, batch, Recipe(coarse_scales=1))
    extra = float(appearance_loss(_down(batch["L"], 4), reconstruct_left(_down(batch["R1"], 4),
                                                                         _down(out["d_s"][3], 1))))
    assert coarse["ap_small"] == pytest.approx(paper["ap_small"] + extra, rel=1e-5)
    for key in ("ap_wide_left", "ap_wide_right", "ap_multi", "distill"):
        assert coarse[key] >= paper[key]
    assert coarse["occluded_frac"] == paper["occluded_frac"]  # the full-resolution mask's share


def test_coarse_terms_fall_towards_a_far_off_true_disparity() -> None:
    """A 24 px shift on a 128 px image: the added terms fall all the way from zero to the truth."""
    batch = _views(24)
    cfg = ModelConfig(kind="single", pair="wide", encoder="resnet18")
    added = []
    for s in (0.0, 0.25, 0.5, 0.75, 1.0):
        out = _uniform(("d_l", "d_r"), s * 24 / W)
        _, paper = compute_loss(cfg, LossConfig(), out, batch, Recipe())
        _, coarse = compute_loss(cfg, LossConfig(), out, batch, Recipe(coarse_scales=2))
        added.append(coarse["ap_left"] - paper["ap_left"])
    assert all(a > b for a, b in zip(added, added[1:])), added


def test_gradient_reaches_the_coarsest_head_and_the_training_step_computes_that_loss() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(kind="multi", encoder="resnet18", max_disp_small=0.02, max_disp_wide=0.1)
    model = build_model(cfg)
    batch = _views()
    rec = Recipe(coarse_scales=2)
    step, _ = training_loss(model, cfg, LossConfig(), batch, recipe=rec)
    paper_step, _ = training_loss(model, cfg, LossConfig(), batch, recipe=Recipe())
    plain, _ = compute_loss(cfg, LossConfig(), model(batch["L"]), batch, rec)
    assert float(step.detach()) == pytest.approx(float(plain.detach()), rel=1e-6)
    assert float(step.detach()) > float(paper_step.detach())  # the extra levels' terms are in the step's loss
    out = model(batch["L"])
    out["d_s"][3].retain_grad()
    paper, _ = compute_loss(cfg, LossConfig(), out, batch, Recipe())
    g_paper = torch.autograd.grad(paper, out["d_s"][3], retain_graph=True)[0]
    loss, _ = compute_loss(cfg, LossConfig(), out, batch, rec)
    g = torch.autograd.grad(loss, out["d_s"][3])[0]
    assert not torch.allclose(g, g_paper)


def test_too_small_an_input_is_refused_in_one_line() -> None:
    cfg = ModelConfig(kind="single", pair="wide", encoder="resnet18")
    out = {k: [torch.full((1, 1, 16 // 2**i, 32 // 2**i), 0.1) for i in range(4)] for k in ("d_l", "d_r")}
    batch = {k: torch.rand(1, 3, 16, 32) for k in ("L", "R2")}
    with pytest.raises(ValueError, match=r"coarse_scales 2: the pyramid's level 4 would be 1x2 px \(level 3 is 2x4\)"):
        compute_loss(cfg, LossConfig(), out, batch, Recipe(coarse_scales=2))


def test_training_config_refuses_a_size_too_small_for_the_coarse_levels() -> None:
    from mbrig.train.errors import TrainError
    from mbrig.train.train_config import DataConfig, TrainConfig

    TrainConfig(data=DataConfig(height=128, width=256), recipe=Recipe(coarse_scales=3))  # 1/64: 2x4 px
    with pytest.raises(TrainError, match=r"coarse_scales 3: at 64x128 the pyramid's level 6 would be under 2 px"):
        TrainConfig(data=DataConfig(height=64, width=128), recipe=Recipe(coarse_scales=3))
