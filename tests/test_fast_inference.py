"""The fast inference graph computes the trained graph's function, with less work."""

from __future__ import annotations

import os
import shutil

import pytest
import torch
import torch.nn.functional as F

from mbrig.tools.bench.bench_infer import count_gflop
from mbrig.train.config import ModelConfig
from mbrig.train.fast_inference import (
    PackedConv2d,
    SubpixelUpconv,
    fast_inference_net,
    fold_batchnorm,
    interleave_phases,
    plain_ops,
    subpixel_upconv_weight,
)
from mbrig.train.models import build_model

#: several seconds or more in all: left out of `make test-fast`
pytestmark = pytest.mark.slow

torch.set_num_threads(2)


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("h,w", [(4, 6), (5, 3), (1, 1)])
def test_subpixel_upconv_equals_upsample_then_conv(h, w):
    torch.manual_seed(h * 10 + w)
    conv = torch.nn.Conv2d(5, 7, 3, padding=1)
    x = torch.randn(2, 5, h, w, generator=_gen(1))
    want = F.elu(conv(F.interpolate(x, scale_factor=2.0, mode="nearest")))
    sub = SubpixelUpconv(conv)
    with torch.no_grad():
        got = sub(x)
        assert got.shape == (2, 7, 2 * h, 2 * w)
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        # the eager path writes the ELU'd phases straight into a buffer: the same numbers
        from mbrig.train.fast_inference import _write_phases_elu

        buf = torch.empty(2, 7 + 3, 2 * h, 2 * w).contiguous(memory_format=torch.channels_last)
        _write_phases_elu(buf[:, :7], sub.phases(x), 7)
        torch.testing.assert_close(buf[:, :7], want, rtol=1e-5, atol=1e-6)


def test_subpixel_weight_sums_the_kernel_taps_per_phase():
    w = torch.arange(9.0).reshape(1, 1, 3, 3)  # rows (0 1 2), (3 4 5), (6 7 8)
    w4 = subpixel_upconv_weight(w)
    assert w4.shape == (4, 1, 2, 2)
    # phase (0,0) reads low-res offsets (-1,0) in both axes: [[w00, w01+w02], [w10+w20, rest]]
    assert w4[0, 0].tolist() == [[0.0, 1 + 2], [3 + 6, 4 + 5 + 7 + 8]]
    # phase (1,1) reads (0,+1): [[w00+w01+w10+w11, w02+w12], [w20+w21, w22]]
    assert w4[3, 0].tolist() == [[0 + 1 + 3 + 4, 2 + 5], [6 + 7, 8.0]]
    assert float(w4.sum(dim=(2, 3)).sub(w.sum()).abs().max()) == 0.0  # every phase keeps all taps
    with pytest.raises(ValueError, match="3, 3"):
        subpixel_upconv_weight(torch.zeros(1, 1, 5, 5))
    with pytest.raises(ValueError, match="stride 1"):
        SubpixelUpconv(torch.nn.Conv2d(2, 2, 3, stride=2, padding=1))


def test_interleave_phases_places_each_phase():
    y = torch.zeros(1, 4, 3, 3)
    for g in range(4):
        y[0, g] = g + 1.0
    out = interleave_phases(y, 1)
    assert out.shape == (1, 1, 4, 4)
    assert out[0, 0, :2, :2].tolist() == [[1.0, 2.0], [3.0, 4.0]]


@pytest.mark.parametrize("h,w", [(7, 9), (1, 1), (2, 3)])
def test_taps_head_equals_the_one_channel_conv(h, w):
    from mbrig.train.fast_inference import TapsHead

    torch.manual_seed(h + w)
    conv = torch.nn.Conv2d(6, 1, 3, padding=1)
    head = TapsHead(conv)
    x = torch.randn(2, 6, h, w, generator=_gen(8)).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        torch.testing.assert_close(head(x), conv(x), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="1 channel"):
        TapsHead(torch.nn.Conv2d(6, 2, 3, padding=1))


