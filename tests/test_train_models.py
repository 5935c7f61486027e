"""Networks and models: exact parameter counts, output shapes and ranges, inference path,
configuration round trips and errors."""

from __future__ import annotations

import io

import pytest
import torch

from mbrig.errors import MbrigError
from mbrig.train.config import ConfigError, LossConfig, ModelConfig
from mbrig.train.errors import TrainError
from mbrig.train.models import OUTPUT_KEYS, build_model, count_parameters
from mbrig.train.networks import ResNet18Encoder, VGGEncoder

torch.set_num_threads(1)


@pytest.mark.timeout(60)
def test_parameter_counts_match_the_paper_and_monodepth() -> None:
    multi = build_model(ModelConfig(kind="multi", encoder="vgg"))
    single = build_model(ModelConfig(kind="single", encoder="vgg"))
    assert count_parameters(multi) == 66_204_752  # 66.2M in the paper
    assert count_parameters(single) == 31_600_072  # Monodepth's VGG
    # The exported path: encoder + decoder 3 only (one-channel heads).
    assert count_parameters(multi.inference_module()) == 14_294_560 + 17_302_340
    assert count_parameters(VGGEncoder()) == 14_294_560
    # torchvision's resnet18 has 11,689,512 parameters; minus its fc (512*1000 + 1000).
    assert count_parameters(ResNet18Encoder()) == 11_689_512 - 513_000


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    "cfg,size",
    [
        (ModelConfig(kind="multi", encoder="vgg"), (128, 256)),
        (ModelConfig(kind="single", pair="small", encoder="vgg"), (128, 128)),
        (ModelConfig(kind="multi", encoder="resnet18"), (64, 96)),
        (ModelConfig(kind="single", pair="wide", encoder="resnet18"), (64, 64)),
    ],
    ids=["multi-vgg", "single-small-vgg", "multi-resnet18", "single-wide-resnet18"],
)
def test_forward_shapes_ranges_and_infer(cfg: ModelConfig, size: tuple[int, int]) -> None:
    torch.manual_seed(0)
    model = build_model(cfg).eval()
    h, w = size
    left = torch.rand(2, 3, h, w)
    with torch.no_grad():
        out = model(left)
        disp = model.infer(left)
    assert set(out) == set(OUTPUT_KEYS[cfg.kind])
    for key, disps in out.items():
        assert [tuple(d.shape) for d in disps] == [(2, 1, h // 2**i, w // 2**i) for i in range(4)]
        top = cfg.max_disp_small if key == "d_s" else (
            cfg.single_max_disp if cfg.kind == "single" else cfg.max_disp_wide
        )
        for d in disps:
            assert float(d.min()) > 0.0 and float(d.max()) < top
    infer_key = "d_m" if cfg.kind == "multi" else "d_l"
    assert disp.shape == (2, 1, h, w)
    assert torch.allclose(disp, out[infer_key][0])


@pytest.mark.timeout(60)
def test_infer_runs_only_the_encoder_and_decoder3() -> None:
    torch.manual_seed(0)
    model = build_model(ModelConfig(kind="multi"))
    called: list[str] = []
    for name in ("decoder_small", "decoder_wide", "decoder_multi"):
        getattr(model, name).register_forward_hook(lambda *_, n=name: called.append(n))
    with torch.no_grad():
        model.infer(torch.rand(1, 3, 128, 128))
    assert called == ["decoder_multi"]
    module = model.inference_module()
    keys = set(module.state_dict())
    assert keys and all(k.startswith(("encoder.", "decoder.")) for k in keys)
    # Shared weights, not a copy; it starts in the model's mode (exporters read the top flag).
    assert module.encoder is model.encoder and module.decoder is model.decoder_multi
    assert module.training
    model.eval()
    assert not model.inference_module().training and not model.encoder.training


def test_inference_module_of_an_eval_resnet_uses_running_statistics() -> None:
    torch.manual_seed(0)
    model = build_model(ModelConfig(kind="single", encoder="resnet18"))
    left = torch.rand(2, 3, 64, 64)
    model.train()
    with torch.no_grad():
        model(left)  # moves BatchNorm's running statistics away from (0, 1)
    model.eval()
    graph = model.inference_module()
    assert not graph.training
    with torch.no_grad():
        ref = model(left[:1])["d_l"][0]
        # Batch statistics would make one image's disparity depend on the other's.
        assert torch.allclose(graph(left)[:1], ref, atol=1e-6)


@pytest.mark.timeout(60)
def test_inference_module_of_an_eval_resnet_exports_to_onnx_in_eval_mode() -> None:
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnx")
    torch.manual_seed(0)
    model = build_model(ModelConfig(kind="single", encoder="resnet18"))
    left = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        model(torch.rand(2, 3, 64, 64))  # train mode: running statistics move
    model.eval()
    buf = io.BytesIO()
    torch.onnx.export(model.inference_module(), (left,), buf, input_names=["L"], dynamo=False)
    got = ort.InferenceSession(buf.getvalue()).run(None, {"L": left.numpy()})[0]
    with torch.no_grad():
        ref = model.infer(left).numpy()
    assert abs(got - ref).max() < 1e-5


def test_single_small_heads_use_the_small_pair_range() -> None:
    small = build_model(ModelConfig(kind="single", pair="small", encoder="resnet18"))
    wide = build_model(ModelConfig(kind="single", pair="wide", encoder="resnet18"))
    assert small.decoder.max_disp == pytest.approx(0.08)
    assert wide.decoder.max_disp == pytest.approx(0.3)


def test_bad_input_shapes_are_clear_value_errors() -> None:
    model = build_model(ModelConfig(kind="single", encoder="resnet18"))
    with pytest.raises(ValueError, match="divisible by 32"):
        model(torch.rand(1, 3, 64, 100))
    with pytest.raises(ValueError, match=r"\(B,3,H,W\)"):
        model(torch.rand(1, 1, 64, 64))
    with pytest.raises(ValueError, match="divisible by 128"):
        VGGEncoder()(torch.rand(1, 3, 64, 128))


def test_configs_round_trip_and_survive_weights_only_load() -> None:
    mcfg = ModelConfig(kind="single", pair="small", encoder="resnet18", baseline_ratio=4.8)
    lcfg = LossConfig(smooth_weight=0.2, num_scales=3, smooth_y=True)
    assert ModelConfig.from_dict(mcfg.to_dict()) == mcfg
    assert LossConfig.from_dict(lcfg.to_dict()) == lcfg
    assert ModelConfig.from_dict({"kind": "single"}) == ModelConfig(kind="single")
    buf = io.BytesIO()
    torch.save({"model": mcfg.to_dict(), "loss": lcfg.to_dict()}, buf)
    buf.seek(0)
    loaded = torch.load(buf, weights_only=True)
    assert ModelConfig.from_dict(loaded["model"]) == mcfg
    assert LossConfig.from_dict(loaded["loss"]) == lcfg
    with pytest.raises(Exception):
        mcfg.kind = "multi"  # type: ignore[misc]  # frozen


@pytest.mark.parametrize(
    "factory,match",
    [
        (lambda: ModelConfig(kind="triple"), "multi, single or supervised"),
        (lambda: ModelConfig(pair="medium"), "small or wide"),
        (lambda: ModelConfig(encoder="resnet50"), "vgg, resnet18"),
        (lambda: ModelConfig(baseline_ratio=0.0), "baseline_ratio"),
        (lambda: ModelConfig(max_disp_small=1.5), "max_disp_small"),
        (lambda: LossConfig(num_scales=5), "num_scales"),
        (lambda: LossConfig(ssim_weight=1.2), "ssim_weight"),
        (lambda: ModelConfig.from_dict({"kind": "multi", "depth": 3}), "unknown key.*'depth'"),
        (lambda: LossConfig.from_dict({"num_scales": "4"}), "integer"),
        (lambda: ModelConfig.from_dict({"baseline_ratio": "5"}), "number"),
    ],
)
def test_bad_settings_raise_one_line_config_errors(factory, match: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ConfigError, match=match) as info:
        factory()
    assert isinstance(info.value, (MbrigError, TrainError)) and isinstance(info.value, ValueError)
    assert isinstance(info.value, TrainError)
    assert "\n" not in str(info.value)
