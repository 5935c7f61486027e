"""Zaber ASCII warning flags: what each means, what to do, and how mbrig treats it.

A reply's warning field shows the most important flag (``--`` when none); the ``warnings``
command lists them all as ``NN F1 F2 ...``. The first letter is the class: ``F`` a fault
(the axis has stopped or cannot move), ``W`` a warning, ``N`` a notice. mbrig treats **every**
flag that starts with ``F`` as a fault, known to this table or not.

The names follow the flag list of Zaber's own client library (zaber-motion's ``WarningFlags``);
the advice is mbrig's. Source notes (what is verified, what is not) are in docs/stage.md.
"""

from __future__ import annotations

__all__ = [
    "FLAG_INFO",
    "FAULT_FLAGS",
    "REFERENCE_FLAGS",
    "is_fault",
    "describe",
    "advice",
    "flag_priority",
    "highest_flag",
    "format_flags",
]

_HOME = "home the stage again (`mbrig stage home --port ...`)"

# flag -> (Zaber's meaning, what a lab user should do). Order inside each class = priority.
FLAG_INFO: dict[str, tuple[str, str]] = {
    "FF": ("critical system error", "power-cycle the stage and contact Zaber support if it repeats"),
    "FN": ("peripheral not supported", "the controller does not support the connected peripheral: check the firmware"),
    "FZ": ("peripheral inactive", "activate the peripheral (Zaber Launcher) or check the connected stage"),
    "FH": ("hardware emergency stop: driver disabled", "release the emergency stop input, then " + _HOME),
    "FV": ("overvoltage or undervoltage: driver disabled", "check the power supply voltage, then " + _HOME),
    "FO": ("driver disabled on startup or by command (firmware 7.11+)",
           "enable the driver (`driver enable`) or power-cycle the stage, then " + _HOME),
    "FC": ("current inrush error", "check the power supply and motor cable, then power-cycle the stage"),
    "FM": ("motor temperature error", "let the motor cool and reduce its duty cycle, then " + _HOME),
    "FD": ("driver disabled (firmware 7.10 and lower)", "check the power supply and motor cable, then power-cycle"),
    "FQ": ("encoder error", "check the encoder cable, then " + _HOME),
    "FI": ("index error", "check the encoder, then " + _HOME),
    "FA": ("analog encoder sync error", "check the encoder cable, then " + _HOME),
    "FR": ("overdrive limit exceeded", "reduce the load or speed, then " + _HOME),
    "FS": ("stalled and stopped", "remove the obstruction or lighten the load, then " + _HOME),
    "FB": ("stream bounds error", "check the stream limits, then clear warnings"),
    "FP": ("interpolated path deviation", "reduce speed/acceleration, then clear warnings"),
    "FE": ("limit error", "check the limit sensors and travel range, then " + _HOME),
    "FT": ("excessive twist", "check the load and mounting, then " + _HOME),
    "WL": ("unexpected limit trigger", "check for an obstruction or a wrong limit setting, then " + _HOME),
    "WV": ("voltage out of range", "check the power supply"),
    "WT": ("controller temperature high", "improve cooling"),
    "WS": ("stalled with recovery", "check for an obstruction or a heavy load"),
    "WM": ("displaced when stationary", "check that nothing pushed the carriage, then " + _HOME),
    "WP": ("invalid calibration type", "check the stage's calibration settings (Zaber Launcher)"),
    "WR": ("no reference position", "home the stage (`mbrig stage home --port ...`)"),
    "WH": ("device not homed (position set without homing)", "home the stage (`mbrig stage home --port ...`)"),
    "NC": ("manual control in use", "release the knob/joystick"),
    "NI": ("movement interrupted", "another command or the knob interrupted the move; repeat the move"),
    "ND": ("stream discontinuity", "repeat the stream"),
    "NR": ("value rounded", "the device rounded a value it was sent"),
    "NT": ("value truncated", "the device truncated a value it was sent (out of range)"),
    "NU": ("setting update pending", "wait until the stage is idle"),
    "NJ": ("joystick calibrating", "finish the joystick calibration"),
    "NB": ("device in firmware update mode (firmware 6)", "finish or cancel the firmware update"),
}

#: The fault flags this table knows; :func:`is_fault` also takes unknown ``F`` flags.
FAULT_FLAGS = frozenset(f for f in FLAG_INFO if f.startswith("F"))
#: Flags that say the position counter has no (homed) reference.
REFERENCE_FLAGS = frozenset({"WR", "WH"})
_CLASS = {"F": 0, "W": 1, "N": 2}
_PRIORITY = {flag: i for i, flag in enumerate(FLAG_INFO)}


def is_fault(flag: str) -> bool:
    """Any flag starting with ``F`` is a fault, whether this table knows it or not."""
    return len(flag) == 2 and flag.startswith("F")


def describe(flag: str) -> str:
    """Zaber's meaning of ``flag`` (``unknown fault``/``unknown warning``/... for others)."""
    if flag in FLAG_INFO:
        return FLAG_INFO[flag][0]
    kind = {"F": "fault", "W": "warning", "N": "notice"}.get(flag[:1], "flag")
    return f"unknown {kind}"


def advice(flag: str) -> str:
    """What to do about ``flag``."""
    if flag in FLAG_INFO:
        return FLAG_INFO[flag][1]
    if is_fault(flag):
        return "the stage stopped with a fault this version of mbrig does not know: see the Zaber manual, then " + _HOME
    return "see the Zaber ASCII protocol manual"


def flag_priority(flag: str) -> tuple[int, int]:
    """Sort key, most important first: faults, then warnings, then notices; known flags in
    table order before unknown ones of the same class."""
    return _CLASS.get(flag[:1], 3), _PRIORITY.get(flag, len(_PRIORITY))


def highest_flag(flags: set[str] | frozenset[str]) -> str:
    """The flag a reply shows: the most important one, or ``--``."""
    return min(flags, key=flag_priority) if flags else "--"


def format_flags(flags: set[str] | frozenset[str]) -> str:
    """``FV (overvoltage ...), WR (no reference position)``, or ``none``."""
    return ", ".join(f"{f} ({describe(f)})" for f in sorted(flags, key=flag_priority)) or "none"
