"""The virtual webcam riding the simulated stage: true-position renders, stale buffered frames,
motion during a move, drifting auto exposure, settings read-back."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from mbrig.capture.camera import Camera, CameraSettings, grab_average
from mbrig.capture.errors import CameraError
from mbrig.sim.scene.presets import make_scene
from mbrig.sim.scene.render import render
from mbrig.sim.scene.model import Realism
from mbrig.sim.virtual_camera import VirtualCamera
from mbrig.capture.stage import TruePositionSource

W, H = 160, 120
SCENE = make_scene("small-objects", seed=2, realism=Realism.clean(1)).with_resolution(W, H)
LOCKED = CameraSettings(width=W, height=H, fourcc="YUYV", auto_exposure=False, exposure=156.0, white_balance_k=4500, focus=0, buffer_size=2)


class Carriage:
    """A stand-in that implements TruePositionSource: a carriage moving at constant speed."""

    def __init__(self, position_mm: float = 0.0, speed_mm_s: float = 50.0) -> None:
        self._lock = threading.Lock()
        self._from = self._to = position_mm
        self._t0 = time.monotonic()
        self.speed = speed_mm_s

    def go(self, target_mm: float) -> None:
        with self._lock:
            self._from = self._pos(time.monotonic())
            self._to, self._t0 = target_mm, time.monotonic()

    def _pos(self, now: float) -> float:
        d = self._to - self._from
        travelled = min(abs(d), self.speed * (now - self._t0))
        return self._from + np.sign(d) * travelled

    def true_position_mm(self) -> float:
        with self._lock:
            return float(self._pos(time.monotonic()))

    def is_moving(self) -> bool:
        with self._lock:
            return self._pos(time.monotonic()) != self._to


def _exact(position_mm: float) -> np.ndarray:
    return render(SCENE, position_mm).image[:, :, ::-1]


def test_implements_the_camera_protocol():
    cam = VirtualCamera(SCENE, stage=Carriage())
    assert isinstance(cam, Camera) and isinstance(Carriage(), TruePositionSource)
    with pytest.raises(CameraError, match="not open"):
        cam.grab()


def test_grab_renders_the_true_position_in_bgr():
    stage = Carriage(position_mm=2.0)
    with VirtualCamera(SCENE, stage=stage, buffer_size=0) as cam:
        cam.configure(LOCKED)
        frame = cam.grab()
        assert frame.shape == (H, W, 3) and frame.dtype == np.uint8
        assert np.array_equal(frame, _exact(2.0))
        assert np.array_equal(cam.last_render.depth, render(SCENE, 2.0).depth)


def test_buffer_delivers_stale_frames_until_flushed():
    stage = Carriage(position_mm=0.0, speed_mm_s=1e6)
    with VirtualCamera(SCENE, stage=stage, buffer_size=2) as cam:
        cam.configure(LOCKED)
        cam.flush(2)
        assert np.array_equal(cam.grab(), _exact(0.0))
        stage.go(10.0)
        time.sleep(0.01)
        assert not stage.is_moving()
        # two frames exposed before the move are still in the driver
        assert np.array_equal(cam.grab(), _exact(0.0))
        assert np.array_equal(cam.grab(), _exact(0.0))
        assert np.array_equal(cam.grab(), _exact(10.0))
        stage.go(2.0)
        time.sleep(0.01)
        cam.flush(cam.buffer_size)
        assert np.array_equal(cam.grab(), _exact(2.0))


def test_grab_during_a_move_is_visibly_wrong():
    stage = Carriage(position_mm=0.0, speed_mm_s=100.0)
    with VirtualCamera(SCENE, stage=stage, buffer_size=0) as cam:
        cam.configure(LOCKED)
        stage.go(10.0)
        frame = cam.grab().astype(np.float32)
        info = cam.last_exposure
        assert info["moving"] and 0.0 <= info["start_mm"] < info["end_mm"] <= 10.0
        for where in (0.0, 10.0):
            assert np.abs(frame - _exact(where)).mean() > 1.0
        while stage.is_moving():
            time.sleep(0.01)
        assert np.array_equal(cam.grab(), _exact(10.0))


def test_unlocked_auto_exposure_drifts_locked_does_not():
    stage = Carriage(position_mm=0.0)
    with VirtualCamera(SCENE, stage=stage, buffer_size=0, seed=3) as cam:
        cam.configure(CameraSettings(width=W, height=H, fourcc="YUYV", auto_exposure=True, exposure=None, white_balance_k=4500, focus=0))
        means = [cam.grab().mean() for _ in range(6)]
        assert max(means) - min(means) > 2.0
        assert cam.read_settings()["auto_exposure"] is True
        readback = cam.configure(LOCKED)
        assert readback["auto_exposure"] is False and readback["exposure"] == 156.0
        means = [cam.grab().mean() for _ in range(4)]
        assert max(means) - min(means) == 0.0  # clean scene, locked: identical frames
        cam.configure(CameraSettings(**{**LOCKED.__dict__, "exposure": 312.0}))
        assert cam.grab().mean() > means[0] + 15


def test_auto_white_balance_and_autofocus_vary_frames():
    with VirtualCamera(SCENE, stage=Carriage(), buffer_size=0, seed=5) as cam:
        cam.configure(CameraSettings(**{**LOCKED.__dict__, "white_balance_k": None}))
        ratios = []
        for _ in range(5):
            f = cam.grab().astype(np.float64)
            ratios.append(f[:, :, 2].mean() / f[:, :, 0].mean())  # red over blue (BGR)
        assert max(ratios) - min(ratios) > 0.01
        cam.configure(CameraSettings(**{**LOCKED.__dict__, "focus": None}))
        sharp = np.abs(np.diff(_exact(0.0).astype(np.float64), axis=1)).mean()
        edges = [np.abs(np.diff(cam.grab().astype(np.float64), axis=1)).mean() for _ in range(5)]
        assert min(edges) < sharp and max(edges) - min(edges) > 0.05  # hunting: softer, and varying


def test_settings_read_back_and_warnings():
    with VirtualCamera(SCENE, stage=None, buffer_size=3) as cam:
        rb = cam.configure(CameraSettings(width=1000, height=700, fourcc="H264", buffer_size=1))
        assert (rb["width"], rb["height"]) == (960, 540) and rb["fourcc"] == "YUYV"
        assert rb["buffer_size"] == 3 and cam.buffer_size == 3
        assert len(rb["warnings"]) == 3 and any("flush(3)" in w for w in rb["warnings"])
        assert rb["autofocus"] is False and rb["focus"] == 0 and rb["white_balance_k"] == 4500
        assert cam.grab().shape == (540, 960, 3)
        # the lens at 960x540: scaled by height, centre-cropped in width
        assert rb["fx"] == pytest.approx(SCENE.camera.fx * 540 / H) and rb["fy"] == pytest.approx(SCENE.camera.fy * 540 / H)
        assert rb["cx"] == pytest.approx((SCENE.camera.cx + 0.5) * 540 / H - 0.5 - (W * 540 / H - 960) / 2)
        assert cam.scene.camera.width == 960
        with pytest.raises(CameraError, match="exposure"):
            cam.configure(CameraSettings(exposure=-1.0))
        with pytest.raises(CameraError, match="flush"):
            cam.flush(-1)


def test_mjpg_compresses_and_set_scene_swaps_scenes():
    other = make_scene("small-objects", seed=9, realism=Realism.clean(1)).with_resolution(W, H)
    with VirtualCamera(SCENE, stage=Carriage(), buffer_size=1) as cam:
        cam.configure(CameraSettings(**{**LOCKED.__dict__, "fourcc": "MJPG"}))
        cam.flush(1)
        f = cam.grab()
        assert 0 < np.abs(f.astype(np.float32) - _exact(0.0)).mean() < 4.0  # JPEG, close to exact
        cam.set_scene(other)
        cam.grab()  # the buffered frame still shows the old scene
        assert np.array_equal(cam.last_render.depth, render(SCENE, 0.0).depth)
        cam.grab()
        assert np.array_equal(cam.last_render.depth, render(other, 0.0).depth)
        avg = grab_average(cam, 3)
        assert avg.shape == (H, W, 3)


@pytest.mark.timeout(60)
def test_rides_the_zaber_simulator_through_the_real_driver():
    zaber_sim = pytest.importorskip("mbrig.sim.zaber.simulator")
    from mbrig.capture.zaber import ZaberStage

    with zaber_sim.ZaberSimulator(time_scale=20.0) as sim:
        port = sim.start_pty()
        with ZaberStage(port, time_scale=20.0) as stage, VirtualCamera(SCENE, stage=sim, buffer_size=2, time_scale=20.0) as cam:
            cam.configure(LOCKED)
            stage.home()
            stage.move_to(2.0)
            cam.flush(cam.buffer_size)
            frame = cam.grab()
            assert abs(cam.last_exposure["start_mm"] - 2.0) < 1e-3 and not cam.last_exposure["moving"]
            assert np.abs(frame.astype(np.float32) - _exact(sim.true_position_mm())).mean() == 0.0
            stage.move_to(300.0, wait=False)
            time.sleep(0.05)
            cam.flush(cam.buffer_size)
            cam.grab()
            assert cam.last_exposure["moving"]
            assert 2.0 < cam.last_exposure["start_mm"] < 300.0
            stage.stop()
