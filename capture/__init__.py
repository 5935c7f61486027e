"""Devices and the capture loop: the ``Stage`` and ``Camera`` interfaces, the Zaber ASCII
driver, the OpenCV webcam driver and capture sessions. The virtual rig that implements the same
interfaces is ``mbrig.sim``, a layer above."""

from __future__ import annotations

from mbrig.capture.camera import Camera, CameraSettings
from mbrig.capture.errors import (
    CameraError,
    CaptureError,
    OutOfRange,
    StageError,
    StageFault,
    StageRejected,
    StageTimeout,
)
from mbrig.capture.stage import Stage, StageIdentity, StageLimits

__all__ = [
    "Camera",
    "CameraSettings",
    "CameraError",
    "CaptureError",
    "OutOfRange",
    "Stage",
    "StageError",
    "StageFault",
    "StageIdentity",
    "StageLimits",
    "StageRejected",
    "StageTimeout",
]
