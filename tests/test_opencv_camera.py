"""The OpenCV webcam driver: the real cv2.VideoCapture read path on video files and image
sequences, and the control sequence against an emulated UVC LifeCam (no webcam exists here)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from mbrig.capture.camera import CameraSettings, grab_average
from mbrig.capture.errors import CameraError
from mbrig.capture.opencv_camera import (
    LIFECAM_EXPOSURES,
    OpenCVCamera,
    default_fourcc,
    fourcc_to_str,
    parse_source,
    snap_exposure,
)


def _frames(n: int, h: int = 48, w: int = 64) -> list[np.ndarray]:
    rng = np.random.default_rng(1)
    base = cv2.GaussianBlur(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), (0, 0), 3)
    base = cv2.normalize(base, None, 0, 255, cv2.NORM_MINMAX)
    return [np.roll(base, 3 * i, axis=1) for i in range(n)]


@pytest.fixture()
def sequence(tmp_path):
    frames = _frames(5)
    for i, f in enumerate(frames):
        assert cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), f)
    return str(tmp_path / "f%03d.png"), frames


@pytest.fixture()
def video(tmp_path):
    path = tmp_path / "clip.avi"
    frames = _frames(6)
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (64, 48))
    assert w.isOpened()
    for f in frames:
        w.write(f)
    w.release()
    return str(path), frames


def test_snap_exposure_to_lifecam_values():
    assert snap_exposure(156) == 156
    assert snap_exposure(150) == 156
    assert snap_exposure(100) == 78
    assert snap_exposure(1) == 5
    assert snap_exposure(99999) == 20000
    assert snap_exposure(123.0, ()) == 123.0
    assert all(snap_exposure(v) == v for v in LIFECAM_EXPOSURES)


def test_fourcc_and_source_helpers():
    assert fourcc_to_str(cv2.VideoWriter_fourcc(*"MJPG")) == "MJPG"
    assert fourcc_to_str(0) == ""
    assert parse_source(0) == ("device", 0)
    assert parse_source("2") == ("device", 2)
    assert parse_source("/dev/video1") == ("device", "/dev/video1")
    assert parse_source("a/%04d.png") == ("sequence", "a/%04d.png")
    assert parse_source("x.avi") == ("file", "x.avi")
    assert default_fourcc(1280, 720) == "MJPG" and default_fourcc(640, 480) == "YUYV"


def test_image_sequence_frames_exact(sequence):
    pattern, frames = sequence
    with OpenCVCamera(pattern) as cam:
        rec = cam.configure(CameraSettings(width=64, height=48))
        assert rec["warnings"] == []
        assert rec["readback"]["width"] == 64 and rec["readback"]["height"] == 48
        assert cam.buffer_size == 0
        assert np.array_equal(cam.grab(), frames[0])
        cam.flush(2)
        assert np.array_equal(cam.grab(), frames[3])


def test_video_file_average_and_end_of_file(video):
    path, frames = video
    with OpenCVCamera(path) as cam:
        cam.configure(CameraSettings(width=64, height=48))
        avg = grab_average(cam, 3)
        want = np.rint(np.mean([f.astype(np.float32) for f in frames[:3]], axis=0))
        # MJPG is lossy: the average is close to the average of the originals, not equal.
        assert avg.shape == (48, 64, 3) and avg.dtype == np.uint8
        assert np.abs(avg.astype(np.float32) - want).mean() < 4
        assert np.abs(avg.astype(np.float32) - frames[5]).mean() > 8  # and not some other frame
        cam.flush(3)
        with pytest.raises(CameraError, match="delivered no frame"):
            cam.grab()


def test_loop_restarts_a_file(sequence):
    pattern, frames = sequence
    with OpenCVCamera(pattern, loop=True) as cam:
        cam.flush(5)
        assert np.array_equal(cam.grab(), frames[0])


def test_strict_size_mismatch_raises_and_lenient_warns(sequence):
    pattern, _ = sequence
    with OpenCVCamera(pattern) as cam:
        rec = cam.configure(CameraSettings(width=1280, height=720))
        assert any("64x48" in w for w in rec["warnings"])
    with OpenCVCamera(pattern, strict=True) as cam, pytest.raises(CameraError, match="strict"):
        cam.configure(CameraSettings(width=1280, height=720))


def test_missing_sources_raise_clear_errors(tmp_path):
    with pytest.raises(CameraError, match="no such video file"):
        OpenCVCamera(str(tmp_path / "nope.avi"))
    cam = OpenCVCamera(str(tmp_path / "none%03d.png"))
    with pytest.raises(CameraError, match="cannot be opened"):
        cam.open()
    with pytest.raises(CameraError, match="unknown camera backend"):
        OpenCVCamera(0, backend="vfw")
    with pytest.raises(CameraError, match="not open"):
        OpenCVCamera(str(tmp_path / "x%d.png")).grab()


def test_bad_settings_rejected_before_io(sequence):
    pattern, _ = sequence
    with OpenCVCamera(pattern) as cam:
        with pytest.raises(CameraError, match="fourcc"):
            cam.configure(CameraSettings(fourcc="MJPEG"))
        with pytest.raises(CameraError, match="exposure"):
            cam.configure(CameraSettings(exposure=-1))


class EmulatedLifeCam:
    """A UVC LifeCam as the V4L2 backend presents it (what cannot exist here: the webcam).

    It behaves as the real one does: a mode list per pixel format (YUYV only up to 640x480,
    so the size must follow the FOURCC), exposure rounded to the values it honours, white
    balance temperature and focus ignored while their automatic modes are on, buffer of 4.
    It records every set() so the order can be checked. ``frames=0`` delivers nothing.
    """

    MODES = {"YUYV": [(640, 480), (320, 240)], "MJPG": [(1280, 720), (640, 480), (320, 240)]}

    def __init__(self, source, api, frames: int = 100, ignores: tuple[str, ...] = ()):
        self.source, self.api = source, api
        self.calls: list[tuple[int, float]] = []
        self.fourcc, self.w, self.h = "YUYV", 640, 480
        self.props = {
            cv2.CAP_PROP_FPS: 30.0,
            cv2.CAP_PROP_BUFFERSIZE: 4.0,
            cv2.CAP_PROP_AUTO_EXPOSURE: 3.0,
            cv2.CAP_PROP_EXPOSURE: 156.0,
            cv2.CAP_PROP_GAIN: 0.0,
            cv2.CAP_PROP_AUTO_WB: 1.0,
            cv2.CAP_PROP_WB_TEMPERATURE: 4000.0,
            cv2.CAP_PROP_AUTOFOCUS: 1.0,
            cv2.CAP_PROP_FOCUS: 0.0,
        }
        self.frames_left = frames
        self.ignores = ignores
        self.released = False

    def isOpened(self):
        return True

    def getBackendName(self):
        return "V4L2"

    def set(self, prop, value):
        self.calls.append((prop, value))
        if prop == cv2.CAP_PROP_FOURCC:
            self.fourcc = fourcc_to_str(value)
            if (self.w, self.h) not in self.MODES[self.fourcc]:
                self.w, self.h = self.MODES[self.fourcc][0]
            return True
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            w = int(value) if prop == cv2.CAP_PROP_FRAME_WIDTH else self.w
            h = int(value) if prop == cv2.CAP_PROP_FRAME_HEIGHT else self.h
            fits = [m for m in self.MODES[self.fourcc] if m[0] >= w and m[1] >= h]
            self.w, self.h = min(fits) if fits else self.MODES[self.fourcc][0]
            return True
        if prop in self.ignores:
            return True
        if prop == cv2.CAP_PROP_EXPOSURE:
            value = snap_exposure(value)
        if prop == cv2.CAP_PROP_WB_TEMPERATURE and self.props[cv2.CAP_PROP_AUTO_WB]:
            return False
        if prop == cv2.CAP_PROP_FOCUS and self.props[cv2.CAP_PROP_AUTOFOCUS]:
            return False
        self.props[prop] = float(value)
        return True

    def get(self, prop):
        if prop == cv2.CAP_PROP_FOURCC:
            return float(cv2.VideoWriter_fourcc(*self.fourcc))
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(self.w)
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(self.h)
        return self.props.get(prop, -1.0)

    def read(self):
        if self.frames_left <= 0:
            return False, None
        self.frames_left -= 1
        return True, np.zeros((self.h, self.w, 3), np.uint8)

    def grab(self):
        return self.read()[0]

    def release(self):
        self.released = True


def _lifecam(**kw):
    made = []

    def factory(source, api):
        made.append(EmulatedLifeCam(source, api, **kw))
        return made[-1]

    return factory, made


def test_lifecam_locks_and_reads_back_in_uvc_order():
    factory, made = _lifecam()
    cam = OpenCVCamera(0, capture_factory=factory, control_ranges=lambda: {"exposure": (5.0, 20000.0)})  # as v4l2-ctl says
    with cam:
        rec = cam.configure(CameraSettings(width=1280, height=720, fourcc="MJPG", exposure=150, white_balance_k=4500, focus=0))
        dev = made[0]
        assert dev.api == cv2.CAP_V4L2
        props = [p for p, _ in dev.calls]
        assert props.index(cv2.CAP_PROP_FOURCC) < props.index(cv2.CAP_PROP_FRAME_WIDTH)
        assert props.index(cv2.CAP_PROP_AUTO_EXPOSURE) < props.index(cv2.CAP_PROP_EXPOSURE)
        assert props.index(cv2.CAP_PROP_AUTO_WB) < props.index(cv2.CAP_PROP_WB_TEMPERATURE)
        assert props.index(cv2.CAP_PROP_AUTOFOCUS) < props.index(cv2.CAP_PROP_FOCUS)
        assert rec["warnings"] == [], rec["warnings"]
        assert any("snapped to 156" in n for n in rec["notes"])
        rb = rec["readback"]
        assert (rb["width"], rb["height"], rb["fourcc"]) == (1280, 720, "MJPG")
        assert rb["auto_exposure"] == 1 and rb["exposure"] == 156
        assert rb["auto_wb"] == 0 and rb["white_balance_k"] == 4500
        assert rb["autofocus"] == 0
        assert cam.buffer_size == 1  # CameraSettings asks for one buffer and the driver took it
        assert cam.grab().shape == (720, 1280, 3)
    assert made[0].released


def test_size_before_fourcc_would_fail_on_yuyv():
    """The emulation is faithful: 1280x720 is refused in YUYV, so the order matters."""
    factory, made = _lifecam()
    with OpenCVCamera(0, capture_factory=factory) as cam:
        rec = cam.configure(CameraSettings(width=1280, height=720, fourcc="YUYV"))
        assert any(w.startswith("width asked 1280") for w in rec["warnings"])


def test_setting_that_does_not_take_warns_or_raises_in_strict():
    factory, _ = _lifecam(ignores=(cv2.CAP_PROP_AUTO_WB,))
    with OpenCVCamera(0, capture_factory=factory) as cam:
        rec = cam.configure(CameraSettings(width=640, height=480, fourcc="YUYV"))
        assert any("auto_wb" in w for w in rec["warnings"])
        assert any("white_balance_k" in w for w in rec["warnings"])
    factory, _ = _lifecam(ignores=(cv2.CAP_PROP_AUTO_WB,))
    with OpenCVCamera(0, capture_factory=factory, strict=True) as cam, pytest.raises(CameraError, match="auto_wb"):
        cam.configure(CameraSettings(width=640, height=480, fourcc="YUYV"))


def test_camera_that_delivers_no_frames_raises_clear_error():
    factory, _ = _lifecam(frames=0)
    with OpenCVCamera(0, capture_factory=factory, read_retries=2) as cam:
        cam.configure(CameraSettings(width=640, height=480, fourcc="YUYV"))
        with pytest.raises(CameraError, match=r"camera 0: delivered no frame \(2 reads failed\)"):
            cam.flush(cam.buffer_size + 2)


class EmulatedMsmfCam(EmulatedLifeCam):
    """The same camera through Media Foundation: auto exposure 0/1, exposure in log2 seconds."""

    def getBackendName(self):
        return "MSMF"

    def set(self, prop, value):
        if prop == cv2.CAP_PROP_EXPOSURE:
            self.calls.append((prop, value))
            self.props[prop] = float(round(value))
            return True
        return super().set(prop, value)


def test_controls_are_backend_aware_on_msmf():
    made = []

    def factory(source, api):
        made.append(EmulatedMsmfCam(source, api))
        return made[-1]

    with OpenCVCamera(0, capture_factory=factory) as cam:
        rec = cam.configure(CameraSettings(width=640, height=480, fourcc="YUYV", exposure=156))
    calls = dict(made[0].calls)
    assert calls[cv2.CAP_PROP_AUTO_EXPOSURE] == 0  # manual on MSMF (any non-zero value is auto there)
    assert calls[cv2.CAP_PROP_EXPOSURE] == -6  # 15.6 ms = 2^-6 s
    assert rec["backend"] == "MSMF" and any("log2 seconds" in n for n in rec["notes"]), rec["notes"]
    assert rec["warnings"] == [], rec["warnings"]


def test_lifecam_ladder_only_where_the_range_matches():
    factory, made = _lifecam()
    with OpenCVCamera(0, capture_factory=factory, control_ranges=lambda: {"exposure": (3.0, 2047.0)}) as cam:
        rec = cam.configure(CameraSettings(width=640, height=480, fourcc="YUYV", exposure=150))
    assert dict(made[0].calls)[cv2.CAP_PROP_EXPOSURE] == 150  # not snapped to a ladder this camera lacks
    assert any("3..2047" in n and "no ladder" in n for n in rec["notes"]), rec["notes"]


def test_unknown_backend_refuses_a_manual_exposure_in_one_line():
    class OtherCam(EmulatedLifeCam):
        def getBackendName(self):
            return "AVFOUNDATION"

    with OpenCVCamera(0, capture_factory=lambda s, a: OtherCam(s, a)) as cam:
        with pytest.raises(CameraError, match="AVFOUNDATION.*mbrig does not know"):
            cam.configure(CameraSettings(width=640, height=480, fourcc="YUYV", exposure=150))


def test_v4l2_ctl_ranges_parse():
    from mbrig.capture.camera_backends import parse_v4l2_ctrls

    text = ("                 exposure_absolute 0x009a0902 (int)    : min=5 max=20000 step=1 default=156 value=156\n"
            "         white_balance_temperature 0x0098091a (int)    : min=2800 max=10000 step=1 default=4500\n")
    assert parse_v4l2_ctrls(text) == {"exposure": (5.0, 20000.0), "white_balance_k": (2800.0, 10000.0)}
