"""The supervised oracle (train/supervised.py): L1 on log disparity against f*B_wide/(Z*W)."""

from __future__ import annotations

import math

import pytest
import torch

from mbrig.train.config import ConfigError, LossConfig, ModelConfig
from mbrig.train.losses import compute_loss
from mbrig.train.supervised import SUPERVISED_LOG_KEYS, log_disparity_l1, supervised_loss, target_disparity

K = 0.05  # the wide pair's disparity (fraction of width) at 1 m
CFG = ModelConfig(kind="supervised", encoder="resnet18", wide_disp_at_1m=K)


def _out(full: torch.Tensor, coarse_value: float) -> dict[str, list[torch.Tensor]]:
    b, _, h, w = full.shape
    return {"d_l": [full] + [torch.full((b, 1, h // 2**i, w // 2**i), coarse_value) for i in range(1, 4)]}


def test_target_is_k_over_depth_and_masks_invalid_pixels():
    depth = torch.tensor([[[[2.0, 0.0], [0.5, float("nan")]]]])
    t, valid = target_disparity(depth, K)
    assert valid.tolist() == [[[[True, False], [True, False]]]]
    assert t[0, 0, 0, 0].item() == pytest.approx(K / 2.0) and t[0, 0, 1, 0].item() == pytest.approx(K / 0.5)


def test_loss_is_zero_at_the_truth_and_grows_away_from_it():
    depth = torch.full((2, 1, 8, 16), 2.0)
    truth = torch.full((2, 1, 8, 16), K / 2.0)
    loss, logs = supervised_loss(CFG, LossConfig(), _out(truth, K / 2.0), {"depth": depth})
    assert loss.item() == pytest.approx(0.0, abs=1e-6) and set(logs) == set(SUPERVISED_LOG_KEYS)
    far, _ = supervised_loss(CFG, LossConfig(), _out(truth * 2.0, K), {"depth": depth})
    assert far.item() == pytest.approx(4 * math.log(2.0), rel=1e-5)  # |ln 2| at each of the 4 scales


@pytest.mark.parametrize("factor, sign", [(1.5, 1.0), (0.5, -1.0)])
def test_gradient_pushes_the_disparity_towards_the_truth(factor, sign):
    depth = torch.full((1, 1, 4, 4), 1.0)
    t, valid = target_disparity(depth, K)
    d = (t * factor).requires_grad_()
    log_disparity_l1(d, t, valid).backward()
    assert torch.all(torch.sign(d.grad) == sign)  # too large: descent lowers it; too small: raises it


def test_invalid_pixels_do_not_count():
    depth = torch.tensor([[[[1.0, 0.0]]]])
    t, valid = target_disparity(depth, K)
    a = log_disparity_l1(torch.tensor([[[[K, 1e-3]]]]), t, valid)
    b = log_disparity_l1(torch.tensor([[[[K, 0.9]]]]), t, valid)
    assert a.item() == pytest.approx(0.0, abs=1e-7) and b.item() == pytest.approx(0.0, abs=1e-7)


def test_compute_loss_dispatches_and_needs_depth_and_the_rig():
    depth = torch.full((1, 1, 8, 8), 1.0)
    out = _out(torch.full((1, 1, 8, 8), K), K)
    loss, logs = compute_loss(CFG, LossConfig(), out, {"depth": depth})
    assert loss.item() == pytest.approx(0.0, abs=1e-6) and "log_l1_full" in logs
    with pytest.raises(ValueError, match="depth"):
        compute_loss(CFG, LossConfig(), out, {})
    with pytest.raises(ValueError, match="wide_disp_at_1m"):
        compute_loss(ModelConfig(kind="supervised", encoder="resnet18"), LossConfig(), out, {"depth": depth})
    with pytest.raises(ValueError, match=r"\(B,1,h,w\)"):
        log_disparity_l1(torch.zeros(1, 2, 4, 4), torch.ones(1, 1, 4, 4), torch.ones(1, 1, 4, 4, dtype=torch.bool))


def test_the_supervised_kind_is_the_single_network_on_the_wide_pair():
    from mbrig.train.models import SingleBaselineNet, build_model

    with pytest.raises(ConfigError, match="wide"):
        ModelConfig(kind="supervised", pair="small")
    assert isinstance(build_model(CFG), SingleBaselineNet)
