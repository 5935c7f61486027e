"""The fast training step (TrainConfig.graph = "fast") computes the plain step's loss and gradients."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from mbrig.train.config import LossConfig, ModelConfig
from mbrig.train.fast_train import fast_compute_loss, model_forward, supports, training_loss
from mbrig.train.losses import compute_loss
from mbrig.train.models import build_model
from mbrig.train.recipe import Recipe
from mbrig.train.ssim import ssim_dissimilarity, ssim_dissimilarity_fused

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

torch.set_num_threads(2)
RTOL = 1e-4


def _batch(b: int, h: int, w: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    base = torch.rand(b, 3, h, w, generator=g)
    # R1, R2: L shifted (a plausible stereo pair) plus noise, so the warps and masks are non-trivial
    return {"L": base, "R1": (base.roll(-1, 3) + 0.05 * torch.rand(b, 3, h, w, generator=g)).clamp(0, 1),
            "R2": (base.roll(-3, 3) + 0.05 * torch.rand(b, 3, h, w, generator=g)).clamp(0, 1)}


def _grads(model: torch.nn.Module, graph: str, cfg: ModelConfig, loss_cfg: LossConfig,
           batch: dict[str, torch.Tensor], recipe: Recipe | None = None,
           ) -> tuple[float, dict[str, float], dict[str, torch.Tensor]]:
    model.zero_grad(set_to_none=True)
    loss, logs = training_loss(graph, model, cfg, loss_cfg, batch, recipe=recipe)
    loss.backward()
    return float(loss.detach()), logs, {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm().clamp_min(1e-30))


FAST = Recipe.fast()


@pytest.mark.parametrize("kind,encoder,loss_cfg,recipe", [
    ("multi", "resnet18", LossConfig(), None),
    ("multi", "vgg", LossConfig(smooth_y=True, num_scales=3), None),
    ("single", "resnet18", LossConfig(), None),
    ("single", "resnet18", LossConfig(ssim_weight=0.0, lr_weight=0.0), None),
    # the fast recipe's loss switches (full_res_loss, min_pairs), each alone and together
    ("multi", "resnet18", LossConfig(), FAST),
    ("multi", "resnet18", LossConfig(), Recipe(full_res_loss=True)),
    ("multi", "resnet18", LossConfig(num_scales=3), Recipe(min_pairs=True)),
    ("single", "resnet18", LossConfig(smooth_y=True), FAST),
    # mix_per_scale: the mean of the full-resolution and the per-scale loss
    ("multi", "resnet18", LossConfig(num_scales=3), dataclasses.replace(FAST, mix_per_scale=True)),
    ("single", "resnet18", LossConfig(), Recipe(full_res_loss=True, mix_per_scale=True)),
    # coarse_scales: the terms at extra levels below the coarsest output, alone and with the fast recipe's switches
    ("multi", "resnet18", LossConfig(), Recipe(coarse_scales=2)),
    ("multi", "resnet18", LossConfig(num_scales=3), dataclasses.replace(FAST, coarse_scales=1)),
    ("single", "resnet18", LossConfig(), Recipe(coarse_scales=2)),
])
def test_fast_step_matches_plain(kind, encoder, loss_cfg, recipe):
    torch.manual_seed(0)
    cfg = ModelConfig(kind=kind, encoder=encoder)
    # float64 network: the warps are piecewise linear in the disparity (a kink at every integer
    # sample position), so float32 rounding of the outputs (1e-6) that moves a sample across a kink
    # changes that pixel's gradient; in float64 the outputs agree to ~1e-15 and round to the same
    # float32 values the loss (always float32) sees
    model = build_model(cfg).double().train()
    h, w = (128, 128) if encoder == "vgg" else (64, 128)
    batch = {k: v.double() for k, v in _batch(2, h, w).items()}
    loss_p, logs_p, g_p = _grads(model, "plain", cfg, loss_cfg, batch, recipe)
    loss_f, logs_f, g_f = _grads(model, "fast", cfg, loss_cfg, batch, recipe)
    assert abs(loss_f - loss_p) <= RTOL * abs(loss_p)
    assert logs_f.keys() == logs_p.keys()
    for k in logs_p:
        assert logs_f[k] == pytest.approx(logs_p[k], rel=RTOL, abs=1e-7), k
    assert g_f.keys() == g_p.keys()
    worst = max(_rel(g_f[n], g_p[n]) for n in g_p)
    assert worst <= RTOL, worst


def test_fast_forward_gradients_float32():
    """In float32 the fast forward's outputs and the gradients of a smooth function of them match."""
    torch.manual_seed(2)
    model = build_model(ModelConfig(kind="multi", encoder="resnet18")).train()
    x = torch.rand(2, 3, 64, 128)
    weights: list[torch.Tensor] = []
    grads = []
    for fwd in (model, lambda t: model_forward(model, t)):
        model.zero_grad(set_to_none=True)
        flat = [d for ds in fwd(x).values() for d in ds]
        if not weights:
            weights = [torch.randn_like(d) for d in flat]
        sum((d * wt).sum() for d, wt in zip(flat, weights)).backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters()})
    assert max(_rel(grads[1][n], grads[0][n]) for n in grads[0]) <= RTOL


