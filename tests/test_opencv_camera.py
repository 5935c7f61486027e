"""The OpenCV webcam driver: the real cv2.VideoCapture read path on video files and image
sequences, and the control sequence against an emulated UVC LifeCam (no webcam exists here)."""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from mbrig.capture.camera import CameraSettings, grab_average
from mbrig.capture.errors import CameraError
from mbrig.capture.plan import CapturePlan
from mbrig.capture.session_run import open_scene_session
from mbrig.formats.session import SessionFolder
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
    A frame size is applied only once both width and height have been set, as OpenCV's V4L2
    backend does (cap_v4l.cpp, icvSetFrameSize: "two subsequent calls setting WIDTH and HEIGHT
    will change the video size"); until then the old size reads back.
    It records every set() so the order can be checked. ``frames=0`` delivers nothing.
    """

    MODES = {"YUYV": [(640, 480), (320, 240)], "MJPG": [(1280, 720), (640, 480), (320, 240)]}

    def __init__(self, source, api, frames: int = 100, ignores: tuple[str, ...] = ()):
        self.source, self.api = source, api
        self.calls: list[tuple[int, float]] = []
        self.fourcc, self.w, self.h = "YUYV", 640, 480
        self.width_set = self.height_set = 0  # V4L2: a size set on one side only, waiting for the other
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
            if prop == cv2.CAP_PROP_FRAME_WIDTH:
                self.width_set = int(value)
            else:
                self.height_set = int(value)
            if self.width_set <= 0 or self.height_set <= 0:
                return True  # nothing changes until the other side is set
            w, h, self.width_set, self.height_set = self.width_set, self.height_set, 0, 0
            self.w, self.h = self._mode(self.fourcc, w, h)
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

    def _mode(self, fourcc, w, h):
        """The mode a driver picks for w x h in ``fourcc``: the smallest that holds it, else its first."""
        fits = [m for m in self.MODES[fourcc] if m[0] >= w and m[1] >= h]
        return min(fits) if fits else self.MODES[fourcc][0]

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
    """The same camera through Media Foundation, as OpenCV's cap_msmf.cpp presents it: FOURCC
    picks the output conversion (BGR3, RGB3, GREY, YUYV; anything else is refused), each size
    side applies at once, CAP_PROP_AUTO_EXPOSURE writes its value as the exposure, the exposure,
    focus and temperature read back the control's default, AUTO_WB and WB_TEMPERATURE do not
    exist, CAP_PROP_BUFFERSIZE is unsupported and reads 1 (the audio base index)."""

    OUTPUTS = ("BGR3", "RGB3", "GREY", "YUYV")
    DEFAULTS = {cv2.CAP_PROP_EXPOSURE: -5.0, cv2.CAP_PROP_FOCUS: 10.0, cv2.CAP_PROP_TEMPERATURE: 5000.0}

    def getBackendName(self):
        return "MSMF"

    def set(self, prop, value):
        self.calls.append((prop, value))
        if prop == cv2.CAP_PROP_FOURCC:
            return fourcc_to_str(value) in self.OUTPUTS
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT):
            w = int(value) if prop == cv2.CAP_PROP_FRAME_WIDTH else self.w
            h = int(value) if prop == cv2.CAP_PROP_FRAME_HEIGHT else self.h
            self.fourcc = "MJPG" if (w, h) not in self.MODES["YUYV"] else self.fourcc
            self.w, self.h = self._mode(self.fourcc, w, h)
            return True
        if prop == cv2.CAP_PROP_AUTO_EXPOSURE:  # writeComplexProperty(CameraControl_Exposure, value, flag)
            self.props[cv2.CAP_PROP_EXPOSURE] = float(value)
            self.props[prop] = float(value != 0)
            return True
        if prop in (cv2.CAP_PROP_EXPOSURE, cv2.CAP_PROP_FOCUS, cv2.CAP_PROP_TEMPERATURE):
            self.props[prop] = float(round(value))  # manual flag: the automatic mode goes off
            return True
        if prop in (cv2.CAP_PROP_AUTO_WB, cv2.CAP_PROP_WB_TEMPERATURE, cv2.CAP_PROP_BUFFERSIZE):
            return False
        return super().set(prop, value)

    def get(self, prop):
        if prop in self.DEFAULTS:
            return self.DEFAULTS[prop]
        if prop == cv2.CAP_PROP_BUFFERSIZE:
            return 1.0
        if prop in (cv2.CAP_PROP_AUTO_WB, cv2.CAP_PROP_WB_TEMPERATURE):
            return -1.0
        return super().get(prop)


def test_controls_are_backend_aware_on_msmf():
    made = []

    def factory(source, api):
        made.append(EmulatedMsmfCam(source, api))
        return made[-1]

    with OpenCVCamera(0, capture_factory=factory) as cam:
        rec = cam.configure(CameraSettings(width=1280, height=720, fourcc="MJPG", exposure=156, white_balance_k=4500,
                                           focus=0))
        assert cam.buffer_size == 3  # the source reader's queue, not the 1 CAP_PROP_BUFFERSIZE reads by accident
    calls = dict(made[0].calls)
    assert cv2.CAP_PROP_FOURCC not in calls  # MJPG is not an output conversion: not asked
    assert cv2.CAP_PROP_AUTO_EXPOSURE not in calls  # it would write 0 as the exposure: 2^0 = 1 s
    assert calls[cv2.CAP_PROP_EXPOSURE] == -6  # 15.6 ms = 2^-6 s, sent with the manual flag
    assert made[0].props[cv2.CAP_PROP_EXPOSURE] == -6
    assert calls[cv2.CAP_PROP_TEMPERATURE] == 4500  # white balance locked with MSMF's own control
    assert rec["backend"] == "MSMF" and any("log2 seconds" in n for n in rec["notes"]), rec["notes"]
    assert any("fourcc MJPG not asked" in n for n in rec["notes"]), rec["notes"]
    assert rec["warnings"] == [], rec["warnings"]  # the default read-backs are not taken for what was set
    assert {"exposure", "focus", "white_balance_k", "autofocus"} <= set(rec["unverified"]), rec["unverified"]
    assert (rec["readback"]["width"], rec["readback"]["height"]) == (1280, 720)
    assert rec["buffer"]["frames_held"] == 3 and rec["buffer"]["reported_by"] == "mbrig table"


class EmulatedDshowCam(EmulatedLifeCam):
    """The camera through DirectShow, as cap_dshow.cpp presents it: width and height wait for
    each other, then the device is set up again with the pending FOURCC (none: the first format
    that has the size, here YUYV: this LifeCam has YUYV 1280x720 at a low rate), FOURCC alone
    re-runs the setup at the current size; AUTO_EXPOSURE and BUFFERSIZE read -1, AUTOFOCUS and
    AUTO_WB read the control's flags (1 auto, 2 manual), white balance is WHITE_BALANCE_BLUE_U in
    kelvin, WB_TEMPERATURE does not exist. Frames come at ``fps`` from a clock; ``grab()`` only
    says the device is there, ``read()`` gives the latest frame (its index in every pixel)."""

    MODES = {"YUYV": [(1280, 720), (640, 480), (320, 240)], "MJPG": [(1280, 720), (640, 480), (320, 240)]}

    def __init__(self, source, api, fps: float = 500.0, **kw):
        super().__init__(source, api, **kw)
        self.pending = {"w": -1, "h": -1, "fourcc": -1}
        self.props[cv2.CAP_PROP_FPS] = fps
        self.wb_flags, self.af_flags = 1, 1
        self.t0 = time.monotonic()

    def getBackendName(self):
        return "DSHOW"

    def frame_index(self) -> int:
        return int((time.monotonic() - self.t0) * self.props[cv2.CAP_PROP_FPS])

    def _setup(self):
        fourcc = fourcc_to_str(self.pending["fourcc"]) if self.pending["fourcc"] != -1 else None
        w, h = self.pending["w"], self.pending["h"]
        if fourcc is None:
            fourcc = next((f for f in ("YUYV", "MJPG") if (w, h) in self.MODES[f]), "YUYV")
        self.fourcc, (self.w, self.h) = fourcc, self._mode(fourcc, w, h)
        self.pending = {"w": -1, "h": -1, "fourcc": -1}

    def set(self, prop, value):
        self.calls.append((prop, value))
        if prop in (cv2.CAP_PROP_FRAME_WIDTH, cv2.CAP_PROP_FRAME_HEIGHT, cv2.CAP_PROP_FOURCC):
            if prop == cv2.CAP_PROP_FOURCC:
                self.pending.update(fourcc=int(value), w=self.w, h=self.h)
            else:
                self.pending["w" if prop == cv2.CAP_PROP_FRAME_WIDTH else "h"] = int(value)
            if self.pending["w"] > 0 and self.pending["h"] > 0:
                self._setup()
            return True
        if prop == cv2.CAP_PROP_AUTO_WB:
            self.wb_flags = 1 if round(value) == 1 else 2
            return True
        if prop == cv2.CAP_PROP_WHITE_BALANCE_BLUE_U:
            self.wb_flags, self.props[prop] = 2, float(value)
            return True
        if prop == cv2.CAP_PROP_AUTOFOCUS:
            self.af_flags = 1 if round(value) == 1 else 2
            return True
        if prop in (cv2.CAP_PROP_FOCUS, cv2.CAP_PROP_EXPOSURE):  # IAMCameraControl values (exposure: log2 s)
            self.props[prop] = float(round(value))
            return True
        if prop in (cv2.CAP_PROP_WB_TEMPERATURE, cv2.CAP_PROP_BUFFERSIZE):
            return False
        return super().set(prop, value)

    def get(self, prop):
        if prop in (cv2.CAP_PROP_AUTO_EXPOSURE, cv2.CAP_PROP_BUFFERSIZE, cv2.CAP_PROP_WB_TEMPERATURE):
            return -1.0
        if prop == cv2.CAP_PROP_AUTO_WB:
            return 1.0 if self.wb_flags == 1 else 0.0
        if prop == cv2.CAP_PROP_AUTOFOCUS:
            return float(self.af_flags)
        if prop == cv2.CAP_PROP_WHITE_BALANCE_BLUE_U:
            return self.props.get(prop, 6500.0)
        return super().get(prop)

    def read(self):
        return True, np.full((self.h, self.w, 3), self.frame_index() % 256, np.uint8)

    def grab(self):
        return True  # does not take a frame


def _dshow(**kw):
    made = []

    def factory(source, api):
        made.append(EmulatedDshowCam(source, api, **kw))
        return made[-1]

    return factory, made


def test_dshow_sets_fourcc_after_the_size_and_compares_the_final_fourcc():
    # the emulation is faithful: FOURCC first, then the size, loses MJPG (OpenCV issues 5847, 9084)
    dev = EmulatedDshowCam(0, cv2.CAP_DSHOW)
    for prop, value in ((cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG")), (cv2.CAP_PROP_FRAME_WIDTH, 1280),
                        (cv2.CAP_PROP_FRAME_HEIGHT, 720)):
        dev.set(prop, value)
    assert fourcc_to_str(dev.get(cv2.CAP_PROP_FOURCC)) == "YUYV"
    factory, made = _dshow()
    with OpenCVCamera(0, capture_factory=factory) as cam:
        rec = cam.configure(CameraSettings(width=1280, height=720, fourcc="MJPG", exposure=156, white_balance_k=4500,
                                           focus=0))
    props = [p for p, _ in made[0].calls]
    assert props.index(cv2.CAP_PROP_FRAME_HEIGHT) < props.index(cv2.CAP_PROP_FOURCC)
    rb = rec["readback"]
    assert (rb["width"], rb["height"], rb["fourcc"]) == (1280, 720, "MJPG")
    assert rec["warnings"] == [], rec["warnings"]  # AUTO_EXPOSURE's -1 is no false warning now
    assert rec["unverified"] == ["auto_exposure", "buffer_size"], rec["unverified"]
    assert dict(made[0].calls)[cv2.CAP_PROP_WHITE_BALANCE_BLUE_U] == 4500 and rb["white_balance_k"] == 4500
    assert rb["auto_wb"] == 0 and rb["autofocus"] == 0  # the manual flag (2) reads as off
    assert rec["buffer"] == {"frames_held": 1, "reported_by": "mbrig table", "grab_consumes": False, "flush": "time",
                             "source": rec["buffer"]["source"]}


def test_dshow_flush_reads_for_frame_periods_as_grab_takes_no_frame():
    factory, made = _dshow(fps=500.0)
    with OpenCVCamera(0, capture_factory=factory) as cam:
        cam.configure(CameraSettings(width=640, height=480, fourcc="YUYV"))
        dev = made[0]
        start, t = dev.frame_index(), time.monotonic()
        cam.flush(6)
        assert time.monotonic() - t >= 6 / 500.0
        assert int(cam.grab()[0, 0, 0]) >= (start + 6) % 256  # exposed at least 6 frame periods after the move


def test_white_balance_that_cannot_be_locked_is_one_warning():
    class GstCam(EmulatedLifeCam):
        def getBackendName(self):
            return "GSTREAMER"

    with OpenCVCamera(0, capture_factory=lambda s, a: GstCam(s, a)) as cam:
        rec = cam.configure(CameraSettings(width=640, height=480, fourcc="YUYV", auto_exposure=True, exposure=None,
                                           white_balance_k=4500))
    assert [w for w in rec["warnings"] if "white balance" in w] == [
        "white balance cannot be locked on GSTREAMER: mbrig knows no white-balance control there, so auto white "
        "balance stays on"]


def test_v4l2_size_is_read_back_after_both_sides_and_buffer_facts_reach_session_json(tmp_path):
    dev = EmulatedLifeCam(0, cv2.CAP_V4L2)
    dev.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"MJPG"))
    dev.set(cv2.CAP_PROP_FRAME_WIDTH, 1280)
    assert dev.get(cv2.CAP_PROP_FRAME_WIDTH) == 640  # one side alone changes nothing, as on V4L2
    factory, _ = _lifecam()
    with OpenCVCamera(0, capture_factory=factory, strict=True) as cam:  # strict: a false warning would raise
        rec = cam.configure(CameraSettings(width=1280, height=720, fourcc="MJPG"))
    assert (rec["readback"]["width"], rec["readback"]["height"]) == (1280, 720) and rec["warnings"] == []
    assert rec["buffer"]["frames_held"] == 1 and rec["buffer"]["flush"] == "frames" and rec["unverified"] == []
    folder = SessionFolder(tmp_path / "S")
    open_scene_session(folder, CapturePlan(), rig={"kind": "test"}, camera=rec,
                       stage={"identity": {}, "limits_mm": [0.0, 600.0]}, resume=False)
    assert folder.session_info["camera"]["buffer"] == rec["buffer"]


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
