"""The capture package's error families: one for the stage, one for the camera, one for the
capture session. Each message is one line naming the port, device or file and what to do."""

from __future__ import annotations

from mbrig.errors import MbrigError

__all__ = [
    "StageError",
    "StageTimeout",
    "StageRejected",
    "StageFault",
    "StageNotHomed",
    "StageReferenceLost",
    "StageIdentityMismatch",
    "StageMicrostepMismatch",
    "StagePortBusy",
    "OutOfRange",
    "StageConnectionError",
    "CameraError",
    "CaptureError",
]


class StageError(MbrigError):
    """Anything the stage or its serial line did wrong."""


class StageTimeout(StageError):
    """No (valid) reply in time, or a move that did not reach IDLE in time."""


class StageRejected(StageError):
    """The device answered RJ (BADDATA, BADCOMMAND, BADAXIS, ...)."""

    def __init__(self, message: str, reason: str = "") -> None:
        super().__init__(message)
        self.reason = reason


class StageFault(StageError):
    """A fault flag (any ``F*``: FS, FV, FD, ...) or WL/NI ended the operation; ``flag`` names it."""

    def __init__(self, message: str, flag: str = "") -> None:
        super().__init__(message)
        self.flag = flag


class StageNotHomed(StageError):
    """A move was asked for before the stage was homed (WR: no reference)."""


class StageReferenceLost(StageNotHomed):
    """The stage had a reference and lost it (a power cycle, or WR came back): the position
    counter means nothing now. Home it, then resume the capture (``--resume``)."""


class StageIdentityMismatch(StageError):
    """The device ID is not one the stage profile expects (a wrong profile would move the
    camera by the wrong distance); name the profile or the microstep size to override."""

    def __init__(self, message: str, device_id: int = 0) -> None:
        super().__init__(message)
        self.device_id = device_id


class StageMicrostepMismatch(StageError):
    """The travel ``limit.max`` x microstep is not the profile's: the microstep (the lead screw)
    is not the one assumed, and every move would go a wrong distance. ``limit_max`` is what the
    device reports, ``implied_microstep_mm`` the microstep that gives the profile's travel."""

    def __init__(self, message: str, limit_max: int = 0, implied_microstep_mm: float = 0.0) -> None:
        super().__init__(message)
        self.limit_max = limit_max
        self.implied_microstep_mm = implied_microstep_mm


class OutOfRange(StageError):
    """A target outside the device limits or the rig's soft limits; nothing was sent."""


class StageConnectionError(StageError):
    """The port could not be opened or the line went away."""


class StagePortBusy(StageConnectionError):
    """The port is held by another program (Zaber Launcher, another mbrig)."""


class CameraError(MbrigError):
    """The camera could not be opened, configured or delivered no frames."""


class CaptureError(MbrigError):
    """The capture session cannot go on (bad plan, session folder in a bad state, ...)."""
