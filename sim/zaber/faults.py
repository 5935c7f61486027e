"""The simulated Zaber device's faults: their names, and the table of armed ones.

Motion faults fire part way through the next ``move``; reply faults (applied by the transport)
on the next reply; answer faults (applied by the device) replace the next answer: ``again``
answers ``RJ ... AGAIN`` and does not execute the command (the real reason means the command
may be resent), ``not_a_number`` answers ``NA`` where a number was due. Each may be limited to a
command starting with ``match`` and fire a number of times (``shots``; -1: every time).
"""

from __future__ import annotations

__all__ = ["MOTION_FAULTS", "SHORT_FAULT_USTEPS", "REPLY_FAULTS", "ANSWER_FAULTS", "ALL_FAULTS", "DRIVER_FAULTS",
           "KNOWN_FAULTS", "ArmedFaults"]

MOTION_FAULTS = ("stall", "limit", "encoder", "disconnect", "short")
#: the ``short`` fault ends a move IDLE this many microsteps short of its target, with no flag
SHORT_FAULT_USTEPS = 50
REPLY_FAULTS = ("drop_reply", "delay_reply", "bad_checksum", "garbage")
ANSWER_FAULTS = ("again", "not_a_number")
#: Faults that fire, are gone, and end what the driver was doing (an answer fault need not:
#: ``again`` is resent).
ALL_FAULTS = MOTION_FAULTS + REPLY_FAULTS
#: Motion faults whose flag stays (the driver turns off) until the condition is cleared.
DRIVER_FAULTS = ("voltage", "driver")
KNOWN_FAULTS = ALL_FAULTS + ANSWER_FAULTS + DRIVER_FAULTS


class ArmedFaults:
    """Faults armed for the next eligible events (not thread-safe: the device's lock guards it)."""

    def __init__(self) -> None:
        self._armed: dict[str, tuple[int, str]] = {}  # fault -> (shots left, -1 = forever; match)

    def arm(self, fault: str, shots: int = 1, match: str = "") -> None:
        if fault not in KNOWN_FAULTS:
            raise ValueError(f"unknown fault {fault!r}; choose from {', '.join(KNOWN_FAULTS)}")
        self._armed[fault] = (shots, match)

    def disarm(self, fault: str | None = None) -> None:
        if fault is None:
            self._armed.clear()
        else:
            self._armed.pop(fault, None)

    def take(self, names: tuple[str, ...], command_text: str) -> str | None:
        """The first of ``names`` armed for ``command_text`` (one shot used), or None."""
        for name in names:
            if name in self._armed:
                shots, match = self._armed[name]
                if match and not command_text.startswith(match):
                    continue
                if shots > 0:
                    shots -= 1
                    if shots == 0:
                        del self._armed[name]
                    else:
                        self._armed[name] = (shots, match)
                return name
        return None
