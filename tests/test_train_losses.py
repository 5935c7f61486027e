"""The training losses: wiring of views to decoders, masking, stop-gradient, and descent."""

from __future__ import annotations

import pytest
import torch

from mbrig.train.config import LossConfig, ModelConfig
from mbrig.train.losses import (
    MULTI_LOG_KEYS,
    SINGLE_LOG_KEYS,
    compute_loss,
    distill_loss,
    scale_pyramid,
    smoothness_loss,
)
from mbrig.train.models import build_model

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

torch.set_num_threads(1)

W = 128
SMALL_PX, WIDE_PX = 2, 10  # r = 5


def _stereo_batch(h: int = 32, w: int = W) -> dict[str, torch.Tensor]:
    """L, R1, R2 cut from one smooth random texture so that L(x) = R1(x - 2) = R2(x - 10)."""
    gen = torch.Generator().manual_seed(7)
    coarse = torch.rand(1, 3, h // 4, (w + 32) // 4, generator=gen)
    tex = torch.nn.functional.interpolate(coarse, size=(h, w + 32), mode="bilinear", align_corners=False)
    off = 16
    return {
        "L": tex[..., off : off + w].contiguous(),
        "R1": tex[..., off + SMALL_PX : off + SMALL_PX + w].contiguous(),
        "R2": tex[..., off + WIDE_PX : off + WIDE_PX + w].contiguous(),
    }


def _const_out(keys_px: dict[str, float], h: int = 32, w: int = W) -> dict[str, list[torch.Tensor]]:
    return {
        k: [torch.full((1, 1, h // 2**i, w // 2**i), px / w) for i in range(4)]
        for k, px in keys_px.items()
    }


def test_multi_loss_is_low_for_true_disparities_and_terms_are_wired_to_the_right_views() -> None:
    cfg = ModelConfig(kind="multi", baseline_ratio=WIDE_PX / SMALL_PX)
    lcfg = LossConfig()
    batch = _stereo_batch()
    good = _const_out({"d_s": SMALL_PX, "d_l": WIDE_PX, "d_r": WIDE_PX, "d_m": WIDE_PX})
    loss, logs = compute_loss(cfg, lcfg, good, batch)
    assert set(logs) == set(MULTI_LOG_KEYS)
    assert loss.dim() == 0 and abs(loss.item() - logs["loss"]) < 1e-6
    assert logs["smooth"] == pytest.approx(0.0, abs=1e-9)  # constant disparities
    assert logs["occluded_frac"] == 0.0  # d_l and d_r agree
    assert logs["distill"] == 0.0  # nothing occluded, and d_m = r d_s anyway
    # Swap the small and wide disparities: every photometric term must get much worse.
    bad = _const_out({"d_s": WIDE_PX, "d_l": SMALL_PX, "d_r": SMALL_PX, "d_m": SMALL_PX})
    _, bad_logs = compute_loss(cfg, lcfg, bad, batch)
    for key in ("ap_small", "ap_wide_left", "ap_wide_right", "ap_multi"):
        assert bad_logs[key] > 3.0 * logs[key], (key, logs[key], bad_logs[key])
    # Terms sum to the total.
    total = sum(logs[k] for k in MULTI_LOG_KEYS if k not in ("loss", "smooth", "occluded_frac"))
    assert logs["loss"] == pytest.approx(total + lcfg.smooth_weight * logs["smooth"], rel=1e-5)


def test_decoder3_photometric_term_counts_only_non_occluded_pixels() -> None:
    cfg = ModelConfig(kind="multi", baseline_ratio=5.0)
    batch = _stereo_batch()
    # d_r far from d_l everywhere: M = 1 at every pixel and every scale.
    out = _const_out({"d_s": SMALL_PX, "d_l": WIDE_PX, "d_r": 30, "d_m": 4})
    _, logs = compute_loss(cfg, LossConfig(), out, batch)
    assert logs["occluded_frac"] == 1.0
    assert logs["ap_multi"] == 0.0
    assert logs["distill"] > 0.0  # d_m = 4 px is pulled towards r d_s = 10 px
    # With d_m = r d_s exactly, L_da vanishes even where everything is occluded.
    out["d_m"] = [5.0 * d for d in out["d_s"]]
    _, logs = compute_loss(cfg, LossConfig(), out, batch)
    assert logs["distill"] == pytest.approx(0.0, abs=1e-7)


def test_single_uses_r1_for_small_and_r2_for_wide() -> None:
    batch = _stereo_batch()
    out_small = _const_out({"d_l": SMALL_PX, "d_r": SMALL_PX})
    small = ModelConfig(kind="single", pair="small")
    wide = ModelConfig(kind="single", pair="wide")
    _, logs_ss = compute_loss(small, LossConfig(), out_small, batch)
    _, logs_ws = compute_loss(wide, LossConfig(), out_small, batch)
    assert set(logs_ss) == set(SINGLE_LOG_KEYS)
    assert logs_ws["ap_left"] > 3.0 * logs_ss["ap_left"]
    assert logs_ss["lr"] == pytest.approx(0.0, abs=1e-7)  # consistent constant disparities
    # The single model needs only L and its pair's view.
    _, logs = compute_loss(small, LossConfig(), out_small, {"L": batch["L"], "R1": batch["R1"]})
    assert logs["loss"] == pytest.approx(logs_ss["loss"])
    with pytest.raises(ValueError, match="R2"):
        compute_loss(wide, LossConfig(), out_small, {"L": batch["L"], "R1": batch["R1"]})


def test_loss_rejects_outputs_of_the_wrong_shape() -> None:
    batch = _stereo_batch()
    out = _const_out({"d_l": 2, "d_r": 2})
    out["d_l"][1] = out["d_l"][1][..., :-1]
    with pytest.raises(ValueError, match="scale 1"):
        compute_loss(ModelConfig(kind="single"), LossConfig(), out, batch)


def test_distill_sends_no_gradient_to_the_small_pair_disparity() -> None:
    d_s = torch.full((1, 1, 8, 16), 0.02, requires_grad=True)
    d_m = torch.full((1, 1, 8, 16), 0.05, requires_grad=True)
    mask = torch.ones(1, 1, 8, 16)
    distill_loss(d_m, d_s, mask, baseline_ratio=5.0).backward()
    assert d_s.grad is None
    assert d_m.grad is not None and d_m.grad.abs().sum() > 0
    # Only masked pixels pull (and, through the 3x3 SSIM window, their direct neighbours).
    d_m.grad = None
    mask[..., :8] = 0.0
    distill_loss(d_m, d_s, mask, baseline_ratio=5.0).backward()
    assert torch.all(d_m.grad[..., :7] == 0) and torch.all(d_m.grad[..., 8:] != 0)


@pytest.mark.timeout(60)
def test_no_gradient_reaches_decoder1_through_distill_in_the_model() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(kind="multi")
    model = build_model(cfg)
    out = model(torch.rand(1, 3, 128, 128))
    mask = torch.ones_like(out["d_m"][0])
    distill_loss(out["d_m"][0], out["d_s"][0], mask, cfg.baseline_ratio).backward()
    assert all(p.grad is None for p in model.decoder_small.parameters())
    assert all(p.grad is None for p in model.decoder_wide.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.decoder_multi.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.encoder.parameters())


def test_smoothness_is_edge_aware() -> None:
    disp = torch.zeros(1, 1, 8, 16)
    disp[..., 8:] = 0.1  # a disparity step between columns 7 and 8
    flat = torch.full((1, 3, 8, 16), 0.5)
    edge = flat.clone()
    edge[..., 8:] = 1.0  # the image has an edge at the same place
    assert smoothness_loss(torch.full_like(disp, 0.1), flat) == 0.0
    assert smoothness_loss(disp, edge) < 0.7 * smoothness_loss(disp, flat)
    # Horizontal only by default (as the official code); smooth_y adds vertical steps.
    disp_y = disp.transpose(2, 3).contiguous()
    flat_y = torch.full((1, 3, 16, 8), 0.5)
    assert smoothness_loss(disp_y, flat_y) == 0.0
    assert smoothness_loss(disp_y, flat_y, smooth_y=True) > 0.0


def test_scale_pyramid_area_resizes() -> None:
    img = torch.rand(2, 3, 64, 128)
    pyr = scale_pyramid(img, 4)
    assert [tuple(p.shape[2:]) for p in pyr] == [(64, 128), (32, 64), (16, 32), (8, 16)]
    assert torch.allclose(pyr[1][0, 0, 0, 0], img[0, 0, :2, :2].mean())
    assert torch.allclose(pyr[3].mean(), img.mean(), atol=1e-6)


@pytest.mark.timeout(120)
@pytest.mark.parametrize("kind", ["multi", "single"])
def test_a_few_adam_steps_lower_the_loss_on_a_fixed_batch(kind: str) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(kind=kind, pair="small")
    lcfg = LossConfig()
    model = build_model(cfg)
    batch = _stereo_batch(h=128, w=128)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    losses = []
    for _ in range(4):
        opt.zero_grad()
        loss, logs = compute_loss(cfg, lcfg, model(batch["L"]), batch)
        assert torch.isfinite(loss)
        loss.backward()
        opt.step()
        losses.append(logs["loss"])
    with torch.no_grad():
        final, _ = compute_loss(cfg, lcfg, model(batch["L"]), batch)
    assert final.item() < losses[0] - 0.01, losses + [final.item()]
