"""End to end on the virtual rig: the Zaber simulator on a real pty driven by the real driver,
the virtual camera riding it. Views are compared with static renders of the exact scene."""

from __future__ import annotations

import dataclasses
import json

import cv2
import numpy as np
import pytest

from mbrig.capture.camera import CameraSettings
from mbrig.capture.engine import CaptureEngine
from mbrig.capture.plan import CapturePlan, ViewEvent
from mbrig.capture.session_run import open_scene_session, run_scenes
from mbrig.fileio import sha256_file
from mbrig.formats.session import SessionFolder
from mbrig.sim.scene.model import CameraModel, Realism
from mbrig.sim.scene.render import render
from mbrig.sim.scene.scene_json import scene_from_dict
from mbrig.sim.virtual_rig import SimRigConfig, open_sim_rig, rebuild_sim_scene

W, H = 320, 240
CFG = SimRigConfig(width=W, height=H, time_scale=20.0, seed=11, realism=Realism.clean(supersampling=1))
SETTINGS = CameraSettings(width=W, height=H, fourcc="YUYV")  # uncompressed: frames are exact renders


def _capture(folder, plan, count, engine_cls=CaptureEngine, cfg=CFG):
    with open_sim_rig(cfg, SETTINGS) as rig:
        first = open_scene_session(folder, plan, rig=rig.info, camera=rig.camera_record, stage=rig.stage_record, resume=False)
        with engine_cls(rig.stage, rig.camera, folder, plan, depth_source=rig.depth_source, camera_meta=rig.camera_meta,
                        frame_size=rig.frame_size) as eng:
            run_scenes(eng, first, count, before_scene=rig.before_scene)
            rig.stage.wait_idle()


def _static_views(folder, scene):
    """What a perfect loop grabs: renders of the scene at each view's read-back position."""
    meta = folder.scene_meta(scene)
    sc = rebuild_sim_scene(folder.session_info, meta)
    return sc, meta, [render(sc, v["readback_mm"]) for v in meta["views"]]


def _err(path, want_rgb):
    img = cv2.imread(str(path))
    return float(np.abs(img.astype(np.float32) - want_rgb[:, :, ::-1].astype(np.float32)).mean())


@pytest.mark.timeout(60)
def test_five_scene_session_matches_static_renders(tmp_path):
    folder = SessionFolder(tmp_path / "S")
    _capture(folder, CapturePlan(settle_s=0.0), 5)
    assert folder.completed_scenes() == [0, 1, 2, 3, 4]
    info = folder.session_info
    assert info["positions_mm"] == [0.0, 2.0, 10.0]
    assert info["rig"]["kind"] == "sim" and info["rig"]["true_camera"]["width"] == W
    assert info["camera"]["readback"]["width"] == W and info["camera"]["readback"]["auto_exposure"] is False
    assert info["stage"]["identity"]["serial"] and info["software"]["mbrig"] and info["started"]
    report = folder.check()
    assert report.ok and report.problems == [] and report.files_checked == 5 * 7
    seeds = set()
    for i in folder.completed_scenes():
        sc, meta, want = _static_views(folder, i)
        seeds.add(meta["sim"]["scene_seed"])
        for v, path, depth, r in zip(meta["views"], folder.scene_views(i), folder.scene_depths(i), want):
            assert abs(v["readback_mm"] - v["commanded_mm"]) < 1e-3
            assert v["frames_flushed"] == 4 and v["frames_averaged"] == 1 and v["exposure"] == 156
            assert v["exposed_while_moving"] is False
            assert v["sha256"] == sha256_file(path)
            assert _err(path, r.image) == 0.0  # exactly the static render
            assert np.array_equal(np.load(depth), r.depth)
        # and the views differ from each other by parallax (the stage really moved)
        a, c = (cv2.imread(str(p)).astype(np.float32) for p in folder.scene_views(i)[::2])
        assert np.abs(a - c).mean() > 1.0
    assert len(seeds) == 5  # the randomiser re-arranged every scene


class NoIdleWaitEngine(CaptureEngine):
    """A loop that grabs without waiting for IDLE: what the tests must catch."""

    def _setup_move(self, ev: ViewEvent) -> None:
        self.stage.move_to(ev.position_mm, wait=False)


