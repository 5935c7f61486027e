"""The calibration package's error family."""

from __future__ import annotations

from mbrig.errors import MbrigError

__all__ = ["CalibrationError"]


class CalibrationError(MbrigError):
    """Calibration or rectification cannot go on; the message names the file and what to do."""
