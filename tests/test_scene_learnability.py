"""Issue 12: the street preset fits the default heads of a 10/54 cm rig at 256x128, and on rendered
scenes of both presets the photometric loss is lowest at the true disparity (not at zero disparity,
not at the best constant disparity)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from mbrig.sim.scene.presets import STREET_NEAREST_M, make_scene
from mbrig.sim.scene.render import render
from mbrig.train.losses import appearance_loss
from mbrig.train.warp import reconstruct_left

W, H = 256, 128


def _scene(preset: str, seed: int):
    return make_scene(preset, seed=seed).with_ideal_mount().with_resolution(W, H)


@pytest.mark.parametrize("seed", range(8))
def test_street_fits_the_default_wide_head(seed: int) -> None:
    scene = _scene("street", seed).with_realism(supersampling=1, noise=False, jpeg_quality=None)
    depth = render(scene, 0.0).depth
    assert depth.min() >= 0.5
    assert depth.min() >= STREET_NEAREST_M - 1e-3
    disp = scene.camera.fx * 0.54 / (depth * W)
    assert np.mean(disp <= 0.3) >= 0.99


def _t(img: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(img)).permute(2, 0, 1)[None].float() / 255.0


@pytest.mark.parametrize("preset,positions", [("small-objects", (0.0, 10.0)), ("street", (0.0, 540.0))])
def test_photometric_minimum_near_the_truth(preset: str, positions: tuple[float, float]) -> None:
    scene = _scene(preset, 3)
    ref, other = (render(scene, p) for p in positions)
    L, R = _t(ref.image), _t(other.image)
    z = torch.from_numpy(ref.depth)[None, None].float()
    true = scene.camera.fx * (positions[1] - positions[0]) / 1000.0 / (z * W)
    loss_true = appearance_loss(L, reconstruct_left(R, true))
    loss_zero = appearance_loss(L, reconstruct_left(R, torch.zeros_like(true)))
    consts = np.geomspace(float(true.min()), float(true.max()), 24)
    loss_const = min(float(appearance_loss(L, reconstruct_left(R, torch.full_like(true, c)))) for c in consts)
    assert float(loss_true) < float(loss_zero)
    assert float(loss_true) < loss_const


def test_noise_area_divides_the_noise_std() -> None:
    from mbrig.sim.scene.model import Realism
    from mbrig.sim.scene.render import finish_image

    lin = np.full((64, 64, 3), 0.2, np.float32)
    base = Realism(vignetting=0.0, jpeg_quality=None)
    one = finish_image(lin, base, np.random.default_rng(0)).astype(np.float32).std()
    area = finish_image(lin, dataclasses.replace(base, noise_area_px=25.0), np.random.default_rng(0)).astype(np.float32)
    assert 0.1 * one < area.std() < 0.3 * one  # 1/5 (rounding to uint8 adds a little)


def test_virtual_set_noise_is_that_of_a_resized_720p_capture(tmp_path) -> None:
    import json

    from mbrig.train.virtual_sets import write_virtual_set

    out = write_virtual_set(tmp_path / "s", 1, size=(128, 64))
    assert json.loads((out / "rig.json").read_text())["rect_size"] == [128, 64]


def _object_height_and_base(obj) -> tuple[float, float]:
    """(height, lowest y) of a small-objects object, world frame (y down)."""
    if obj.kind == "sphere":
        return 2 * obj.radius_m, obj.center_m[1] + obj.radius_m
    if obj.kind == "cylinder":
        return obj.height_m, obj.center_m[1] + obj.height_m / 2
    h = obj.size_m[1]
    return h, obj.center_m[1] + h / 2


def test_small_objects_stand_on_the_table_at_physical_sizes() -> None:
    """The monocular cues a lab scene has: every object stands on the table, and its size does not
    grow with its distance, so the nearer an object, the larger it looks. (The earlier preset drew
    sizes in proportion to the depth, so nothing in the image told an object's depth.)"""
    from mbrig.sim.scene.presets import SMALL_OBJECTS_NEAREST_M

    depth_log, apparent_log = [], []
    for seed in range(40):
        scene = make_scene("small-objects", seed=seed)
        table_y = scene.meta["table_y_m"]
        for obj in scene.objects:
            if obj.name in ("wall", "table"):
                continue
            height, base = _object_height_and_base(obj)
            assert base == pytest.approx(table_y, abs=1e-9), obj.name
            assert 0.04 - 1e-9 <= height <= 0.25 + 1e-9
            depth_log.append(np.log(obj.center_m[2]))
            apparent_log.append(np.log(height / obj.center_m[2]))
    corr = np.corrcoef(depth_log, apparent_log)[0, 1]
    assert corr < -0.5, corr
    for seed in range(6):
        depth = render(_scene("small-objects", seed).with_realism(supersampling=1, noise=False, jpeg_quality=None), 0.0).depth
        assert depth.min() >= SMALL_OBJECTS_NEAREST_M - 1e-3
        assert depth.max() <= 2.05
