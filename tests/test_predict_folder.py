"""`mbrig predict` on a folder goes on past unreadable images and ends with the count of failures
(exit 1); without --calib an image far from the training size is warned about."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from mbrig.tools.cli import main
from mbrig.train.checkpoint import save_checkpoint
from mbrig.train.config import ModelConfig
from mbrig.train.models import build_model
from mbrig.train.predict import load_model, size_warning
from mbrig.train.train_config import DataConfig, TrainConfig

torch.set_num_threads(1)

H, W = 64, 128


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("runs") / "multi"
    mc = ModelConfig(kind="multi", encoder="resnet18")
    torch.manual_seed(0)
    cfg = TrainConfig(model=mc, data=DataConfig(height=H, width=W))
    save_checkpoint(run / "model.pt", {"kind": "model", "config": cfg.to_dict(), "model": build_model(mc).state_dict(),
                                       "rig": {"baselines_mm": [2.0, 10.0], "K_rect": [[100.0, 0, W / 2], [0, 100.0, H / 2], [0, 0, 1]],
                                               "rect_size": [W, H]}})
    return run


def test_a_folder_goes_on_past_unreadable_images(run_dir, tmp_path, capsys):
    folder = tmp_path / "in"
    folder.mkdir()
    rng = np.random.default_rng(0)
    for name in ("a.png", "c.png"):
        cv2.imwrite(str(folder / name), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    (folder / "b.png").write_bytes(b"\x89PNG broken")
    out = tmp_path / "out"
    assert main(["predict", str(run_dir), str(folder), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert "b.png" in err and "1 of 3 image(s) could not be read" in err and "Traceback" not in err
    assert (out / "a_disp.npy").is_file() and (out / "c_disp.npy").is_file() and not (out / "b_disp.npy").exists()


def test_far_sizes_are_warned_about_without_calib(run_dir, tmp_path, caplog):
    loaded = load_model(run_dir)
    assert size_warning((H, W), loaded) is None
    assert size_warning((70, 140), loaded) is None  # close enough
    assert "1x1" in size_warning((1, 1), loaded)
    assert size_warning((H, 2 * W), loaded) is not None  # another aspect ratio
    small = tmp_path / "small.png"  # large enough to predict, far from the training size
    cv2.imwrite(str(small), np.zeros((40, 40, 3), np.uint8))
    with caplog.at_level(logging.WARNING):
        assert main(["predict", str(run_dir), str(small), "--out", str(tmp_path / "o")]) == 0
    assert sum("not to be trusted" in r.getMessage() and "small.png" in r.getMessage() for r in caplog.records) == 1


def test_an_image_below_the_minimum_size_is_refused_and_writes_nothing(run_dir, tmp_path, capsys):
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((1, 1, 3), np.uint8))
    out = tmp_path / "o"
    assert main(["predict", str(run_dir), str(tiny), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tiny.png" in err[0] and "1x1 px" in err[0] and "at least 32x32" in err[0], err
    assert not out.exists() or not any(out.iterdir())