def test_fold_batchnorm_equals_conv_then_bn_in_eval():
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(3, 6, 3, stride=2, padding=1, bias=False)
    bn = torch.nn.BatchNorm2d(6).eval()
    bn.running_mean.uniform_(-1, 1)
    bn.running_var.uniform_(0.2, 3)
    bn.weight.data.uniform_(0.5, 2)
    bn.bias.data.uniform_(-1, 1)
    x = torch.randn(2, 3, 9, 8, generator=_gen(2))
    with torch.no_grad():
        torch.testing.assert_close(fold_batchnorm(conv, bn)(x), bn(conv(x)), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("stride,relu,residual", [(1, False, False), (2, True, False), (1, True, True)])
def test_packed_conv_uses_onednn_and_matches_conv2d(stride, relu, residual):
    torch.manual_seed(1)
    conv = torch.nn.Conv2d(8, 16, 3, stride=stride, padding=1)
    packed = PackedConv2d(conv, relu=relu)
    x = torch.randn(2, 8, 12, 10, generator=_gen(3)).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        want = conv(x)
        r = torch.randn(want.shape, generator=_gen(4)).contiguous(memory_format=torch.channels_last) if residual else None
        if r is not None:
            want = want + r
        if relu:
            want = F.relu(want)
        got = packed(x, r)
        assert not packed._onednn_failed and len(packed._packed) == 1  # the oneDNN path ran
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
        x2 = torch.randn(1, 8, 6, 6).contiguous(memory_format=torch.channels_last)
        r2 = torch.randn(1, 16, 6, 6).contiguous(memory_format=torch.channels_last) if residual else None
        torch.testing.assert_close(packed(x2, r2), F.relu(conv(x2) + (0 if r2 is None else r2)) if relu
                                   else conv(x2), rtol=1e-5, atol=1e-5)
        assert len(packed._packed) == 2  # another input shape: packed again, kept apart
        with plain_ops():
            torch.testing.assert_close(packed(x, r), want, rtol=1e-5, atol=1e-5)
        assert len(packed._packed) == 2  # the plain path does not pack
        for side in range(7, 12):  # many shapes: the oldest packed weights are dropped
            packed(torch.randn(1, 8, side, side).contiguous(memory_format=torch.channels_last),
                   torch.randn(1, 16, (side + stride - 1) // stride, (side + stride - 1) // stride)
                   .contiguous(memory_format=torch.channels_last) if residual else None)
        assert len(packed._packed) == 4 and tuple(x.shape) not in packed._packed


@pytest.mark.parametrize("kind,encoder,hw", [("multi", "vgg", (128, 256)), ("single", "resnet18", (64, 96)),
                                             ("multi", "resnet18", (96, 64))])
def test_fast_graph_equals_the_trained_graph(kind, encoder, hw):
    torch.manual_seed(3)
    model = build_model(ModelConfig(kind=kind, encoder=encoder)).eval()
    for m in model.modules():  # BatchNorm statistics as a trained model has them
        if isinstance(m, torch.nn.BatchNorm2d):
            m.running_mean.uniform_(-0.2, 0.2)
            m.running_var.uniform_(0.5, 2.0)
    plain = model.inference_module()
    before = {k: v.clone() for k, v in plain.state_dict().items()}
    fast = fast_inference_net(plain)
    x = torch.rand(2, 3, *hw, generator=_gen(5))
    x_copy = x.clone()
    with torch.inference_mode():
        want = plain(x)
        got = fast(x)
        assert got.shape == want.shape == (2, 1, *hw) and got.is_contiguous()
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-6)
        with plain_ops():  # the traced/exported path: the same numbers
            torch.testing.assert_close(fast(x), want, rtol=1e-5, atol=1e-6)
    assert torch.equal(x, x_copy)  # the input is not written to
    assert all(torch.equal(v, before[k]) for k, v in plain.state_dict().items())  # the model is untouched
    assert all(not m._onednn_failed for m in fast.modules() if isinstance(m, PackedConv2d))
    with pytest.raises(ValueError, match="divisible"):
        fast(torch.rand(1, 3, hw[0] + 1, hw[1]))
    with pytest.raises(TypeError, match="InferenceNet"):
        fast_inference_net(model)


def test_fast_graph_without_onednn_float64():
    # float64 (as CUDA) skips the oneDNN kernels: F.conv2d, the eager buffers and the plain heads
    torch.manual_seed(4)
    model = build_model(ModelConfig(kind="multi", encoder="resnet18")).eval().double()
    plain = model.inference_module()
    fast = fast_inference_net(plain)
    assert next(fast.parameters()).dtype == torch.float64
    x = torch.rand(1, 3, 64, 96, generator=_gen(9), dtype=torch.float64)
    with torch.inference_mode():
        torch.testing.assert_close(fast(x), plain(x), rtol=1e-10, atol=1e-12)
    assert all(not m._packed for m in fast.modules() if isinstance(m, PackedConv2d))


def _upconv_flops(dec, hw: tuple[int, int]) -> tuple[float, float]:
    """Multiply-adds x 2 of the decoder's upconvs: as trained, and as sub-pixel convs."""
    plain = sub = 0.0
    for level, up in zip(dec.levels, dec.upconvs):
        conv = up[0]
        h, w = hw[0] >> (level + 1), hw[1] >> (level + 1)  # its input is at the next coarser level
        plain += 2 * conv.in_channels * conv.out_channels * 9 * (2 * h) * (2 * w)
        sub += 2 * conv.in_channels * 4 * conv.out_channels * 4 * (h + 1) * (w + 1)
    return plain, sub


def test_fast_graph_saves_exactly_the_upconv_work():
    torch.manual_seed(0)
    model = build_model(ModelConfig(kind="multi", encoder="vgg")).eval()
    plain = model.inference_module()
    fast = fast_inference_net(plain)
    hw = (128, 256)
    x = torch.rand(1, 3, *hw)
    g_plain, g_fast = count_gflop(plain, x) * 1e9, count_gflop(fast, x) * 1e9
    up_plain, up_sub = _upconv_flops(model.decoder_multi, hw)
    assert g_plain - g_fast == pytest.approx(up_plain - up_sub, rel=1e-9)
    # 16/36 of the work per output pixel, plus the (h+1)(w+1) border, large at the coarse levels
    assert 16 / 36 < up_sub / up_plain < 0.6


@pytest.mark.timeout(300)
@pytest.mark.skipif(not os.environ.get("MBRIG_SLOW_TESTS"), reason="about a minute of compiling: set MBRIG_SLOW_TESTS=1")
@pytest.mark.skipif(shutil.which("g++") is None and shutil.which("clang++") is None, reason="torch.compile needs a C++ compiler")
def test_compiled_fast_graph_matches_eager():
    from mbrig.train.fast_inference import compile_inference

    torch.manual_seed(0)
    fast = fast_inference_net(build_model(ModelConfig(kind="multi", encoder="resnet18")).eval().inference_module())
    x = torch.rand(1, 3, 64, 64, generator=_gen(6))
    compiled = compile_inference(fast, x)  # checks itself against eager, raises CompileError otherwise
    with torch.inference_mode():
        x2 = torch.rand(1, 3, 64, 64, generator=_gen(7))
        torch.testing.assert_close(compiled(x2), fast(x2), rtol=1e-4, atol=1e-5)
