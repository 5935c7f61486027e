"""What the camera controls mean on each OpenCV backend, and the control ranges V4L2 reports.

- **V4L2** (Linux): ``CAP_PROP_AUTO_EXPOSURE`` takes the V4L2 menu values as OpenCV passes them
  (1 manual, 3 aperture-priority auto); ``CAP_PROP_EXPOSURE`` is ``exposure_absolute`` in 100 us.
- **MSMF** and **DSHOW** (Windows): ``CAP_PROP_EXPOSURE`` is the UVC/DirectShow camera-control
  value, log2 seconds (-6 = 1/64 s); ``CAP_PROP_AUTO_EXPOSURE`` non-zero turns auto exposure on,
  0 off. Sources and what is unverified: docs/stage.md ("Cameras").
- Any other backend: mbrig does not know its units and refuses to lock the exposure.

The LifeCam ladder (5 ... 20000, 100 us) is the log2-seconds ladder of DirectShow written in
V4L2 units (2^-11 s ... 2 s), so it applies only when the control's range is exactly 5..20000.

:data:`BACKEND_FACTS` is what each backend does with the frame format, white balance and its frame
buffer, read from OpenCV's videoio sources (cap_v4l.cpp, cap_dshow.cpp, cap_msmf.cpp; docs/capture.md
gives the commits): when FOURCC must be set, which read-backs say nothing (``unverified`` in the
camera record), which control locks white balance, and whether ``grab()`` consumes a frame.
"""

from __future__ import annotations

import logging
import math
import re
import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = ["backend_kind", "auto_exposure_value", "exposure_value", "v4l2_ranges",
           "parse_v4l2_ctrls", "BackendFacts", "BACKEND_FACTS", "facts_for", "normalise_readback", "LIFECAM_EXPOSURES",
           "V4L2_AUTO_EXPOSURE_MANUAL", "V4L2_AUTO_EXPOSURE_AUTO", "snap_exposure", "fourcc_to_str", "parse_source",
           "default_fourcc", "fourcc_code"]

log = logging.getLogger(__name__)

#: Exposure values (V4L2 exposure_absolute, 100 us units) that a Microsoft LifeCam honours;
#: any other value is silently rounded by the camera, so the driver snaps and says so.
LIFECAM_EXPOSURES: tuple[int, ...] = (5, 10, 20, 39, 78, 156, 312, 625, 1250, 2500, 5000, 10000, 20000)

#: CAP_PROP_AUTO_EXPOSURE values as the V4L2 backend passes them to the driver.
V4L2_AUTO_EXPOSURE_MANUAL = 1
V4L2_AUTO_EXPOSURE_AUTO = 3

_V4L2 = {"manual": 1, "auto": 3}
_WINDOWS = {"manual": 0, "auto": 1}


def backend_kind(name: str) -> str:
    """``v4l2``, ``msmf``, ``dshow``, ``file`` (FFMPEG, images) or ``other`` from getBackendName()."""
    n = name.upper()
    if n.startswith("V4L"):
        return "v4l2"
    if n in ("MSMF", "DSHOW"):
        return n.lower()
    if n in ("FFMPEG", "CV_IMAGES", "IMAGES", "CV_MJPEG"):
        return "file"
    return "other"


def auto_exposure_value(kind: str, auto: bool) -> float | None:
    """The ``CAP_PROP_AUTO_EXPOSURE`` value for ``kind`` (None: unknown backend)."""
    table = _V4L2 if kind == "v4l2" else _WINDOWS if kind in ("msmf", "dshow") else None
    return None if table is None else float(table["auto" if auto else "manual"])


def exposure_value(kind: str, exposure_100us: float) -> float | None:
    """``CAP_PROP_EXPOSURE`` for an exposure in 100 us units (None: unknown backend)."""
    if kind == "v4l2":
        return float(exposure_100us)
    if kind in ("msmf", "dshow"):
        return float(round(math.log2(exposure_100us * 1e-4)))
    return None


_CTRL = re.compile(r"^\s*(\w+)\s+0x[0-9a-f]+\s+\((\w+)\)\s*:\s*(.*)$")


def parse_v4l2_ctrls(text: str) -> dict[str, tuple[float, float]]:
    """``{"exposure": (min, max), ...}`` from ``v4l2-ctl --list-ctrls`` output."""
    out: dict[str, tuple[float, float]] = {}
    for line in text.splitlines():
        m = _CTRL.match(line)
        if not m:
            continue
        fields = dict(kv.split("=", 1) for kv in m.group(3).split() if "=" in kv)
        if "min" not in fields or "max" not in fields:
            continue
        name = {"exposure_absolute": "exposure", "exposure_time_absolute": "exposure",
                "white_balance_temperature": "white_balance_k", "focus_absolute": "focus"}.get(m.group(1), m.group(1))
        try:
            out[name] = (float(fields["min"]), float(fields["max"]))
        except ValueError:
            continue
    return out


def v4l2_ranges(device: int | str) -> dict[str, tuple[float, float]]:
    """The control ranges V4L2 reports for ``device`` (via ``v4l2-ctl``; {} without it)."""
    tool = shutil.which("v4l2-ctl")
    if tool is None:
        return {}
    dev = f"/dev/video{device}" if isinstance(device, int) else str(device)
    try:
        text = subprocess.run([tool, "-d", dev, "--list-ctrls"], capture_output=True, text=True, timeout=3).stdout
    except (OSError, subprocess.SubprocessError) as exc:
        log.debug("v4l2-ctl on %s failed: %s", dev, exc)
        return {}
    return parse_v4l2_ctrls(text)