def test_fast_forward_equals_model_call():
    torch.manual_seed(1)
    cfg = ModelConfig(kind="multi", encoder="resnet18")
    model = build_model(cfg).eval()
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        want, got = model(x), model_forward(model, x)
    for k in want:
        for a, b in zip(got[k], want[k]):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_fused_ssim_equals_plain():
    g = torch.Generator().manual_seed(3)
    x, y = torch.rand(3, 2, 9, 11, generator=g), torch.rand(3, 2, 9, 11, generator=g)
    torch.testing.assert_close(ssim_dissimilarity_fused(x, y), ssim_dissimilarity(x, y), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("shape", [(2, 3, 64, 96), (1, 2, 65, 77)])  # >= 4096 pixels: the shifted-sum means
def test_fused_ssim_with_shifted_sums_matches_plain_with_gradients(shape):
    g = torch.Generator().manual_seed(4)
    x = torch.rand(*shape, generator=g, dtype=torch.float64).requires_grad_()
    y = torch.rand(*shape, generator=g, dtype=torch.float64).requires_grad_()
    wt = torch.rand(*shape, generator=g, dtype=torch.float64)
    got = ssim_dissimilarity_fused(x, y)
    want = ssim_dissimilarity(x, y)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-12)
    g_got = torch.autograd.grad((got * wt).sum(), (x, y))
    g_want = torch.autograd.grad((want * wt).sum(), (x, y))
    for a, b in zip(g_got, g_want):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_unknown_loss_option_falls_back_to_plain():
    assert supports(LossConfig(smooth_y=True, num_scales=2))
    fields = {f.name for f in dataclasses.fields(LossConfig)}
    extra = fields - {"ssim_weight", "smooth_weight", "num_scales", "occlusion_threshold_px", "lr_weight", "smooth_y"}
    for name in extra:  # options added later (recipes) go through the plain loss
        default = getattr(LossConfig(), name)
        if isinstance(default, bool):
            assert not supports(dataclasses.replace(LossConfig(), **{name: not default}))


def test_fast_loss_logs_keys():
    torch.manual_seed(0)
    cfg = ModelConfig(kind="multi", encoder="resnet18")
    model = build_model(cfg)
    batch = _batch(1, 64, 64)
    with torch.no_grad():
        out = model(batch["L"])
        _, logs = fast_compute_loss(cfg, LossConfig(), out, batch)
        _, want = compute_loss(cfg, LossConfig(), out, batch)
    assert list(logs) == list(want)


def test_presmooth_recipe_takes_the_plain_loss():
    assert supports(LossConfig(), Recipe.fast())
    assert supports(LossConfig(), Recipe(lr_decay="cosine"))  # a rate schedule leaves the loss as it is
    assert not supports(LossConfig(), Recipe(presmooth_px=1.0))
    cfg = ModelConfig(kind="single", encoder="resnet18")
    with torch.no_grad():
        out = build_model(cfg)(_batch(1, 64, 64)["L"])
        with pytest.raises(ValueError, match="compute_loss"):
            fast_compute_loss(cfg, LossConfig(), out, _batch(1, 64, 64), Recipe(presmooth_px=1.0))
