"""One rig reader: a rig.json written by `mbrig calibrate` gives the same baselines and focal
length to training, evaluation, prediction and a checkpoint; the reader's rules."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from mbrig.train.checkpoint import inference_state_dict, read_checkpoint, save_checkpoint
from mbrig.train.config import ModelConfig
from mbrig.train.config_for_data import config_for_data, rig_meta_for_checkpoint
from mbrig.train.data import RigInfo, read_rig_info
from mbrig.train.errors import DatasetError
from mbrig.train.evaluate import session_geometry
from mbrig.train.geometry import RigGeometry, geometry_from_rig_dict, parse_rig
from mbrig.train.train_config import DataConfig, TrainConfig

torch.set_num_threads(1)

CALIBRATED = Path(__file__).parent / "data" / "calibrated-rig"


@pytest.fixture()
def calibrated_folder(tmp_path) -> Path:
    """A session folder holding the rig.json and session.json of a real mbrig calibration."""
    s = tmp_path / "lab1"
    s.mkdir()
    for name in ("rig.json", "session.json"):
        shutil.copy(CALIBRATED / name, s / name)
    return s


def _same(g: RigGeometry | None, fx: float, width: int, base: tuple[float, float]) -> None:
    assert g is not None
    assert (g.fx_px, g.width_px, g.baselines_mm) == (fx, width, base)


@pytest.mark.timeout(60)
def test_one_rig_json_gives_the_same_geometry_everywhere(calibrated_folder, tmp_path):
    from mbrig.formats.rigfile import load_rig
    from mbrig.train.models import build_model
    from mbrig.train.predict import RawImageRectifier, load_model

    raw = json.loads((calibrated_folder / "rig.json").read_text())
    assert raw["format"] == "mbrig-rig" and len(raw["baselines_mm"]) == 2 and not raw["mirrored"]
    written = load_rig(calibrated_folder / "rig.json")  # the calibration's own reader accepts it
    assert written.has_stage and written.has_rectification and written.baselines_mm == raw["baselines_mm"]
    fx, width, base = raw["K_rect"][0][0], raw["rect_size"][0], tuple(raw["baselines_mm"])
    assert 2.0 < base[0] < 2.01 and 10.0 < base[1] < 10.05 and fx > 500  # what the calibration measured

    info = read_rig_info(calibrated_folder)  # training (config_for_data, the trainer)
    assert info.source == "rig.json" and info.baselines_mm == base and info.focal_px == fx
    assert info.rect_size == (640, 480)
    # training's view holds the calibration's own Rig figures (one type: mbrig.formats.rigfile.Rig)
    assert (info.rig.K_rect, info.rig.rect_size, info.rig.baselines_mm) == (written.K_rect, written.rect_size, written.baselines_mm)
    _same(info.geometry(), fx, width, base)
    _same(session_geometry(calibrated_folder), fx, width, base)  # evaluation
    _same(geometry_from_rig_dict(raw), fx, width, base)  # prediction's rig dicts
    _same(RawImageRectifier.from_file(calibrated_folder / "rig.json").geometry, fx, width, base)  # mbrig predict --calib

    cfg = TrainConfig(model=ModelConfig(kind="multi", encoder="resnet18"), data=DataConfig(height=64, width=128))
    tuned = config_for_data(cfg, [calibrated_folder], near_m=0.3).model
    assert tuned.baseline_ratio == pytest.approx(base[1] / base[0], rel=1e-12)
    assert tuned.max_disp_wide == pytest.approx(2 * fx / width * base[1] / 1000 / 0.3, rel=1e-12)

    # The trainer's checkpoint entry, saved and read back as prediction and evaluation read it.
    meta = rig_meta_for_checkpoint(info, cfg)
    assert meta["focal_px_train"] == pytest.approx(fx * 128 / width)
    assert parse_rig(meta) == parse_rig(info.to_dict()) == RigInfo.of(base, info.K_rect, (640, 480), "rig.json")
    torch.manual_seed(0)
    model = build_model(cfg.model)
    run = tmp_path / "run"
    save_checkpoint(run / "model.pt", {"kind": "model", "config": cfg.to_dict(), "weights": "inference",
                                       "model": inference_state_dict(model.state_dict(), "multi"), "rig": meta})
    _same(geometry_from_rig_dict(read_checkpoint(run)["rig"]), fx, width, base)
    _same(load_model(run).geometry, fx, width, base)


def test_rig_reader_rules(tmp_path, caplog):
    K = [[700.0, 0, 320], [0, 700.0, 240], [0, 0, 1]]
    # R1 and R2 are the first two views after L (a longer plan rectifies only L, R1, R2)
    assert parse_rig({"baselines_mm": [2.0, 10.0, 20.0]}).baselines_mm == (2.0, 10.0)
    assert parse_rig({"baselines_mm": [0, -2.0, -10.0]}).baselines_mm == (2.0, 10.0)  # per view, L first
    assert parse_rig({"baselines_mm": {"values": [{"value": 2.0}, {"value": 10.0}]}}).baselines_mm == (2.0, 10.0)
    assert parse_rig({"baselines_mm": {"small": 2.0, "wide": 10.0}}).baselines_mm == (2.0, 10.0)
    for bad in ([2.0], [2.0, float("nan")], [2.0, "10"], [2.0, True], "2,10", {"R1": 2.0}):
        info = parse_rig({"baselines_mm": bad})
        assert info.baselines_mm is None and info.source == "none", bad
    with pytest.raises(DatasetError, match=r"R1 a 10 mm baseline, wider than R2's 2 mm.*--positions 0,2,10"):
        parse_rig({"baselines_mm": [10.0, 2.0]}, source="x/rig.json")

    # The capture plan: offsets from L (the stage need not start at 0), with one warning per file
    with caplog.at_level(logging.WARNING, logger="mbrig.train.geometry"):
        plan = {"positions_mm": [5.0, 7.0, 15.0, 25.0]}
        info = parse_rig({"K_rect": K, "rect_size": [640, 480]}, plan, source="a/rig.json")
        assert info.baselines_mm == (2.0, 10.0) and info.source == "session.json plan"
        g = geometry_from_rig_dict({"K_rect": K, "rect_size": [640, 480]}, "a/rig.json", {"plan": plan})
        assert g is not None and g.baselines_mm == (2.0, 10.0) and "session.json plan" in g.source
    assert caplog.text.count("commanded positions") == 1
    with pytest.raises(DatasetError, match="capture plan"):
        parse_rig({}, {"positions_mm": [0, 10, 2]})

    # The focal length: K_rect 3x3, flat, P_rect 3x4, nested "rectified"; else a checkpoint's focal_px
    for rig in ({"K_rect": K}, {"K_rect": sum(K, [])}, {"P_rect": [r + [0.0] for r in K]},
                {"rectified": {"K_rect": K, "rect_size": [640, 480]}}):
        info = parse_rig({**rig, "rect_size": [640, 480], "baselines_mm": [2, 10]})
        assert info.focal_px == 700.0 and info.rect_size == (640, 480), rig
    only_f = parse_rig({"focal_px": 350.0, "rect_size": [320, 240], "baselines_mm": [2, 10]})
    assert only_f.K_rect is None and only_f.geometry() == RigGeometry(350.0, 320, (2.0, 10.0), "rig.json")
    assert parse_rig(only_f.to_dict()) == only_f
    for rig in ({"K_rect": "bad"}, {"K_rect": [[0, 0, 0], [0, 1, 0], [0, 0, 1]]}, {"K_rect": [[np.inf] * 3] * 3}):
        assert parse_rig(rig).focal_px is None, rig
    assert parse_rig({"K_rect": K, "baselines_mm": [2, 10]}).geometry() is None  # no width
    assert parse_rig({"K_rect": K, "baselines_mm": [2, 10]}).geometry(width_hint=640).width_px == 640
    assert parse_rig({"K_rect": K, "size": [640, 480]}).rect_size == (640, 480)

    # A session folder reads session.json only when rig.json has no baselines
    s = tmp_path / "s"
    s.mkdir()
    (s / "rig.json").write_text(json.dumps({"baselines_mm": [2.0, 10.0]}))
    (s / "session.json").write_text("{not json")
    assert read_rig_info(s).baselines_mm == (2.0, 10.0)
    (s / "rig.json").write_text(json.dumps({"K_rect": K}))
    with pytest.raises(DatasetError, match="session.json: unreadable"):
        read_rig_info(s)


def test_focal_length_and_baseline_overrides_replace_the_rigs(calibrated_folder):
    """`mbrig eval --focal-px F --baselines-mm S,W`: each override replaces the rig's figure and leaves the other."""
    g = session_geometry(calibrated_folder)
    both = session_geometry(calibrated_folder, fx_px=500.0, baselines_mm=(3.0, 12.0))
    assert (both.fx_px, both.width_px, both.baselines_mm) == (500.0, g.width_px, (3.0, 12.0))
    only_b = session_geometry(calibrated_folder, baselines_mm=(3.0, 12.0))
    assert (only_b.fx_px, only_b.baselines_mm) == (g.fx_px, (3.0, 12.0))
    only_f = session_geometry(calibrated_folder, fx_px=500.0)
    assert (only_f.fx_px, only_f.baselines_mm) == (500.0, g.baselines_mm)
    info = read_rig_info(calibrated_folder)
    assert info.with_overrides().rig == info.rig and info.with_overrides(fx_px=500.0).K_rect is None
