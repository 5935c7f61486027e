"""No bias in the stage scale on the virtual rig: over several board poses the measured travel per
commanded mm averages to 1 within its uncertainty, and the reported sigmas are not too small.

Both demos once measured 0.5 % high; that was one board pose (the same in both, seed 0) seen
with few corners, i.e. noise (docs/calibration.md, "Stage scale on the virtual rig"). A real bias
of that size (a renderer/board scale or microstep mismatch) would fail here: the mean of these
four poses has a sigma of about 0.04 %.
"""

from __future__ import annotations

import numpy as np
import pytest

from mbrig.calibrate.detect import Detection, detect_board
from mbrig.calibrate.stage_axis import StageView, calibrate_stage_views
from mbrig.formats.board import DEFAULT_BOARD

presets = pytest.importorskip("mbrig.sim.scene.presets")
render = pytest.importorskip("mbrig.sim.scene.render")


@pytest.mark.timeout(120)
def test_stage_scale_has_no_bias_over_board_poses():
    scales, sigmas = [], []
    for seed in (600, 601, 602, 603):
        scene = presets.make_scene("charuco", seed=seed, board=DEFAULT_BOARD, width=960, height=540)
        views, dets = [], []
        for p in (0.0, 5.0, 10.0):
            img = render.render(scene, p, rng=np.random.default_rng(seed)).image
            det = detect_board(np.ascontiguousarray(img[:, :, ::-1]), DEFAULT_BOARD, source=f"{seed}@{p}")
            assert isinstance(det, Detection), det.reason
            views.append(StageView(0, det.source, p, p))
            dets.append(det)
        res = calibrate_stage_views(views, dets, scene.camera.K, scene.camera.dist)
        scales.append(res.scale - 1.0)
        sigmas.append(res.scale_sigma)
    s, sig = np.array(scales), np.array(sigmas)
    w = 1.0 / sig**2
    mean, mean_sigma = float(np.sum(w * s) / w.sum()), float(1.0 / np.sqrt(w.sum()))
    assert abs(mean) < max(4 * mean_sigma, 1e-3), (mean, mean_sigma, scales)
    assert np.mean((s / sig) ** 2) < 4.0, (scales, sigmas)  # the sigmas describe the scatter
