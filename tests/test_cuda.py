"""The CUDA path (AMP, channels-last training steps and the fast inference graph on a GPU).

Marked ``cuda``: skipped on a machine without a CUDA device; ``bash tools/gpu_check.sh OUT`` runs
them (with the GPU benchmarks) whenever a GPU is available.
"""

from __future__ import annotations

import copy

import pytest
import torch

from mbrig.train.config import LossConfig, ModelConfig
from mbrig.train.fast_inference import fast_inference_net
from mbrig.train.losses import training_loss
from mbrig.train.models import build_model

pytestmark = pytest.mark.cuda


def _batch(b: int, h: int, w: int, device: torch.device, channels_last: bool = False) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    fmt = torch.channels_last if channels_last else torch.contiguous_format
    return {k: torch.rand(b, 3, h, w, generator=g).to(device).contiguous(memory_format=fmt) for k in ("L", "R1", "R2")}


def test_amp_channels_last_train_step_on_cuda():
    device = torch.device("cuda")
    torch.manual_seed(0)
    cfg = ModelConfig(kind="multi", encoder="vgg")
    model = build_model(cfg).to(device).to(memory_format=torch.channels_last).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    scaler = torch.amp.GradScaler("cuda")
    batch = _batch(2, 128, 256, device, channels_last=True)
    before = [p.detach().clone() for p in model.parameters()]
    for _ in range(2):
        loss, logs = training_loss(model, cfg, LossConfig(), batch, amp=True)
        assert loss.dtype == torch.float32 and torch.isfinite(loss)
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()
    torch.cuda.synchronize()
    assert all(torch.isfinite(p).all() for p in model.parameters())
    assert any(not torch.equal(a, p.detach()) for a, p in zip(before, model.parameters()))
    assert set(logs) >= {"loss", "ap_small", "distill"}


@pytest.mark.parametrize("encoder", ["vgg", "resnet18"])
def test_fast_inference_matches_plain_on_cuda(encoder):
    device = torch.device("cuda")
    torch.backends.cudnn.allow_tf32 = False
    torch.manual_seed(0)
    plain = build_model(ModelConfig(kind="multi", encoder=encoder)).inference_module().to(device).eval()
    fast = fast_inference_net(copy.deepcopy(plain))
    x = torch.rand(1, 3, 256, 512, device=device)
    with torch.inference_mode():
        want, got = plain(x), fast(x)
    assert got.device.type == "cuda"
    torch.testing.assert_close(got, want, rtol=1e-3, atol=1e-5)
