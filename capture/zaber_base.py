"""What :class:`mbrig.capture.zaber.ZaberStage` does besides motion: the line's settings,
device settings in mm, the warning flags (read, cleared, logged with their meaning).

A mixin: it expects ``url``, ``axis``, ``profile``, ``allow_unhomed``, ``_link``, ``_ustep_mm``,
``_vmax_steps``, ``_amax_steps``, ``_approach_steps_s`` and ``_homed`` on the instance. Every number
a reply carries is parsed with :func:`mbrig.capture.zaber_identify.parse_int`: ``NA`` or any other
word is a :class:`StageError` naming the command and the setting.
"""

from __future__ import annotations

import collections
import logging
import math

from mbrig.capture import zaber_flags as zf
from mbrig.capture import zaber_protocol as zp
from mbrig.capture.errors import OutOfRange, StageError, StageFault, StageNotHomed, StageReferenceLost
from mbrig.capture.zaber_identify import parse_int
from mbrig.capture.zaber_link import ZaberLink
from mbrig.capture.zaber_profile import StageProfile
from mbrig.errors import UsageError

__all__ = ["ZaberAxisBase", "fmt_mm"]

log = logging.getLogger("mbrig.capture.zaber")


def fmt_mm(value: float) -> str:
    """``12.000`` for a position, ``1e+308`` for an absurd one (never a 309-digit number)."""
    return f"{value:.3f}" if math.isfinite(value) and abs(value) < 1e7 else f"{value:.4g}"


