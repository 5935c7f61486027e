"""The Zaber ASCII stage driver over pyserial (``/dev/ttyUSB0``, a pty path, ``socket://HOST:PORT``).

    from mbrig.capture.zaber import ZaberStage, A_LSQ600D
    from mbrig.capture.zaber_config import ZaberConfig
    with ZaberStage("/dev/ttyUSB0", ZaberConfig(profile=A_LSQ600D, soft_limits_mm=(0, 50))) as stage:
        stage.home()
        stage.move_to(10.0)           # waits until IDLE, raises on any fault flag
        print(stage.position_mm())

Safety: every target is checked against the device limits and the rig's soft limits before
anything is sent (:class:`OutOfRange`); moves are refused until the stage is homed unless
``allow_unhomed``; before every move the flags are read (``warnings clear``: its answer is
logged and checked), a lost reference (WR after homing: a power cycle) is a
:class:`StageReferenceLost`, a fault that stays is a :class:`StageFault`; Ctrl-C or any
exception while waiting for a move sends ``stop``; any ``F*`` flag (known or not), WL or NI
at the end of a move raises :class:`StageFault` naming the flag and what to do (the NI of a
stop the driver sent itself, to start a new move, is cleared first). A reply timeout retries
idempotent queries (``get``, the empty status command, ``warnings``) and never a move; ``RJ ...
AGAIN`` resends any command a few times. Every position is approached from above (overshoot,
then back down) so that backlash does not depend on where the carriage came from, the first
target after a ``home`` included. A reply that should be a number and is not (``NA``) is a
:class:`StageError` naming the command and the setting. On open, limit.max x the profile's
microstep must be the profile's travel, and the knob and checksum settings' originals are
recorded outside the session before they are changed (:mod:`mbrig.capture.zaber_nvstate`).

The stage is made of explicit parts, each passed what it needs: the line
(:class:`mbrig.capture.zaber_link.ZaberLink`: message IDs, reply matching, alerts, continuations,
retries, a dropped line) and the axis on it (:class:`mbrig.capture.zaber_link.ZaberAxis`: commands,
settings, flags as the device reports them), what the device is and its units
(:func:`mbrig.capture.zaber_identify.identify`), the rules of a move: its plan and the reference
and flag checks around it (:mod:`mbrig.capture.zaber_motion`, :class:`~mbrig.capture.zaber_motion.MotionGuard`),
and the record of what open() changes (:mod:`mbrig.capture.zaber_nvstate`); this module runs the motion. The stage profiles are
in :mod:`mbrig.capture.zaber_profile` (``ZaberLink``, ``StageProfile`` and ``A_LSQ600D`` are
re-exported here).
"""

from __future__ import annotations

import collections
import logging
import math
import time
from types import TracebackType

from mbrig.capture import zaber_flags as zf
from mbrig.capture import zaber_protocol as zp
from mbrig.capture.errors import OutOfRange, StageError, StageFault, StageNotHomed, StageRejected, StageTimeout
from mbrig.capture.stage import StageIdentity, StageLimits
from mbrig.capture.zaber_config import ZaberConfig
from mbrig.capture.zaber_identify import identify
from mbrig.capture.zaber_link import ZaberAxis, ZaberLink, parse_int
from mbrig.capture.zaber_motion import AxisUnits, MotionGuard, PendingMove, approach_via, fmt_mm, is_stopping
from mbrig.capture.zaber_nvstate import ChangedSettings, leftover_records, restore_record
from mbrig.capture.zaber_profile import A_LSQ600D, StageProfile
from mbrig.errors import UsageError

__all__ = ["ZaberStage", "ZaberLink", "StageProfile", "A_LSQ600D"]

log = logging.getLogger(__name__)


