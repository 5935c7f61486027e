"""Tests that fail for changes no other test noticed (issue 14, point 7): the journal's fsync, the
mirrored rig's rectified cx, the driver's "stopped short" tolerance, occlusion_mask's default
threshold, and the Eigen metrics end to end against hand-computed values."""

from __future__ import annotations

import math
import os

import cv2
import numpy as np
import pytest
import torch

from mbrig.formats.rigfile import Rig
from mbrig.calibrate.rectify import compute_rectification, rectify_points
from mbrig.capture.errors import StageFault
from mbrig.capture.zaber import ZaberStage
from mbrig.formats.session import SessionFolder
from mbrig.sim.zaber.simulator import FaultConfig, ZaberSimulator
from mbrig.capture.zaber_config import LinkConfig, ZaberConfig


def test_the_journal_line_is_fsynced(tmp_path, monkeypatch):
    """An fsync recorder (a spy on the OS call): the journal's own file descriptor is fsynced."""
    synced: list[str] = []
    real = os.fsync

    def record(fd: int) -> None:
        synced.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(os, "fsync", record)
    folder = SessionFolder(tmp_path / "S")
    folder.path.mkdir()
    folder.append_journal({"kind": "scene", "id": 0, "files": [{"path": "scenes/0000/pos0.png"}]})
    journal = os.path.realpath(folder.journal_path)
    assert journal in synced
    n = len(synced)
    folder.append_journal({"kind": "scene", "id": 1, "files": [{"path": "scenes/0001/pos0.png"}]})
    assert synced[n:].count(journal) == 1  # every line, not only the first


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_rectify_points_agree_with_a_projection_through_the_stored_k_rect(sign):
    """Points of every view, rectified, land where the stored K_rect projects them (mirrored or not),
    and where an independent stereoRectify says (the written image's x = W - 1 - x for mirrored)."""
    K = np.array([[610.0, 0.0, 318.2], [0.0, 612.0, 241.7], [0.0, 0.0, 1.0]])
    dist = np.array([-0.12, 0.05, 0.001, -0.0007, 0.0])
    size = (640, 480)
    centres = np.array([[0.0, 0.0, 0.0], [2.0, 0.03, 0.01], [10.0, 0.15, 0.05]]) * sign
    rect = compute_rectification(Rig.from_camera(K, dist, size), centres)
    assert rect.mirrored == (sign < 0)
    T = -centres[2] * 1e-3
    R1, _, P1, *_ = cv2.stereoRectify(K, dist, K, dist, size, np.eye(3), T.reshape(3, 1),
                                      flags=cv2.CALIB_ZERO_DISPARITY, alpha=0.0, newImageSize=size)
    rng = np.random.default_rng(3)
    X = np.column_stack([rng.uniform(-0.3, 0.3, 50), rng.uniform(-0.2, 0.2, 50), rng.uniform(0.8, 3.0, 50)])
    W = rect.rect_size[0]
    for i, c in enumerate(centres):
        Xi = X - c * 1e-3
        raw, _ = cv2.projectPoints(Xi, np.zeros(3), np.zeros(3), K, dist)
        got = rectify_points(rect, i, raw.reshape(-1, 2))
        Xr = Xi @ rect.R_rect_array.T
        x, y = Xr[:, 0] / Xr[:, 2], Xr[:, 1] / Xr[:, 2]
        Kr = rect.K_rect_array
        xs = -x if rect.mirrored else x  # the mirrored image's x axis points the other way
        stored = np.column_stack([Kr[0, 0] * xs + Kr[0, 2], Kr[1, 1] * y + Kr[1, 2]])
        assert np.abs(got - stored).max() < 1e-6, (i, np.abs(got - stored).max())
        Xt = Xi @ R1.T
        u = P1[0, 0] * Xt[:, 0] / Xt[:, 2] + P1[0, 2]
        v = P1[1, 1] * Xt[:, 1] / Xt[:, 2] + P1[1, 2]
        truth = np.column_stack([W - 1 - u if rect.mirrored else u, v])
        assert np.abs(got - truth).max() < 1e-6, (i, np.abs(got - truth).max())


