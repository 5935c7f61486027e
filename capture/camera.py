"""The ``Camera`` interface that the capture session uses.

Implemented by the OpenCV webcam driver (``mbrig.capture.opencv_camera``) and by the virtual
camera of the virtual rig (``mbrig.sim``). Frames are HxWx3 ``uint8`` in OpenCV's BGR
order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = ["Camera", "CameraSettings", "grab_average"]


@dataclass(frozen=True)
class CameraSettings:
    """What the capture asks of a camera. ``None`` leaves a control as it is.

    ``exposure`` is in the driver's raw units (V4L2 exposure_absolute, 100 us steps on a
    LifeCam); ``auto_exposure`` False locks it; ``white_balance_k`` fixes the colour
    temperature (auto white balance off); ``focus`` fixes the focus (autofocus off).
    """

    width: int = 1280
    height: int = 720
    fourcc: str = "MJPG"
    fps: float | None = 30.0
    auto_exposure: bool = False
    exposure: float | None = 156.0
    gain: float | None = None
    white_balance_k: int | None = 4500
    focus: int | None = 0
    buffer_size: int = 1


@runtime_checkable
class Camera(Protocol):
    """A camera that can be configured, flushed and read."""

    def open(self) -> None:
        """Open the device (a context manager calls it)."""

    def configure(self, settings: CameraSettings) -> dict[str, Any]:
        """Apply ``settings`` and return what was read back (with ``warnings``)."""

    def read_settings(self) -> dict[str, Any]:
        """Current settings as read back from the device."""

    @property
    def buffer_size(self) -> int:
        """Frames the driver may hold that were exposed before the last request."""

    def flush(self, n: int) -> None:
        """Read and discard ``n`` frames (stale after a stage move)."""

    def grab(self) -> np.ndarray:
        """One frame, HxWx3 uint8 BGR; raises ``CameraError`` if none comes."""

    def close(self) -> None:
        """Release the device."""


def grab_average(camera: Camera, n: int) -> np.ndarray:
    """Grab ``n`` frames, average them in float32 and round back to uint8 (HxWx3 BGR)."""
    if n < 1:
        raise ValueError(f"frames to average must be >= 1, got {n}")
    first = camera.grab()
    if n == 1:
        return first
    acc = first.astype(np.float32)
    for _ in range(n - 1):
        acc += camera.grab()
    return np.clip(np.rint(acc / n), 0, 255).astype(np.uint8)
