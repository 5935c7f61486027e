"""The OpenCV webcam driver: UVC webcams (Microsoft LifeCam and the like), video files and
image sequences through one ``cv2.VideoCapture``.

On Linux a camera index or ``/dev/videoN`` opens with ``cv2.CAP_V4L2`` (configurable). The
settings are applied in the order each backend needs (:data:`mbrig.capture.camera_backends.BACKEND_FACTS`):
FOURCC before width and height on V4L2 (MJPG for 720p and above, YUYV as an option), after them
on DirectShow (whose size setting resets the FOURCC), never on Media Foundation (where FOURCC is
the output conversion); width and height are both set before either is read back (V4L2 applies a
size only once both are set); then frame rate and buffer size, then the locks: auto
exposure off with a fixed exposure in the values the backend takes (V4L2: 1 manual, 3 auto,
100 us units; MSMF/DirectShow: 0/1, log2 seconds; another backend is refused: see
:mod:`mbrig.capture.camera_backends`), snapped to the values a LifeCam honours only when the
control reports the LifeCam's range (and said so), white balance locked with the backend's own
control (or one warning that it cannot be), autofocus off with a fixed focus. Every value is
read back with ``get()`` after ``set()`` and recorded; a setting that did not take is a warning
in the returned record, and a :class:`CameraError` in strict mode; what a backend cannot read
back is listed as ``unverified``, and ``buffer`` records the backend's buffer facts. On a backend
whose ``grab()`` does not take a frame (DirectShow) a flush reads for a number of frame periods.

A video file or an image-sequence pattern (``frames/%04d.png``) opens with the same class:
the device controls do not apply to them (recorded as such), only the frame size is checked.
The tests use them to run the real OpenCV read path without a camera.
"""

from __future__ import annotations

import logging
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from mbrig.capture import camera_backends as cb
from mbrig.capture.camera import CameraSettings
from mbrig.capture.camera_backends import (
    LIFECAM_EXPOSURES,
    V4L2_AUTO_EXPOSURE_AUTO,
    V4L2_AUTO_EXPOSURE_MANUAL,
    default_fourcc,
    fourcc_code,
    fourcc_to_str,
    parse_source,
    snap_exposure,
)
from mbrig.capture.errors import CameraError

__all__ = [
    "OpenCVCamera",
    "LIFECAM_EXPOSURES",
    "BACKENDS",
    "snap_exposure",
    "default_fourcc",
    "fourcc_to_str",
    "parse_source",
    "V4L2_AUTO_EXPOSURE_MANUAL",
    "V4L2_AUTO_EXPOSURE_AUTO",
]

log = logging.getLogger(__name__)

#: ``--backend`` names -> OpenCV API preference constants (resolved lazily).
BACKENDS: tuple[str, ...] = ("auto", "any", "v4l2", "dshow", "msmf", "avfoundation", "gstreamer", "ffmpeg", "images")

_BACKEND_ATTR = {
    "any": "CAP_ANY",
    "v4l2": "CAP_V4L2",
    "dshow": "CAP_DSHOW",
    "msmf": "CAP_MSMF",
    "avfoundation": "CAP_AVFOUNDATION",
    "gstreamer": "CAP_GSTREAMER",
    "ffmpeg": "CAP_FFMPEG",
    "images": "CAP_IMAGES",
}

# Buffers a V4L2 capture holds when the driver does not say (OpenCV's V4L2 default).
_DEFAULT_DEVICE_BUFFERS = 4