@pytest.mark.timeout(60)
def test_loop_without_idle_wait_is_caught(tmp_path):
    folder = SessionFolder(tmp_path / "S")
    cfg = SimRigConfig(width=W, height=H, time_scale=1.0, seed=11, realism=Realism.clean(supersampling=1))
    _capture(folder, CapturePlan(settle_s=0.0), 1, engine_cls=NoIdleWaitEngine, cfg=cfg)
    sc, meta, _ = _static_views(folder, 0)
    moved = [v for v in meta["views"] if v["view"] > 0]
    assert any(v["exposed_while_moving"] for v in moved)
    for v, path in zip(meta["views"], folder.scene_views(0)):
        if v["view"] == 0:
            continue
        target = render(sc, v["commanded_mm"]).image
        assert _err(path, target) > 0.5, f"view {v['view']} grabbed mid-move looks like the static render"


@pytest.mark.timeout(60)
def test_loop_without_flush_is_caught(tmp_path):
    folder = SessionFolder(tmp_path / "S")
    _capture(folder, CapturePlan(settle_s=0.0, flush_frames=0), 1)
    sc, meta, want = _static_views(folder, 0)
    paths = folder.scene_views(0)
    for k in (1, 2):
        assert meta["views"][k]["frames_flushed"] == 0
        assert _err(paths[k], want[k].image) > 0.5, f"unflushed view {k} looks like the static render"
    # They are stale frames the driver buffered from 0 mm: view 1 was exposed before the
    # scene was even arranged (the session's first scene), view 2 while view 0 was grabbed.
    rig = folder.session_info["rig"]
    before = dataclasses.replace(scene_from_dict(rig["scene0"]), camera=CameraModel(**rig["true_camera"]))
    assert _err(paths[1], render(before, 0.0).image) == 0.0
    assert _err(paths[2], render(sc, 0.0).image) == 0.0


@pytest.mark.timeout(60)
def test_stage_positions_and_serpentine_on_the_virtual_rig(tmp_path):
    folder = SessionFolder(tmp_path / "S")
    _capture(folder, CapturePlan(settle_s=0.0, serpentine=True, positions_mm=(0.0, 5.0)), 2)
    for i in range(2):
        sc, meta, want = _static_views(folder, i)
        assert meta["order"] == ([0, 1] if i == 0 else [1, 0])
        for path, r in zip(folder.scene_views(i), want):
            assert _err(path, r.image) == 0.0
    lines = [json.loads(x) for x in folder.journal_path.read_text().splitlines()]
    assert [x["id"] for x in lines] == [0, 1]


@pytest.mark.timeout(30)
def test_a_frame_exposed_during_a_move_blurs_over_simulated_time():
    """On a time-scaled rig the carriage moves time_scale x faster, so an exposure of 125 ms
    (simulated) must last 125 ms / time_scale of real time: the blur spans what the carriage
    travels in 125 ms at cruise (50 mm/s: 6.25 mm), not time_scale x that."""
    import time

    cfg = dataclasses.replace(CFG, time_scale=5.0)
    settings = dataclasses.replace(SETTINGS, exposure=1250.0)  # 125 ms
    with open_sim_rig(cfg, settings) as rig:
        rig.stage.move_to(300.0, wait=False)  # 6 s of simulated motion; cruise after 1/6 s
        try:
            time.sleep(0.3 / cfg.time_scale)
            rig.camera.flush(rig.camera.buffer_size)  # the frames buffered before the move
            rig.camera.grab()
            exp = rig.camera.last_exposure
            assert exp["moving"]
            travel_mm = exp["end_mm"] - exp["start_mm"]
            assert 5.5 < travel_mm < 15.0, travel_mm  # 31 mm if the exposure ran in real seconds
        finally:
            rig.stage.stop()


@pytest.mark.timeout(60)
def test_a_calibration_capture_with_its_own_board_is_rebuilt_with_that_board():
    from mbrig.formats.board import BoardSpec
    from mbrig.sim.scene.presets import BOARD_OBJECT_NAME

    board = BoardSpec(squares_x=7, squares_y=5, square_mm=30.0, marker_mm=22.0, dictionary="DICT_4X4_50")
    cfg = SimRigConfig(width=640, height=480, time_scale=20.0, seed=3, board=board, realism=Realism.clean(supersampling=1))
    with open_sim_rig(cfg, CameraSettings(width=640, height=480, fourcc="YUYV")) as rig:
        meta = rig.before_calib(0)
        seen = rig.camera.scene
        rebuilt = rebuild_sim_scene({"rig": rig.info}, meta)
    assert meta["sim"]["placed_for"] == "frame" and meta["sim"]["board"]["squares_x"] == 7

    def board_obj(scene):
        return next(o for o in scene.objects if o.name == BOARD_OBJECT_NAME)

    assert board_obj(rebuilt).texture.board == board  # the session's board, not the preset's default
    assert board_obj(rebuilt).center_m == board_obj(seen).center_m  # placed where the capture saw it
    assert rebuilt.camera == CameraModel(**rig.info["true_camera"])
