"""The root of mbrig's error families.

Every package defines one family below :class:`MbrigError` (``StageError``, ``CameraError``,
``CaptureError``, ``CalibrationError``, ``DatasetError``, ...). A message is one line that a lab
user can act on: what went wrong, with which file, port or parameter, and what to do. The
command line prints it as one line and exits non-zero; ``--debug`` shows the traceback.

An error about one bad value carries ``field``: the name of the setting (``near_m``,
``positions_mm``, ...). The library's message names the field, not a command-line flag; the
command line maps the field to its flag when it prints the message (``--near-m: ...``), so
the same error reads right from Python and from the shell.
"""

from __future__ import annotations

__all__ = ["MbrigError", "UsageError"]


class MbrigError(Exception):
    """An error a user can act on; its message is one line.

    ``field``: the setting whose value is wrong (keyword only; None: not about one setting).
    A message about a field starts with the field's name, e.g.
    ``ConfigError("near_m 0: the nearest depth must be > 0 m", field="near_m")``.
    """

    exit_code: int = 2

    def __init__(self, *args: object, field: str | None = None) -> None:
        super().__init__(*args)
        self.field = field


class UsageError(MbrigError):
    """A bad command-line argument or input file (not a device or data fault)."""