class ZaberStage:
    """One axis of a Zaber ASCII device; implements :class:`mbrig.capture.stage.Stage`.

    ``config`` (:class:`~mbrig.capture.zaber_config.ZaberConfig`): the profile (None: from the
    device ID, an unknown one refused), soft limits, the one-sided approach, the knob and the line;
    ``time_scale``: how much faster than real time the device runs (a simulator's; it shortens
    the move timeouts). The original values of what open() changes are recorded outside the
    session first (:mod:`mbrig.capture.zaber_nvstate`). limit.max x the profile's microstep must
    be the profile's travel (1 %), or open() refuses (:class:`StageMicrostepMismatch`)."""

    def __init__(self, url: str, config: ZaberConfig = ZaberConfig(), *, time_scale: float = 1.0) -> None:
        if not time_scale > 0:
            raise UsageError(f"time_scale {time_scale!r} must be > 0")
        self.url = url
        self.config = config
        self.profile_explicit = config.profile is not None
        self.profile = config.profile or A_LSQ600D
        self.soft_limits_mm = config.soft_limits_mm
        self.axis = config.axis
        self.time_scale = float(time_scale)
        self.restored: list[str] = []  # what open() put back for a process that did not close cleanly
        self._link = ZaberLink(url, config.link)
        self._axis = ZaberAxis(self._link, config.axis)
        self._guard = MotionGuard(self._axis, config.allow_unhomed)
        self._identity: StageIdentity | None = None
        self._units = AxisUnits.of_profile(self.profile)  # the catalogue's until open() reads the device's
        self._pending: PendingMove | None = None
        self._last_dir = 0  # direction of the last completed motion: -1 toward home, +1 away, 0 unknown
        self._changed: ChangedSettings | None = None  # what open() changed, put back on close

    # ----- open / close -----------------------------------------------------------------------
    def open(self) -> "ZaberStage":
        """Open the port (exclusively where supported), enable reply checksums, identify the
        device, check its ID against the profile and turn its knob off."""
        if self._link.is_open:
            return self
        self._link.open()
        try:
            self._identify()
        except BaseException:
            self.close()
            raise
        return self

    def close(self) -> None:
        """Put back what open() changed (knob, ``comm.checksum``) and release the port (a move
        in progress goes on; use stop() first to halt it). What cannot be put back stays in its
        record, for the next open or ``mbrig stage restore-settings``."""
        changed, self._changed = self._changed, None
        if changed is not None:
            changed.restore(self._axis.data if self._link.is_open and not self._link.broken else None)
        self._link.close()

    def restore_settings(self, include_running: bool = True) -> list[str]:
        """Put back the settings that records of other mbrig processes say they changed on this
        device (``include_running``: also those whose process still seems to run); one line per
        setting restored."""
        self.identity  # noqa: B018 - raises when not open
        done: list[str] = []
        for path, changes in leftover_records(self.identity.serial, include_running=include_running):
            done += restore_record(path, changes, self._axis.data, self._axis.data, self.url)
        return done

    def __enter__(self) -> "ZaberStage":
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ----- what the device is -----------------------------------------------------------------
    @property
    def identity(self) -> StageIdentity:
        if self._identity is None:
            raise StageError(f"stage on {self.url} is not open: use `with ZaberStage(...)` or open()")
        return self._identity

    @property
    def limits(self) -> StageLimits:
        """Device limits intersected with the soft limits, mm."""
        self.identity  # noqa: B018 - raises when not open
        lo, hi = (s * self._units.microstep_mm for s in self._units.limits_steps)
        if self.soft_limits_mm is not None:
            lo, hi = max(lo, self.soft_limits_mm[0]), min(hi, self.soft_limits_mm[1])
        return StageLimits(lo, hi)

    @property
    def microstep_mm(self) -> float:
        return self._units.microstep_mm

    @property
    def approach_mm(self) -> float:
        """The one-sided approach's overshoot, mm (0: straight to each target)."""
        return self.profile.approach_overshoot_mm if self.config.approach_mm is None else self.config.approach_mm

    @property
    def approach(self) -> dict[str, object]:
        """How targets are approached, as meta.json records it."""
        if self.approach_mm <= 0:
            return {"side": "direct", "overshoot_mm": 0.0}
        return {"side": "from above (the last motion is toward home)", "overshoot_mm": self.approach_mm}

    @property
    def homed(self) -> bool:
        """True once the device has a reference position (no WR flag when last asked)."""
        return self._guard.homed

    def check_homed(self) -> bool:
        """Ask the device now whether it has a reference position (warning flag WR absent) and
        return that; a reference lost since homing raises :class:`StageReferenceLost`."""
        flags = self.warnings()
        self._guard.check_reference(flags, strict=False)
        self._guard.homed = "WR" not in flags
        return self._guard.homed

    def home_sensor_triggered(self) -> bool | None:
        """``get limit.home.triggered``: whether a ``home`` found the home sensor since power-up
        (None when the device does not know the setting). WR is what decides :attr:`homed`:
        ``set pos`` gives a reference without touching the sensor."""
        try:
            return self.get_setting("limit.home.triggered") not in ("0", "")
        except StageRejected:
            return None

    def _identify(self) -> None:
        try:
            serial = self._axis.get_int("system.serial", axis=0)
        except StageRejected:
            serial = 0  # a device without a serial: its record is keyed 0
        get = put = self._axis.data
        if self.config.restore_leftovers:  # before reading anything as "the original"
            for path, changes in leftover_records(serial):
                self.restored += restore_record(path, changes, get, put, self.url)
        self._changed = ChangedSettings(serial, self.url)
        if self.config.reply_checksums:
            self._changed.change(get, put, "comm.checksum", "1", axis=0)
        found = identify(self._axis.reply, self.axis, self.url, self.profile, self.profile_explicit, serial)
        self.profile, self._units = found.profile, found.units
        knob = found.axis_settings.get("knob.enable")
        if self.config.knob_off and knob not in (None, "0"):
            self._changed.change(get, put, "knob.enable", "0", axis=self.axis, old=knob)
        self._identity = found.identity
        flags = self.warnings()
        self._guard.homed = "WR" not in flags
        self._guard.log_flags(flags, "at open", quiet_all=True)  # a move logs (or raises on) them
        log.info("stage on %s: %s, device %s serial %s firmware %s, %s", self.url, found.identity.name,
                 found.identity.device_id, serial, found.identity.firmware, "homed" if self.homed else "not homed")

    # ----- the line, settings and flags (the axis's, through ZaberAxis) ----------------------------
    @property
    def allow_unhomed(self) -> bool:
        """Moves before homing are not refused."""
        return self._guard.allow_unhomed

    def command(self, text: str, axis: int | None = None, idempotent: bool | None = None) -> zp.Reply:
        """Send one command (to this stage's axis unless ``axis``), return its (joined) reply;
        ``RJ`` raises :class:`StageRejected`. See :class:`mbrig.capture.zaber_link.ZaberLink`."""
        return self._axis.command(text, axis=axis, idempotent=idempotent)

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

    def get_setting(self, name: str, axis: int | None = None) -> str:
        """``get name`` as the device answers it."""
        return self._axis.get_setting(name, axis)

    def get_int(self, name: str, axis: int | None = None) -> int:
        """``get name`` as an integer (:class:`StageError` naming both when it is not one)."""
        return self._axis.get_int(name, axis)

    def set_setting(self, name: str, value: int | str, axis: int | None = None) -> None:
        """``set name value``."""
        self._axis.set_setting(name, value, axis)

    def help(self) -> list[str]:
        """The device's ``help`` text (its ``#`` info lines)."""
        return self._axis.help()

    def warnings(self) -> frozenset[str]:
        """All warning flags now (``warnings`` command)."""
        return self._axis.flags("warnings")

    def clear_warnings(self) -> frozenset[str]:
        """Clear the clearable flags; returns (and logs) the flags as they were."""
        return self._guard.clear()

    def maxspeed_mm_s(self) -> float:
        """``maxspeed`` now, mm/s."""
        return zp.data_to_speed(self.get_int("maxspeed")) * self._units.microstep_mm

    def accel_mm_s2(self) -> float:
        """``accel`` now, mm/s^2."""
        return zp.data_to_accel(self.get_int("accel")) * self._units.microstep_mm

    def approach_speed_mm_s(self) -> float | None:
        """``limit.approach.maxspeed`` as read at open, mm/s (None: the device lacks it)."""
        steps = self._units.approach_steps_s
        return None if steps is None else steps * self._units.microstep_mm

    def set_maxspeed_mm_s(self, speed_mm_s: float) -> None:
        """Set ``maxspeed`` (0 < speed <= the profile's maximum); later moves and timeouts use it."""
        if not (math.isfinite(speed_mm_s) and 0 < speed_mm_s <= self.profile.max_speed_mm_s):
            raise OutOfRange(f"speed {fmt_mm(speed_mm_s)} mm/s is outside 0..{self.profile.max_speed_mm_s} mm/s "
                             f"for {self.profile.name}")
        data = max(1, zp.speed_to_data(speed_mm_s / self._units.microstep_mm))
        self.set_setting("maxspeed", data)
        self._units.vmax_steps = zp.data_to_speed(data)

    def set_accel_mm_s2(self, accel_mm_s2: float) -> None:
        """Set ``accel`` (> 0); later moves and timeouts use it."""
        if not (math.isfinite(accel_mm_s2) and accel_mm_s2 > 0):
            raise OutOfRange(f"acceleration {fmt_mm(accel_mm_s2)} mm/s^2 must be > 0")
        data = max(1, zp.accel_to_data(accel_mm_s2 / self._units.microstep_mm))
        self.set_setting("accel", data)
        self._units.amax_steps = zp.data_to_accel(data)

    # ----- motion -------------------------------------------------------------------------------
    def position_mm(self) -> float:
        reply = self.command("get pos")
        if reply.flag == "WR" and self._guard.homed:
            self._guard.check_reference(frozenset({"WR"}), strict=False)
        return parse_int(reply.data, "pos", "get pos", self.url) * self._units.microstep_mm

    def home(self, timeout_s: float | None = None) -> None:
        """Find the home sensor (position 0) and wait until IDLE there. The direction of the
        last motion counts as unknown afterwards (a firmware 6 ``home`` backs off from the
        sensor), so the next target gets the one-sided approach like every other."""
        self.identity  # noqa: B018
        self._guard.preflight(homing=True)
        timeout = timeout_s if timeout_s is not None else self._home_timeout()
        self._start_motion("home", PendingMove("home", None, timeout, homing=True))
        self.wait_idle(timeout)

    def move_to(self, position_mm: float, wait: bool = True) -> None:
        """Move to ``position_mm``, by default from above: a target below the carriage is
        approached directly, one above it via ``target + approach_mm`` (see :attr:`approach`).
        With ``wait=False`` the first leg starts and :meth:`wait_idle` runs the second one: call
        it (as the capture engine does), or the carriage stays at the overshoot point."""
        steps = self._check_target(position_mm)
        self._guard.preflight()
        current = self.get_int("pos")
        via = self._approach_via(current, steps)
        first = steps if via is None else via
        pending = PendingMove(f"move to {fmt_mm(position_mm)} mm", first, self._move_timeout(abs(first - current)),
                              start_steps=current, then_steps=None if via is None else steps)
        self._start_motion(f"move abs {first}", pending)
        if wait:
            self.wait_idle()

    def move_by(self, delta_mm: float, wait: bool = True) -> None:
        if isinstance(delta_mm, bool) or not isinstance(delta_mm, (int, float)) or not math.isfinite(delta_mm):
            raise OutOfRange(f"relative move {delta_mm!r} mm is not a finite number")
        if not self._guard.homed and not self.allow_unhomed:
            self._guard.check_reference(self.warnings())
        self.move_to(self.position_mm() + float(delta_mm), wait=wait)

    def wait_idle(self, timeout_s: float | None = None) -> None:
        """Poll until IDLE; then raise on fault flags (and if a move stopped short of its target);
        a one-sided approach's second leg starts here. Any exception (Ctrl-C included) while
        waiting sends ``stop`` first."""
        try:
            while True:
                pending = self._pending
                self._poll_idle(pending, timeout_s)
                following = self._finish(pending)
                if following is None:
                    return
                timeout_s = None
                self._start_motion(f"move abs {following.target_steps}", following)
        except BaseException:
            self._stop_quietly()
            raise

    def _poll_idle(self, pending: PendingMove | None, timeout_s: float | None) -> None:
        timeout = timeout_s if timeout_s is not None else (pending.timeout_s if pending else 10.0 / self.time_scale + 1)
        deadline = time.monotonic() + timeout
        while True:
            reply = self.command("")
            if zf.is_fault(reply.flag) or not reply.busy:
                return
            if time.monotonic() > deadline:
                what = pending.what if pending else "the current move"
                raise StageTimeout(f"stage on {self.url} still BUSY {timeout:.1f} s into {what}: "
                                   "stopped it; check for an obstruction or raise the timeout")
            time.sleep(self.config.poll_interval_s)

    def stop(self) -> None:
        """Decelerate to a stop and wait until IDLE."""
        self._pending = None
        self._last_dir = 0
        self.command("stop", idempotent=True)
        deadline = time.monotonic() + self._move_timeout(self._units.vmax_steps ** 2 / (2 * self._units.amax_steps)) + 1.0
        while self.command("").busy:
            if time.monotonic() > deadline:
                raise StageTimeout(f"stage on {self.url} did not stop in time: use estop or power it off")
            time.sleep(self.config.poll_interval_s)

    def estop(self) -> None:
        """Stop at once, ignoring the deceleration (use sparingly)."""
        self._pending = None
        self._last_dir = 0
        self.command("estop", idempotent=True)

    # ----- motion helpers ------------------------------------------------------------------------
    def _check_target(self, position_mm: float) -> int:
        """``position_mm`` in microsteps; :class:`OutOfRange` (nothing sent) outside the limits."""
        if isinstance(position_mm, bool) or not isinstance(position_mm, (int, float)) or not math.isfinite(position_mm):
            raise OutOfRange(f"target {position_mm!r} mm is not a finite number")
        lim = self.limits
        eps = 1e-9
        if not lim.min_mm - eps <= position_mm <= lim.max_mm + eps:
            source = "soft limits" if self.soft_limits_mm else "device limits"
            raise OutOfRange(f"target {fmt_mm(position_mm)} mm is outside the {source} {lim.min_mm:.3f}..{lim.max_mm:.3f} "
                             f"mm of the stage on {self.url}; nothing was sent")
        return self._units.to_steps(position_mm)

    def _approach_via(self, current: int, target: int) -> int | None:
        """The first leg of the one-sided approach to ``target`` (None: straight there)."""
        return approach_via(current, target, overshoot_mm=self.approach_mm, last_dir=self._last_dir,
                            max_mm=self.limits.max_mm, units=self._units, url=self.url)

    def _move_timeout(self, distance_steps: float, vmax: float | None = None) -> float:
        """How long a move of ``distance_steps`` may take here (this clock, this reply timeout)."""
        return self._units.move_timeout(distance_steps, self.time_scale, self.reply_timeout_s, vmax)

    def _home_timeout(self) -> float:
        """How long homing from the far end may take."""
        return self._units.home_timeout(self.time_scale, self.reply_timeout_s)

    def _start_motion(self, text: str, pending: PendingMove) -> None:
        if self._pending is not None and self.command("").busy:
            self.stop()  # an unwaited move is still going: end it before starting another
            self._guard.preflight(homing=pending.homing)  # that stop set NI: clear it (and check the rest) first
        self._pending = None
        try:
            self.command(text, idempotent=False)
        except StageRejected:
            raise
        except BaseException:
            self._stop_quietly()  # the move may have started even though its reply was lost
            raise
        self._pending = pending

    def _finish(self, pending: PendingMove | None) -> PendingMove | None:
        """Check how a leg ended (flags, the reference, the position); return the second leg
        of a one-sided approach, if any."""
        self._pending = None
        flags = self.warnings()
        bad = sorted((f for f in flags if is_stopping(f)), key=zf.flag_priority)
        what = pending.what if pending else "the move"
        if bad:
            flag = bad[0]
            self._last_dir = 0
            at = self.position_mm() if "WR" not in flags else float("nan")
            where = f"stopped at {fmt_mm(at)} mm" if math.isfinite(at) else "stopped"
            raise StageFault(f"stage on {self.url}: {zf.describe(flag)} ({flag}) during {what}, {where}; "
                             f"{zf.advice(flag)}", flag=flag)
        self._guard.log_flags(frozenset(f for f in flags if f != "WR"), f"after {what}")
        if pending is not None and pending.homing:
            if "WR" in flags:
                raise StageNotHomed(f"stage on {self.url} finished homing without a reference (WR): home it again")
            # The direction is unknown after a home: firmware 6 ends it moving away from home (its
            # back-off), so the first target is approached like every later one (issue 30).
            self._guard.homed, self._last_dir = True, 0
            return None
        self._guard.check_reference(flags, strict=not self.allow_unhomed)
        if pending is None or pending.target_steps is None:
            return None
        steps = self.get_int("pos")
        if abs(steps - pending.target_steps) > 1:
            raise StageFault(f"stage on {self.url} stopped at {fmt_mm(steps * self._units.microstep_mm)} mm, not at the target "
                             f"of {what}, with no fault flag: check the load, then home it again", flag="")
        if pending.start_steps is not None and pending.target_steps != pending.start_steps:
            self._last_dir = 1 if pending.target_steps > pending.start_steps else -1
        if pending.then_steps is None:
            return None
        return PendingMove(pending.what, pending.then_steps, self._move_timeout(abs(pending.then_steps - steps)),
                           start_steps=steps)

    def _stop_quietly(self) -> None:
        """Send ``stop`` while another error is on its way; after a dropped line, reopen the port
        once for it (a TCP link or a re-plugged adapter may come back)."""
        try:
            if self._link.broken:
                with self._link.reopened():
                    self.stop()
            else:
                self.stop()
        except BaseException as exc:  # noqa: BLE001 - already handling another error
            log.info("could not stop the stage on %s: %s", self.url, exc)