class ZaberAxisBase:
    """Settings, flags and the line of one Zaber axis (see the module docstring)."""

    url: str
    axis: int
    allow_unhomed: bool
    profile: StageProfile
    _link: ZaberLink
    _ustep_mm: float
    _vmax_steps: float
    _amax_steps: float
    _approach_steps_s: float | None
    _homed: bool

    def command(self, text: str, axis: int | None = None, idempotent: bool | None = None) -> zp.Reply:
        """Send one command (to this stage's axis unless ``axis``), return its (joined) reply;
        ``RJ`` raises :class:`StageRejected`. See :class:`mbrig.capture.zaber_link.ZaberLink`."""
        return self._link.command(text, axis=self.axis if axis is None else axis, idempotent=idempotent)

    # ----- the line (settings of the link, kept here for callers of the stage) -----------------------
    @property
    def reply_timeout_s(self) -> float:
        """Seconds to wait for each reply."""
        return self._link.reply_timeout_s

    @reply_timeout_s.setter
    def reply_timeout_s(self, value: float) -> None:
        if not value > 0:
            raise UsageError(f"reply_timeout_s {value} must be > 0")
        self._link.reply_timeout_s = float(value)

    @property
    def retries(self) -> int:
        """Times an idempotent query is sent again after a reply timeout."""
        return self._link.retries

    @retries.setter
    def retries(self, value: int) -> None:
        if value < 0:
            raise UsageError(f"retries {value} must be >= 0")
        self._link.retries = int(value)

    @property
    def alerts(self) -> collections.deque[zp.Alert]:
        """The ``!`` alerts received so far (the last 100)."""
        return self._link.alerts

    # ----- settings -----------------------------------------------------------------------------
    def get_setting(self, name: str, axis: int | None = None) -> str:
        return self.command(f"get {name}", axis=axis).data

    def get_int(self, name: str, axis: int | None = None) -> int:
        """``get name`` as an integer (:class:`StageError` naming both when it is not one)."""
        return parse_int(self.get_setting(name, axis), name, f"get {name}", self.url)

    def set_setting(self, name: str, value: int | str, axis: int | None = None) -> None:
        self.command(f"set {name} {value}", axis=axis)

    def maxspeed_mm_s(self) -> float:
        return zp.data_to_speed(self.get_int("maxspeed")) * self._ustep_mm

    def accel_mm_s2(self) -> float:
        return zp.data_to_accel(self.get_int("accel")) * self._ustep_mm

    def approach_speed_mm_s(self) -> float | None:
        """``limit.approach.maxspeed`` as read at open, mm/s (None: the device lacks it)."""
        return None if self._approach_steps_s is None else self._approach_steps_s * self._ustep_mm

    def set_maxspeed_mm_s(self, speed_mm_s: float) -> None:
        if not (math.isfinite(speed_mm_s) and 0 < speed_mm_s <= self.profile.max_speed_mm_s):
            raise OutOfRange(f"speed {fmt_mm(speed_mm_s)} mm/s is outside 0..{self.profile.max_speed_mm_s} mm/s "
                             f"for {self.profile.name}")
        data = max(1, zp.speed_to_data(speed_mm_s / self._ustep_mm))
        self.set_setting("maxspeed", data)
        self._vmax_steps = zp.data_to_speed(data)

    def set_accel_mm_s2(self, accel_mm_s2: float) -> None:
        if not (math.isfinite(accel_mm_s2) and accel_mm_s2 > 0):
            raise OutOfRange(f"acceleration {fmt_mm(accel_mm_s2)} mm/s^2 must be > 0")
        data = max(1, zp.accel_to_data(accel_mm_s2 / self._ustep_mm))
        self.set_setting("accel", data)
        self._amax_steps = zp.data_to_accel(data)

    def warnings(self) -> frozenset[str]:
        """All warning flags now (``warnings`` command)."""
        return self._flag_list("warnings")

    def clear_warnings(self) -> frozenset[str]:
        """Clear the clearable flags; returns (and logs) the flags as they were."""
        flags = self._flag_list("warnings clear")
        self._log_flags(frozenset(f for f in flags if not zf.is_fault(f)), "cleared")
        for flag in sorted(f for f in flags if zf.is_fault(f)):  # logged once more if it stays (an error then)
            log.info("stage on %s: fault %s (%s) cleared", self.url, flag, zf.describe(flag))
        return flags

    def _flag_list(self, command: str) -> frozenset[str]:
        """``NN F1 F2 ...`` (the answer to ``warnings``) as a set; a count that is not one is a
        :class:`StageError`."""
        words = self.command(command).data.split()
        parse_int(words[0] if words else "", "the flag count", command, self.url)
        flags = frozenset(words[1:])
        bad = sorted(f for f in flags if len(f) != 2 or not f.isalnum())
        if bad:
            raise StageError(f"the stage on {self.url} answered `{command}` with {' '.join(bad)}, not two-letter "
                             "flags: check that the device is a Zaber ASCII device (mbrig stage info)")
        return flags

    def help(self) -> list[str]:
        """The device's ``help`` text (its ``#`` info lines)."""
        _, info = self._link.exchange("help", axis=0, idempotent=True, collect_info=True)
        return info

    # ----- the reference ------------------------------------------------------------------------
    def _check_reference(self, flags: frozenset[str], strict: bool = True) -> None:
        """WR after homing: the reference is lost (a power cycle). Before homing: not homed
        (``strict``: raise unless ``allow_unhomed``)."""
        if "WR" in flags and self._homed:
            self._homed = False
            if not self.allow_unhomed:
                raise StageReferenceLost(
                    f"stage on {self.url} lost its reference position (WR came back: a power cycle?), so its "
                    f"position no longer says where the carriage is; nothing was moved: home it "
                    f"(`mbrig stage home --port {self.url}`), then run the capture again with --resume")
        if "WR" in flags and strict and not self.allow_unhomed:
            raise StageNotHomed(f"stage on {self.url} has no reference position (WR: not homed since power-on, or "
                                f"it lost power): run `mbrig stage home --port {self.url}` first")
        if "WR" not in flags:
            self._homed = True

    def _preflight(self, homing: bool = False) -> None:
        """Before any motion: ``warnings clear`` (what it returns is logged and checked), the
        reference (WR/WH) and faults that stay after the clear (e.g. FV: the driver is off)."""
        flags = self.clear_warnings()
        if not homing:
            self._check_reference(flags)
        faults = [f for f in flags if zf.is_fault(f)]
        if faults:
            still = sorted((f for f in self.warnings() if zf.is_fault(f)), key=zf.flag_priority)
            if not still:
                log.warning("stage on %s: fault %s raised earlier is cleared now", self.url, zf.format_flags(frozenset(faults)))
            else:
                flag = still[0]
                raise StageFault(f"stage on {self.url}: {zf.describe(flag)} ({flag}) stays set, so it cannot move; "
                                 f"{zf.advice(flag)}", flag=flag)

    def _log_flags(self, flags: frozenset[str], when: str, quiet_all: bool = False) -> None:
        """Every flag with its meaning: faults and warnings at WARNING, notices (and WR before
        any homing, which is expected) at INFO."""
        for flag in sorted(flags, key=zf.flag_priority):
            quiet = quiet_all or flag.startswith("N") or (flag == "WR" and not self._homed)
            log.log(logging.INFO if quiet else logging.WARNING, "stage on %s: flag %s (%s) %s",
                    self.url, flag, zf.describe(flag), when)
