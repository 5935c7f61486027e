"""The calibration against the virtual rig's own renderer (mbrig.sim): conventions agree.

The board scenes of the ``charuco`` preset are rendered at several stage positions with the
rig's true camera, mount misalignment and noise; the stage fit must find the scene's stage
axis and travel, and a held-out board triplet must rectify to dy RMS <= 0.15 px.
"""

from __future__ import annotations

import numpy as np
import pytest

sim_presets = pytest.importorskip("mbrig.sim.scene.presets")
sim_render = pytest.importorskip("mbrig.sim.scene.render")

from mbrig.calibrate.detect import Detection, detect_board  # noqa: E402
from mbrig.calibrate.rectify import compute_rectification  # noqa: E402
from mbrig.calibrate.rectify_session import check_board_views  # noqa: E402
from mbrig.calibrate.stage_axis import StageView, calibrate_stage_views  # noqa: E402
from mbrig.formats.board import BoardSpec  # noqa: E402

BOARD = BoardSpec()
PLAN = [0.0, 2.0, 10.0]


def _detect(scene, position_mm):
    img = sim_render.render(scene, float(position_mm)).image  # RGB
    det = detect_board(np.ascontiguousarray(img[:, :, ::-1]), BOARD, source=f"{scene.meta.get('seed')}@{position_mm}")
    assert isinstance(det, Detection), det.reason
    return det


@pytest.mark.timeout(180)
def test_stage_fit_and_rectification_on_the_virtual_rig():
    views, dets = [], []
    for c, seed in enumerate((100, 101)):
        scene = sim_presets.make_scene("charuco", seed=seed, board=BOARD)
        for p in (0.0, 2.0, 6.0, 10.0):
            dets.append(_detect(scene, p))
            views.append(StageView(c, f"{seed}@{p}", p, p))
    cam = scene.camera
    res = calibrate_stage_views(views, dets, cam.K, cam.dist)
    truth = scene.stage_axis_in_camera()
    err = res.axis_cam - truth
    sig = np.sqrt(np.diag(res.v_cov)) / np.linalg.norm(res.v_m_per_mm)
    assert np.all(np.abs(err) < 4 * sig + 2e-4), (err, sig)  # the mount's 11 mrad yaw is found
    assert abs(res.scale - 1.0) < 0.01  # the simulated stage moves exactly as commanded
    base, _ = res.baselines_mm(PLAN)
    np.testing.assert_allclose(base[1:], [2.0, 10.0], rtol=0.01)
    assert res.rms_px < 0.2
    rect = compute_rectification(cam.to_rig(), res.camera_centres_mm(PLAN), res.view_rotations(PLAN))
    held_out = sim_presets.make_scene("charuco", seed=205, board=BOARD)
    stats = check_board_views(rect, [(i, _detect(held_out, p)) for i, p in enumerate(PLAN)])
    assert stats["n"] > 50 and stats["dy_rms_px"] <= 0.15, stats