class OpenCVCamera:
    """A webcam, video file or image sequence read through ``cv2.VideoCapture``.

    ``source``: camera index, ``/dev/videoN``, a video file or an image pattern with ``%d``.
    ``backend``: one of :data:`BACKENDS`; ``auto`` is V4L2 for a device on Linux, OpenCV's
    choice otherwise. ``exposure_steps``: the exposures the camera honours (LifeCam values by
    default; ``None`` or empty for a camera that takes any value). ``strict``: a setting that
    does not read back as asked raises instead of warning. ``loop``: a file or sequence starts
    again at its end instead of reporting no frames. ``read_retries``: failed reads tolerated
    in a row before :class:`CameraError`. ``capture_factory`` builds the capture object from
    ``(source, api)``; it is ``cv2.VideoCapture`` unless a caller supplies a device emulation.
    """

    def __init__(
        self,
        source: int | str = 0,
        backend: str = "auto",
        *,
        exposure_steps: Sequence[float] | None = LIFECAM_EXPOSURES,
        strict: bool = False,
        loop: bool = False,
        read_retries: int = 3,
        capture_factory: Callable[[int | str, int], Any] | None = None,
        control_ranges: Callable[[], dict[str, tuple[float, float]]] | None = None,
    ) -> None:
        if backend not in BACKENDS:
            raise CameraError(f"unknown camera backend {backend!r}: use one of {', '.join(BACKENDS)}")
        if read_retries < 1:
            raise CameraError(f"read_retries must be >= 1, got {read_retries}")
        self.kind, self.source = parse_source(source)
        if self.kind == "file" and not Path(str(self.source)).is_file():
            raise CameraError(f"camera source {self.source}: no such video file (give a camera index, /dev/videoN, a file or a %d pattern)")
        self.backend = backend
        self.exposure_steps = tuple(exposure_steps or ())
        self.strict = strict
        self.loop = loop
        self.read_retries = read_retries
        self._factory = capture_factory
        self._ranges_fn = control_ranges
        self._cap: Any = None
        self._settings: CameraSettings | None = None
        self._applied: dict[str, Any] = {}
        self._frames_read = 0

    # -- context manager -------------------------------------------------------------------
    def __enter__(self) -> "OpenCVCamera":
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def name(self) -> str:
        return f"camera {self.source}" if self.kind == "device" else f"{self.kind} {self.source}"

    # -- Camera protocol -------------------------------------------------------------------
    def open(self) -> None:
        """Open the source; raises :class:`CameraError` naming it when OpenCV cannot."""
        if self._cap is not None:
            return
        api = self._api()
        self._cap = self._open_capture(api)
        if not self._cap.isOpened():
            self._cap.release()
            self._cap = None
            hint = (
                "check the cable, that no other program holds it (v4l2-ctl --list-devices), or try --backend any"
                if self.kind == "device"
                else "check the path and that OpenCV can decode it"
            )
            raise CameraError(f"{self.name}: cannot be opened: {hint}")
        log.info("opened %s (backend %s)", self.name, self._backend_name())

    def configure(self, settings: CameraSettings) -> dict[str, Any]:
        """Apply ``settings`` and return the read-back record (with ``warnings``).

        Raises :class:`CameraError` if a setting did not take and the camera is strict.
        """
        self._check_settings(settings)
        self._require_open()
        record = self._apply(settings)
        self._settings = settings
        self._applied = record
        if record["warnings"]:
            for w in record["warnings"]:  # recorded; the caller reports them (the CLI prints each once)
                log.info("%s: %s", self.name, w)
            if self.strict:
                raise CameraError(f"{self.name}: {record['warnings'][0]} (strict mode; drop --strict to record it as a warning)")
        return record

    def read_settings(self) -> dict[str, Any]:
        """Current settings as read back from the capture."""
        self._require_open()
        return self._read_back()

    @property
    def buffer_size(self) -> int:
        """Frames the driver may hold from before the last request: what ``CAP_PROP_BUFFERSIZE``
        says (V4L2; its default 4 when it says nothing), or the backend's own number where that
        property is not supported (DirectShow 1, Media Foundation 3: camera_backends)."""
        if self._cap is None or self.kind != "device":
            return 0

        facts = cb.facts_for(cb.backend_kind(self._backend_name()))
        if facts.buffer_frames is not None:
            return facts.buffer_frames
        n = int(self._get(cv2.CAP_PROP_BUFFERSIZE))
        return n if n > 0 else _DEFAULT_DEVICE_BUFFERS

    def flush(self, n: int) -> None:
        """Discard ``n`` frames: grab them without decoding, or, on a backend whose ``grab()``
        does not take a frame (DirectShow), read and discard frames for at least ``n`` frame
        periods."""
        if n < 0:
            raise CameraError(f"frames to flush must be >= 0, got {n}")
        self._require_open()
        if n and self.kind == "device" and not cb.facts_for(cb.backend_kind(self._backend_name())).grab_consumes:
            self._flush_for_frame_periods(n)
            return
        for _ in range(n):
            self._next_frame(decode=False)

    def _flush_for_frame_periods(self, n: int) -> None:
        fps = self._get(cv2.CAP_PROP_FPS)
        period = 1.0 / fps if fps > 0 else 1.0 / 30
        deadline = time.monotonic() + n * period
        while True:
            self._next_frame(decode=True)
            if time.monotonic() >= deadline:
                return

    def grab(self) -> np.ndarray:
        """One frame, HxWx3 uint8 BGR; raises :class:`CameraError` if none comes."""
        self._require_open()
        frame = self._next_frame(decode=True)
        assert frame is not None
        if frame.ndim == 2:
            frame = np.repeat(frame[:, :, None], 3, axis=2)
        elif frame.ndim == 3 and frame.shape[2] == 4:
            frame = np.ascontiguousarray(frame[:, :, :3])
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise CameraError(f"{self.name}: delivered a {frame.shape} {frame.dtype} frame, expected HxWx3 uint8")
        return frame

    def close(self) -> None:
        """Release the capture (safe to call twice)."""
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    # -- private: I/O ----------------------------------------------------------------------
    def _api(self) -> int:
        name = self.backend
        if name == "auto":
            if self.kind == "device" and sys.platform.startswith("linux"):
                name = "v4l2"
            elif self.kind == "sequence":
                name = "images"
            else:
                name = "any"
        api = getattr(cv2, _BACKEND_ATTR[name], None)
        if api is None:
            raise CameraError(f"backend {name!r} is not in this OpenCV build: try --backend any")
        return int(api)

    def _open_capture(self, api: int) -> Any:
        factory = self._factory or cv2.VideoCapture
        return factory(self.source, api)

    def _backend_name(self) -> str:
        try:
            return str(self._cap.getBackendName())
        except Exception:  # a capture that cannot name its backend
            return "?"

    def _next_frame(self, decode: bool) -> np.ndarray | None:
        for attempt in range(self.read_retries + (1 if self.loop else 0)):
            if decode:
                ok, frame = self._cap.read()
            else:
                ok, frame = self._cap.grab(), None
            if ok and (frame is not None or not decode):
                self._frames_read += 1
                return frame
            if self.kind != "device":
                if self.loop and self._frames_read > 0:
                    self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
                    continue
                break  # a file that ended does not start delivering again
            log.debug("%s: read failed (attempt %d)", self.name, attempt + 1)
        if self.kind == "device":
            raise CameraError(
                f"{self.name}: delivered no frame ({self.read_retries} reads failed): check the cable and "
                "USB bandwidth (one camera per USB controller at 720p MJPG), then restart with --resume"
            )
        raise CameraError(f"{self.name}: delivered no frame (end of the file after {self._frames_read} frames, or unreadable)")

    def _set(self, prop: int, value: float) -> bool:
        try:
            return bool(self._cap.set(prop, float(value)))
        except Exception as exc:  # some backends throw instead of returning False
            log.debug("%s: set(%s, %s) raised %s", self.name, prop, value, exc)
            return False

    def _get(self, prop: int) -> float:
        try:
            return float(self._cap.get(prop))
        except Exception:
            return -1.0

    def _apply(self, s: CameraSettings) -> dict[str, Any]:
        """Set the controls in the order UVC drivers need and read each back."""

        warnings: list[str] = []
        requested: dict[str, Any] = {}
        notes: list[str] = []
        if self.kind != "device":
            # A file or sequence has no controls: only the frame size is what it is.
            readback = self._read_back()
            if s.width and s.height and (readback["width"], readback["height"]) != (s.width, s.height):
                warnings.append(
                    f"frames are {readback['width']}x{readback['height']}, not the {s.width}x{s.height} asked for"
                )
            notes.append(f"{self.kind} source: device controls (exposure, white balance, focus) do not apply")
            return {"source": str(self.source), "kind": self.kind, "requested": asdict(s), "readback": readback,
                    "warnings": warnings, "notes": notes}

        kind = cb.backend_kind(self._backend_name())
        facts = cb.facts_for(kind)
        unverified = set(facts.unverified)

        def take(key: str, prop: int, value: float, tol: float = 0.5) -> None:
            requested[key] = value
            self._set(prop, value)
            if key in unverified:  # this backend's read-back would not say whether it took
                return
            got = cb.normalise_readback(kind, key, self._get(prop))
            if abs(got - value) > tol:
                warnings.append(f"{key} asked {value:g}, read back {got:g}")

        self._apply_format(s, facts, requested, warnings, notes)
        if s.fps is not None:
            take("fps", cv2.CAP_PROP_FPS, s.fps, tol=0.51)
        if s.buffer_size and facts.buffer_frames is None:
            take("buffer_size", cv2.CAP_PROP_BUFFERSIZE, s.buffer_size)
        elif s.buffer_size:
            notes.append(f"buffer_size {s.buffer_size} not asked: {self._backend_name()} cannot set it "
                         f"(it holds {facts.buffer_frames})")
        self._apply_exposure(s, take, notes)
        if s.gain is not None:
            take("gain", cv2.CAP_PROP_GAIN, s.gain)
        self._apply_white_balance(s, facts, take, warnings)
        if s.focus is not None:
            take("autofocus", cv2.CAP_PROP_AUTOFOCUS, 0)
            take("focus", cv2.CAP_PROP_FOCUS, s.focus)
        readback = self._read_back()
        left = sorted(k for k in unverified if k in requested or k in readback)
        if left:
            notes.append(f"{', '.join(left)}: {self._backend_name()} does not read back what was set (unverified)")
        return {"source": str(self.source), "kind": self.kind, "backend": self._backend_name(),
                "requested": requested, "readback": readback, "unverified": left,
                "buffer": facts.record(self.buffer_size), "warnings": warnings, "notes": notes}

    def _apply_format(self, s: CameraSettings, facts: cb.BackendFacts, requested: dict[str, Any],
                      warnings: list[str], notes: list[str]) -> None:
        """FOURCC and size where this backend honours them (see BackendFacts.fourcc); width and
        height are both set before either is read back (V4L2 applies a size only then)."""

        asks_fourcc = bool(s.fourcc) and facts.fourcc != "never"
        if s.fourcc and not asks_fourcc:
            notes.append(f"fourcc {s.fourcc} not asked of {self._backend_name()}: its FOURCC picks the output "
                         "conversion, not the camera's mode")
        if asks_fourcc and facts.fourcc == "before_size":
            requested["fourcc"] = s.fourcc
            self._set(cv2.CAP_PROP_FOURCC, fourcc_code(s.fourcc))
        requested["width"], requested["height"] = s.width, s.height
        self._set(cv2.CAP_PROP_FRAME_WIDTH, s.width)
        self._set(cv2.CAP_PROP_FRAME_HEIGHT, s.height)
        if asks_fourcc and facts.fourcc == "after_size":
            requested["fourcc"] = s.fourcc
            self._set(cv2.CAP_PROP_FOURCC, fourcc_code(s.fourcc))
        for key, prop, value in (("width", cv2.CAP_PROP_FRAME_WIDTH, s.width),
                                 ("height", cv2.CAP_PROP_FRAME_HEIGHT, s.height)):
            got = int(self._get(prop))
            if got != value:
                warnings.append(f"{key} asked {value}, read back {got}")
        if asks_fourcc:  # the final format, after every setting that may have reset it
            got_fourcc = fourcc_to_str(self._get(cv2.CAP_PROP_FOURCC))
            if got_fourcc.upper() != s.fourcc.upper():
                warnings.append(f"fourcc asked {s.fourcc}, read back {got_fourcc or '?'}")

    def _apply_white_balance(self, s: CameraSettings, facts: cb.BackendFacts, take: Callable[..., None],
                             warnings: list[str]) -> None:
        """Auto white balance off and the temperature fixed with this backend's own controls, or
        one warning that it cannot be locked."""

        if s.white_balance_k is None:
            return
        if not facts.wb:
            warnings.append(f"white balance cannot be locked on {self._backend_name()}: mbrig knows no white-balance "
                            "control there, so auto white balance stays on")
            return
        props = {"auto_wb": cv2.CAP_PROP_AUTO_WB, "wb_temperature": cv2.CAP_PROP_WB_TEMPERATURE,
                 "wb_blue_u": cv2.CAP_PROP_WHITE_BALANCE_BLUE_U, "temperature": cv2.CAP_PROP_TEMPERATURE}
        for control in facts.wb:
            if control == "auto_wb":
                take("auto_wb", props[control], 0)
            else:
                take("white_balance_k", props[control], s.white_balance_k, tol=1.0)

    def _apply_exposure(self, s: CameraSettings, take: Callable[..., None], notes: list[str]) -> None:
        """Auto exposure and exposure in the values this backend takes (see camera_backends);
        the LifeCam ladder only where the exposure control reports the LifeCam's range."""

        kind = cb.backend_kind(self._backend_name())
        auto = cb.auto_exposure_value(kind, s.auto_exposure)
        if auto is None:
            if s.auto_exposure or s.exposure is None:
                return
            raise CameraError(f"{self.name}: backend {self._backend_name()} takes exposure values mbrig does not "
                              "know: use --backend v4l2, msmf or dshow, or turn auto exposure on")
        if s.auto_exposure or cb.facts_for(kind).manual_auto_exposure:
            take("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, auto)
        else:  # MSMF writes CAP_PROP_AUTO_EXPOSURE's value as the exposure (0: 2^0 = 1 s); the exposure sets manual
            notes.append(f"auto exposure not sent to {self._backend_name()}: setting the exposure turns it off there")
        if s.auto_exposure or s.exposure is None:
            return
        exposure = s.exposure
        ranges = self._control_ranges(kind)
        rng = ranges.get("exposure")
        ladder = bool(self.exposure_steps) and rng == (min(self.exposure_steps), max(self.exposure_steps))
        if ladder:
            exposure = snap_exposure(s.exposure, self.exposure_steps)
            if exposure != s.exposure:
                note = f"exposure {s.exposure:g} snapped to {exposure:g} (the camera honours only {', '.join(f'{v:g}' for v in self.exposure_steps)})"
                notes.append(note)
                log.info("%s: %s", self.name, note)
        elif self.exposure_steps and kind == "v4l2":
            notes.append("exposure range " + ("not reported" if rng is None else f"{rng[0]:g}..{rng[1]:g}")
                         + ": not a LifeCam's, exposure sent as asked (no ladder)")
        value = cb.exposure_value(kind, exposure)
        assert value is not None
        if kind != "v4l2":
            notes.append(f"exposure {exposure:g} x 100 us sent as {value:g} (log2 seconds, {self._backend_name()})")
        take("exposure", cv2.CAP_PROP_EXPOSURE, value)

    def _control_ranges(self, kind: str) -> dict[str, tuple[float, float]]:
        if self._ranges_fn is not None:
            return dict(self._ranges_fn())
        if kind == "v4l2" and self._factory is None:
            return cb.v4l2_ranges(self.source)
        return {}

    def _read_back(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "width": int(self._get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(self._get(cv2.CAP_PROP_FRAME_HEIGHT)),
            "fps": self._get(cv2.CAP_PROP_FPS),
            "fourcc": fourcc_to_str(self._get(cv2.CAP_PROP_FOURCC)),
        }
        if self.kind == "device":
            kind = cb.backend_kind(self._backend_name())
            wb_prop = {"dshow": cv2.CAP_PROP_WHITE_BALANCE_BLUE_U, "msmf": cv2.CAP_PROP_TEMPERATURE}.get(
                kind, cv2.CAP_PROP_WB_TEMPERATURE)
            for key, prop in (
                ("buffer_size", cv2.CAP_PROP_BUFFERSIZE),
                ("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE),
                ("exposure", cv2.CAP_PROP_EXPOSURE),
                ("gain", cv2.CAP_PROP_GAIN),
                ("auto_wb", cv2.CAP_PROP_AUTO_WB),
                ("white_balance_k", wb_prop),
                ("autofocus", cv2.CAP_PROP_AUTOFOCUS),
                ("focus", cv2.CAP_PROP_FOCUS),
            ):
                out[key] = cb.normalise_readback(kind, key, self._get(prop))
        else:
            out["frame_count"] = int(self._get(cv2.CAP_PROP_FRAME_COUNT))
        return out

    def _require_open(self) -> None:
        if self._cap is None:
            raise CameraError(f"{self.name}: not open (call open() or use it as a context manager)")

    @staticmethod
    def _check_settings(s: CameraSettings) -> None:
        if s.width <= 0 or s.height <= 0:
            raise CameraError(f"camera size must be positive, got {s.width}x{s.height}")
        if s.fourcc and (len(s.fourcc) != 4 or not s.fourcc.isascii()):
            raise CameraError(f"fourcc must be 4 ASCII characters (MJPG, YUYV), got {s.fourcc!r}")
        if s.fps is not None and s.fps <= 0:
            raise CameraError(f"fps must be positive, got {s.fps}")
        if s.exposure is not None and s.exposure <= 0:
            raise CameraError(f"exposure must be positive (V4L2 units of 100 us), got {s.exposure}")
        if s.buffer_size < 0:
            raise CameraError(f"buffer_size must be >= 0, got {s.buffer_size}")
