"""What the camera controls mean on each OpenCV backend, and the control ranges V4L2 reports.

- **V4L2** (Linux): ``CAP_PROP_AUTO_EXPOSURE`` takes the V4L2 menu values as OpenCV passes them
  (1 manual, 3 aperture-priority auto); ``CAP_PROP_EXPOSURE`` is ``exposure_absolute`` in 100 us.
- **MSMF** and **DSHOW** (Windows): ``CAP_PROP_EXPOSURE`` is the UVC/DirectShow camera-control
  value, log2 seconds (-6 = 1/64 s); ``CAP_PROP_AUTO_EXPOSURE`` non-zero turns auto exposure on,
  0 off. Sources and what is unverified: docs/stage.md ("Cameras").
- Any other backend: mbrig does not know its units and refuses to lock the exposure.

The LifeCam ladder (5 ... 20000, 100 us) is the log2-seconds ladder of DirectShow written in
V4L2 units (2^-11 s ... 2 s), so it applies only when the control's range is exactly 5..20000.
"""

from __future__ import annotations

import logging
import math
import re
import shutil
import subprocess

__all__ = ["backend_kind", "auto_exposure_value", "exposure_value", "exposure_from_value", "v4l2_ranges",
           "parse_v4l2_ctrls"]

log = logging.getLogger(__name__)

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


def exposure_from_value(kind: str, value: float) -> float:
    """The inverse: a read-back value in 100 us units."""
    if kind in ("msmf", "dshow"):
        return 2.0 ** value * 1e4
    return value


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
