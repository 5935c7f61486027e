"""model.pt holds only what inference and evaluation need; old full model.pt files still load."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from mbrig.train.checkpoint import TRAINING_ONLY_MODULES, inference_state_dict, load_checkpoint, save_checkpoint
from mbrig.train.config import ModelConfig
from mbrig.train.errors import CheckpointError
from mbrig.train.models import build_model, count_parameters
from mbrig.train.predict import load_model
from mbrig.train.train_config import DataConfig, TrainConfig

torch.set_num_threads(1)

H, W = 32, 64


def _save(path: Path, model: torch.nn.Module, cfg: TrainConfig, inference: bool) -> Path:
    payload = {"kind": "model", "config": cfg.to_dict(), "model": model.state_dict()}
    if inference:  # as the trainer writes model.pt
        payload.update(weights="inference", model=inference_state_dict(model.state_dict(), cfg.model.kind))
    return save_checkpoint(path, payload)


@pytest.mark.timeout(60)
def test_inference_model_pt_is_smaller_and_predicts_the_same(tmp_path):
    cfg = TrainConfig(model=ModelConfig(kind="multi", encoder="resnet18"), data=DataConfig(height=H, width=W))
    torch.manual_seed(0)
    full = build_model(cfg.model).eval()
    old = _save(tmp_path / "old" / "model.pt", full, cfg, inference=False)  # a model.pt from before
    new = _save(tmp_path / "new" / "model.pt", full, cfg, inference=True)
    kept = inference_state_dict(full.state_dict(), "multi")
    assert kept and all(k.startswith(("encoder.", "decoder_multi.")) for k in kept)
    assert set(full.state_dict()) - set(kept) == {k for k in full.state_dict()
                                                  if k.startswith(("decoder_small.", "decoder_wide."))}
    ratio = new.stat().st_size / old.stat().st_size
    share = (count_parameters(full.encoder) + count_parameters(full.decoder_multi)) / count_parameters(full)
    assert ratio == pytest.approx(share, abs=0.02) and ratio < 0.75

    x = torch.rand(1, 3, H, W, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        want = full.infer(x)
        m_old, _, meta_old = load_checkpoint(old)
        m_new, cfg_new, meta_new = load_checkpoint(new)
        assert (meta_old["weights"], meta_new["weights"]) == ("full", "inference") and cfg_new == cfg
        torch.testing.assert_close(m_old.infer(x), want, rtol=0, atol=0)
        torch.testing.assert_close(m_new.infer(x), want, rtol=0, atol=0)
        torch.testing.assert_close(m_new.inference_module()(x), want, rtol=0, atol=0)
        # prediction, evaluation and export load through load_model (test_predict_export: old files);
        # its graph may fuse layers: float tolerance
        torch.testing.assert_close(load_model(new.parent).module(x), want)
        m_old(x)  # the whole training model of an old file still runs
        with pytest.raises(CheckpointError, match="only the inference weights.*last.pt"):
            m_new(x)

    # weights of another model are refused with the file named, not silently half-loaded
    other = {k.replace("decoder_multi.", "decoder."): v for k, v in kept.items()}  # the single model's names
    bad = save_checkpoint(tmp_path / "bad.pt", {"kind": "model", "config": cfg.to_dict(), "weights": "inference",
                                                "model": other})
    with pytest.raises(CheckpointError, match="bad.pt: weights do not fit"):
        load_checkpoint(bad)


def test_single_model_keeps_its_one_decoder():
    assert TRAINING_ONLY_MODULES["single"] == ()
    single = build_model(ModelConfig(kind="single", encoder="resnet18"))
    assert inference_state_dict(single.state_dict(), "single").keys() == single.state_dict().keys()