TS = 20.0


def test_a_move_that_ends_idle_short_of_its_target_with_no_flag_raises():
    """The simulator's ``short`` fault stops a move 50 microsteps short, IDLE, no flag: the driver
    must notice from the position alone (its tolerance is 1 microstep)."""
    with ZaberSimulator(time_scale=TS, homed=True) as sim:
        url = sim.start_pty()
        with ZaberStage(url, ZaberConfig(link=LinkConfig(reply_timeout_s=2.0)), time_scale=TS) as stage:
            sim.inject("short")
            with pytest.raises(StageFault) as exc:
                stage.move_to(50.0)
            assert exc.value.flag == "" and "not at the target" in str(exc.value) and "\n" not in str(exc.value)
            assert not sim.is_moving()
            stage.move_to(3.0)  # the next move works
            assert abs(stage.position_mm() - 3.0) < 1e-3
    assert FaultConfig(armed=("short",)).armed == ("short",)


def test_occlusion_mask_default_threshold_is_one_pixel():
    import inspect

    from mbrig.train.warp import occlusion_mask

    assert inspect.signature(occlusion_mask).parameters["threshold_px"].default == 1.0
    width = 64
    d_l = torch.full((1, 1, 8, width), 4.0 / width)
    for diff_px, masked in ((0.6, 0.0), (1.4, 1.0), (1.9, 1.0)):
        d_r = d_l + diff_px / width
        m = occlusion_mask(d_l, d_r, width)
        assert float(m[..., 16:48].mean()) == masked, diff_px


def test_eval_metrics_against_values_computed_by_hand(tmp_path):
    """One scene whose depth.png is 0.15 m on the left half and 0.30 m on the right (row 0 invalid),
    a model that predicts 0.18 m everywhere: the seven numbers, worked out on paper."""
    from mbrig.train.evaluate import EvalConfig, evaluate_models, select_scenes
    from mbrig.train.metrics import DepthRange
    from mbrig.train.virtual_sets import write_layered_set
    from test_eval_end_to_end import H, W, _constant

    session = write_layered_set(tmp_path / "s", 1, size=(W, H), seed=3)
    (scene,) = select_scenes([session], split="all")
    gt = np.zeros((H, W), np.uint16)
    gt[1:, : W // 2] = 150
    gt[1:, W // 2:] = 300
    cv2.imwrite(str(scene.depth), gt)
    # z = f * B / (d * W) with write_layered_set's f = 0.9 W and the wide baseline 10 mm: 0.9 * 0.010 / 0.05 = 0.18 m
    (row,) = evaluate_models([_constant(0.05, "multi", "wide", "m")], [scene],
                             EvalConfig(ranges=(DepthRange(0.1, 2.0),), figure_scenes=0)).rows
    # halves: |g - p| / g = 0.03 / 0.15 = 0.2 and 0.12 / 0.30 = 0.4
    want = {
        "abs_rel": 0.3,
        "sq_rel": (0.0009 / 0.15 + 0.0144 / 0.30) / 2,  # 0.027
        "rmse": math.sqrt((0.0009 + 0.0144) / 2),  # 0.087464
        "rmse_log": math.sqrt((math.log(1.2) ** 2 + math.log(0.30 / 0.18) ** 2) / 2),  # 0.383526
        "a1": 0.5,  # ratios 1.2 and 1.667: only 1.2 < 1.25
        "a2": 0.5,  # 1.667 > 1.5625
        "a3": 1.0,  # 1.667 < 1.953
    }
    assert row.n_images == 1
    for k, v in want.items():
        assert row.metrics[k] == pytest.approx(v, rel=1e-5, abs=1e-9), k