@dataclass(frozen=True)
class BackendFacts:
    """What one OpenCV backend does (see the module docstring).

    ``fourcc``: ``before_size`` (V4L2: the format decides which sizes exist; a FOURCC change
    re-initialises the device at the current size), ``after_size`` (DirectShow: setting the size
    re-runs the device setup with the FOURCC reset, so FOURCC goes last and is compared at the end)
    or ``never`` (Media Foundation: FOURCC picks the output conversion, not the camera's mode).
    ``wb``: the controls that lock white balance, in order (``auto_wb`` off, then the temperature
    property), empty where the backend has none. ``unverified``: read-backs that do not say what
    was set. ``grab_consumes``: False where ``grab()`` returns without taking a frame (DirectShow),
    so a flush must read for a time. ``buffer_frames``: frames the backend holds when
    ``CAP_PROP_BUFFERSIZE`` cannot say (None: it can). ``manual_auto_exposure``: send
    ``CAP_PROP_AUTO_EXPOSURE`` to lock the exposure (Media Foundation writes that value as the
    exposure itself, so there the exposure property alone sets manual mode).
    """

    kind: str
    fourcc: str
    wb: tuple[str, ...]
    unverified: tuple[str, ...]
    grab_consumes: bool
    buffer_frames: int | None
    manual_auto_exposure: bool
    source: str

    def record(self, buffer_size: int) -> dict[str, object]:
        """The buffer facts session.json records (``camera.buffer``)."""
        return {"frames_held": buffer_size, "reported_by": "backend" if self.buffer_frames is None else "mbrig table",
                "grab_consumes": self.grab_consumes, "flush": "frames" if self.grab_consumes else "time",
                "source": self.source}


BACKEND_FACTS: dict[str, BackendFacts] = {
    "v4l2": BackendFacts("v4l2", "before_size", ("auto_wb", "wb_temperature"), (), True, None, True,
                         "cap_v4l.cpp: CAP_PROP_BUFFERSIZE is the mmap buffer count (1..MAX_V4L_BUFFERS); grab() "
                         "dequeues one buffer"),
    "dshow": BackendFacts("dshow", "after_size", ("auto_wb", "wb_blue_u"), ("auto_exposure", "buffer_size"), False, 1,
                          True, "cap_dshow.cpp: grabFrame() only checks the device; the sample grabber keeps the "
                                "latest frame; CAP_PROP_BUFFERSIZE is not supported"),
    "msmf": BackendFacts("msmf", "never", ("temperature",),
                         ("fourcc", "auto_exposure", "exposure", "focus", "autofocus", "white_balance_k", "auto_wb",
                          "buffer_size"), True, 3, False,
                         "cap_msmf.cpp: the source reader queues up to 3 samples (MSMF_READER_MAX_QUEUE_SIZE) and "
                         "drops them all when full; CAP_PROP_BUFFERSIZE is not supported (it reads 1 by accident)"),
    "other": BackendFacts("other", "before_size", (), (), True, None, True, "mbrig does not know this backend"),
}


def facts_for(kind: str) -> BackendFacts:
    """The facts of backend ``kind`` (``other``'s for one mbrig does not know)."""
    return BACKEND_FACTS.get(kind, BACKEND_FACTS["other"])


def normalise_readback(kind: str, key: str, value: float) -> float:
    """A read-back in the meaning the other backends give it: DirectShow's AUTOFOCUS reads the
    control's flags (1 auto, 2 manual: CameraControl_Flags), so 2 reads as 0 (off)."""
    if kind == "dshow" and key == "autofocus" and value >= 0:
        return 1.0 if int(value) & 1 else 0.0
    return value


def snap_exposure(exposure: float, allowed: Sequence[float] = LIFECAM_EXPOSURES) -> float:
    """The allowed exposure nearest to ``exposure`` (ties go to the shorter one)."""
    if not allowed:
        return exposure
    return float(min(allowed, key=lambda v: (abs(v - exposure), v)))


def fourcc_to_str(code: float | int) -> str:
    """Decode OpenCV's numeric FOURCC (as ``get(CAP_PROP_FOURCC)`` returns it)."""
    n = int(code)
    if n <= 0:
        return ""
    return "".join(chr((n >> (8 * i)) & 0xFF) for i in range(4)).rstrip("\x00")


def fourcc_code(text: str) -> int:
    text = (text + "    ")[:4]
    return sum(ord(c) << (8 * i) for i, c in enumerate(text))


def parse_source(source: int | str) -> tuple[str, int | str]:
    """Classify a camera source: ``("device", index_or_path)``, ``("file", path)`` or
    ``("sequence", pattern)``."""
    if isinstance(source, int):
        return "device", source
    text = str(source)
    if text.isdigit():
        return "device", int(text)
    if text.startswith("/dev/video"):
        return "device", text
    if "%" in text:
        return "sequence", text
    return "file", text


def default_fourcc(width: int, height: int) -> str:
    """MJPG for 720p and above (YUYV cannot carry it at 30 fps over USB 2), YUYV below."""
    return "MJPG" if width * height >= 1280 * 720 else "YUYV"
