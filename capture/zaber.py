"""The Zaber ASCII stage driver over pyserial (``/dev/ttyUSB0``, a pty path, ``socket://HOST:PORT``).

    from mbrig.capture.zaber import ZaberStage, A_LSQ600D
    with ZaberStage("/dev/ttyUSB0", profile=A_LSQ600D, soft_limits_mm=(0, 50)) as stage:
        stage.home()
        stage.move_to(10.0)           # waits until IDLE, raises on any fault flag
        print(stage.position_mm())

Safety: every target is checked against the device limits and the rig's soft limits before
anything is sent (:class:`OutOfRange`); moves are refused until the stage is homed unless
``allow_unhomed``; Ctrl-C or any exception while waiting for a move sends ``stop``; fault
flags and warnings raise :class:`StageFault` naming the flag and what to do. A reply timeout
retries idempotent queries (``get``, the empty status command, ``warnings``) and never a move.

The line itself (message IDs, reply matching, alerts, continuations, retries, a dropped line)
is :class:`mbrig.capture.zaber_link.ZaberLink`; the stage profiles (units) are in
:mod:`mbrig.capture.zaber_profile`; both are re-exported here.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass
from types import TracebackType

from mbrig.capture import zaber_protocol as zp
from mbrig.capture.errors import OutOfRange, StageError, StageFault, StageNotHomed, StageRejected, StageTimeout
from mbrig.capture.stage import StageIdentity, StageLimits
from mbrig.capture.zaber_link import ZaberLink
from mbrig.capture.zaber_profile import A_LSQ600D, StageProfile
from mbrig.errors import UsageError

__all__ = ["ZaberStage", "ZaberLink", "StageProfile", "A_LSQ600D", "STOPPING_FLAGS"]

log = logging.getLogger(__name__)

# Flags that end a move with an error (faults, unexpected limit, interrupted).
STOPPING_FLAGS = frozenset(zp.FAULT_FLAGS | {"WL", "NI"})


@dataclass
class _PendingMove:
    what: str  # "move to 10.000 mm", "home"
    target_steps: int | None
    timeout_s: float
    homing: bool = False


class ZaberStage:
    """One axis of a Zaber ASCII device; implements :class:`mbrig.capture.stage.Stage`."""

    def __init__(self, url: str, profile: StageProfile = A_LSQ600D, soft_limits_mm: tuple[float, float] | None = None,
                 allow_unhomed: bool = False, device: int = 1, axis: int = 1, reply_timeout_s: float = 0.5,
                 time_scale: float = 1.0, retries: int = 2, baudrate: int = 115200, reply_checksums: bool = True,
                 poll_interval_s: float = 0.01) -> None:
        if not 1 <= device <= 99:
            raise UsageError(f"stage device address {device} must be 1-99")
        if not 1 <= axis <= 9:
            raise UsageError(f"stage axis {axis} must be 1-9")
        if not reply_timeout_s > 0 or not time_scale > 0 or retries < 0:
            raise UsageError("reply_timeout_s and time_scale must be > 0, retries >= 0")
        if soft_limits_mm is not None:
            lo, hi = (float(v) for v in soft_limits_mm)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise UsageError(f"soft limits {soft_limits_mm!r} must be two finite numbers, low < high (mm)")
            soft_limits_mm = (lo, hi)
        self.url = url
        self.profile = profile
        self.soft_limits_mm = soft_limits_mm
        self.allow_unhomed = allow_unhomed
        self.device = device
        self.axis = axis
        self.time_scale = float(time_scale)
        self.baudrate = baudrate
        self.reply_checksums = reply_checksums
        self.poll_interval_s = poll_interval_s
        self._link = ZaberLink(url, device=device, reply_timeout_s=reply_timeout_s, retries=retries, baudrate=baudrate)
        self._identity: StageIdentity | None = None
        self._ustep_mm = profile.microstep_mm
        self._dev_limits_steps = (0, profile.travel_microsteps())
        self._vmax_steps = profile.default_maxspeed_mm_s / profile.microstep_mm
        self._amax_steps = profile.default_accel_mm_s2 / profile.microstep_mm
        self._homed = False
        self._pending: _PendingMove | None = None

    # ----- open / close -----------------------------------------------------------------------
    def open(self) -> "ZaberStage":
        """Open the port, flush stale input, enable reply checksums and identify the device."""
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
        """Release the port (a move in progress goes on; use stop() first to halt it)."""
        self._link.close()

    def __enter__(self) -> "ZaberStage":
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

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
        lo, hi = (s * self._ustep_mm for s in self._dev_limits_steps)
        if self.soft_limits_mm is not None:
            lo, hi = max(lo, self.soft_limits_mm[0]), min(hi, self.soft_limits_mm[1])
        return StageLimits(lo, hi)

    @property
    def microstep_mm(self) -> float:
        return self._ustep_mm

    @property
    def homed(self) -> bool:
        """True once the device has a reference position (no WR flag when last asked)."""
        return self._homed

    def check_homed(self) -> bool:
        """Ask the device now whether it has a reference position (warning flag WR absent) and
        return that; capture sessions call it before their first scene."""
        self._homed = "WR" not in self.warnings()
        return self._homed

    def home_sensor_triggered(self) -> bool | None:
        """``get limit.home.triggered``: whether a ``home`` found the home sensor since power-up
        (None when the device does not know the setting). WR is what decides :attr:`homed`:
        ``set pos`` gives a reference without touching the sensor."""
        try:
            return self.get_setting("limit.home.triggered") not in ("0", "")
        except StageRejected:
            return None

    def _identify(self) -> None:
        if self.reply_checksums:
            try:
                self.command("set comm.checksum 1", axis=0)
            except StageRejected:
                log.info("device on %s does not take comm.checksum; replies unchecked", self.url)
        dev = self._get_many(["deviceid", "system.serial", "version", "version.build"], axis=0)
        ax = self._get_many(["resolution", "peripheralid", "peripheral.serial", "limit.min", "limit.max",
                             "maxspeed", "accel"], axis=self.axis)
        resolution = int(ax.get("resolution") or self.profile.default_resolution)
        self._ustep_mm = self.profile.microstep_mm_at(resolution)
        self._dev_limits_steps = (int(ax["limit.min"]), int(ax["limit.max"]))
        self._vmax_steps = zp.data_to_speed(int(ax["maxspeed"]))
        self._amax_steps = zp.data_to_accel(int(ax["accel"]))
        travel = self._dev_limits_steps[1] * self._ustep_mm
        if abs(travel - self.profile.travel_mm) > 0.01 * self.profile.travel_mm:
            log.warning("stage on %s reports %.1f mm of travel, profile %s says %.1f mm: check the profile",
                        self.url, travel, self.profile.name, self.profile.travel_mm)
        extra = {k: v for k, v in {**dev, **ax}.items() if v is not None}
        extra["url"] = self.url
        self._identity = StageIdentity(
            device_id=int(dev["deviceid"]), serial=int(dev.get("system.serial") or 0),
            firmware=f"{dev['version']}" + (f" build {dev['version.build']}" if dev.get("version.build") else ""),
            peripheral_id=int(ax.get("peripheralid") or 0), peripheral_serial=int(ax.get("peripheral.serial") or 0),
            name=self.profile.name, microstep_mm=self._ustep_mm, extra=extra)
        self._homed = "WR" not in self.warnings()
        log.info("stage on %s: device %s serial %s firmware %s, %s", self.url, self._identity.device_id,
                 self._identity.serial, self._identity.firmware, "homed" if self._homed else "not homed")

    def _get_many(self, names: list[str], axis: int) -> dict[str, str | None]:
        """Several settings in one ``get`` (one at a time if the device refuses the list)."""
        try:
            values = self.command("get " + " ".join(names), axis=axis).data.split()
            if len(values) == len(names):
                return dict(zip(names, values))
        except StageRejected:
            pass
        out: dict[str, str | None] = {}
        for name in names:
            try:
                out[name] = self.command(f"get {name}", axis=axis).data
            except StageRejected:
                out[name] = None
        for required in ("deviceid", "version", "limit.min", "limit.max", "maxspeed", "accel"):
            if required in out and out[required] is None:
                raise StageError(f"device on {self.url} does not report `{required}`: is it a Zaber ASCII device?")
        return out

    # ----- settings -----------------------------------------------------------------------------
    def get_setting(self, name: str, axis: int | None = None) -> str:
        return self.command(f"get {name}", axis=axis).data

    def set_setting(self, name: str, value: int | str, axis: int | None = None) -> None:
        self.command(f"set {name} {value}", axis=axis)

    def maxspeed_mm_s(self) -> float:
        return zp.data_to_speed(int(self.get_setting("maxspeed"))) * self._ustep_mm

    def accel_mm_s2(self) -> float:
        return zp.data_to_accel(int(self.get_setting("accel"))) * self._ustep_mm

    def set_maxspeed_mm_s(self, speed_mm_s: float) -> None:
        if not (math.isfinite(speed_mm_s) and 0 < speed_mm_s <= self.profile.max_speed_mm_s):
            raise OutOfRange(f"speed {speed_mm_s} mm/s is outside 0..{self.profile.max_speed_mm_s} mm/s "
                             f"for {self.profile.name}")
        data = max(1, zp.speed_to_data(speed_mm_s / self._ustep_mm))
        self.set_setting("maxspeed", data)
        self._vmax_steps = zp.data_to_speed(data)

    def set_accel_mm_s2(self, accel_mm_s2: float) -> None:
        if not (math.isfinite(accel_mm_s2) and accel_mm_s2 > 0):
            raise OutOfRange(f"acceleration {accel_mm_s2} mm/s^2 must be > 0")
        data = max(1, zp.accel_to_data(accel_mm_s2 / self._ustep_mm))
        self.set_setting("accel", data)
        self._amax_steps = zp.data_to_accel(data)

    def warnings(self) -> frozenset[str]:
        """All warning flags now (``warnings`` command)."""
        return frozenset(self.command("warnings").data.split()[1:])

    def clear_warnings(self) -> frozenset[str]:
        """Clear the clearable flags; returns the flags as they were."""
        return frozenset(self.command("warnings clear").data.split()[1:])

    def help(self) -> list[str]:
        """The device's ``help`` text (its ``#`` info lines)."""
        _, info = self._link.exchange("help", axis=0, idempotent=True, collect_info=True)
        return info

    # ----- motion -------------------------------------------------------------------------------
    def position_mm(self) -> float:
        return int(self.get_setting("pos")) * self._ustep_mm

    def home(self, timeout_s: float | None = None) -> None:
        """Find the home sensor (position 0) and wait until IDLE there."""
        self.identity  # noqa: B018
        travel = (self._dev_limits_steps[1] - self._dev_limits_steps[0])
        timeout = timeout_s if timeout_s is not None else self._move_timeout(travel) + 2.0
        self._start_motion("home", _PendingMove("home", None, timeout, homing=True))
        self.wait_idle(timeout)

    def move_to(self, position_mm: float, wait: bool = True) -> None:
        steps = self._check_target(position_mm)
        self._require_homed()
        distance = abs(steps - int(self.get_setting("pos")))
        pending = _PendingMove(f"move to {position_mm:.3f} mm", steps, self._move_timeout(distance))
        self._start_motion(f"move abs {steps}", pending)
        if wait:
            self.wait_idle()

    def move_by(self, delta_mm: float, wait: bool = True) -> None:
        if not isinstance(delta_mm, (int, float)) or not math.isfinite(delta_mm):
            raise OutOfRange(f"relative move {delta_mm!r} mm is not a finite number")
        self._require_homed()
        self.move_to(self.position_mm() + float(delta_mm), wait=wait)

    def wait_idle(self, timeout_s: float | None = None) -> None:
        """Poll until IDLE; then raise on fault flags (and if a move stopped short of its target).
        Any exception (Ctrl-C included) while waiting sends ``stop`` first."""
        pending = self._pending
        timeout = timeout_s if timeout_s is not None else (pending.timeout_s if pending else 10.0 / self.time_scale + 1)
        deadline = time.monotonic() + timeout
        try:
            while True:
                reply = self.command("")
                if reply.flag in zp.FAULT_FLAGS or not reply.busy:
                    break
                if time.monotonic() > deadline:
                    what = pending.what if pending else "the current move"
                    raise StageTimeout(f"stage on {self.url} still BUSY {timeout:.1f} s into {what}: "
                                       "stopped it; check for an obstruction or raise the timeout")
                time.sleep(self.poll_interval_s)
            self._finish(pending)
        except BaseException:
            self._stop_quietly()
            raise

    def stop(self) -> None:
        """Decelerate to a stop and wait until IDLE."""
        self._pending = None
        self.command("stop", idempotent=True)
        deadline = time.monotonic() + self._move_timeout(self._vmax_steps ** 2 / (2 * self._amax_steps)) + 1.0
        while self.command("").busy:
            if time.monotonic() > deadline:
                raise StageTimeout(f"stage on {self.url} did not stop in time: use estop or power it off")
            time.sleep(self.poll_interval_s)

    def estop(self) -> None:
        """Stop at once, ignoring the deceleration (use sparingly)."""
        self._pending = None
        self.command("estop", idempotent=True)

    # ----- motion helpers ------------------------------------------------------------------------
    def _check_target(self, position_mm: float) -> int:
        if isinstance(position_mm, bool) or not isinstance(position_mm, (int, float)) or not math.isfinite(position_mm):
            raise OutOfRange(f"target {position_mm!r} mm is not a finite number")
        lim = self.limits
        eps = 1e-9
        if not lim.min_mm - eps <= position_mm <= lim.max_mm + eps:
            source = "soft limits" if self.soft_limits_mm else "device limits"
            raise OutOfRange(f"target {position_mm:.3f} mm is outside the {source} {lim.min_mm:.3f}..{lim.max_mm:.3f} mm "
                             f"of the stage on {self.url}; nothing was sent")
        steps = int(round(position_mm / self._ustep_mm))
        lo, hi = self._dev_limits_steps
        return min(max(steps, lo), hi)

    def _require_homed(self) -> None:
        if self._homed or self.allow_unhomed:
            return
        if "WR" in self.warnings():
            raise StageNotHomed(f"stage on {self.url} is not homed (WR: no reference position): run "
                                f"`mbrig stage home --port {self.url}` first")
        self._homed = True

    def _move_timeout(self, distance_steps: float) -> float:
        t = zp.move_time_s(distance_steps, self._vmax_steps, self._amax_steps)
        return (1.5 * t + 0.5) / self.time_scale + 4 * self.reply_timeout_s + 1.0

    def _start_motion(self, text: str, pending: _PendingMove) -> None:
        if self._pending is not None and self.command("").busy:
            self.stop()  # an unwaited move is still going: end it before starting another
        self._pending = None
        self.clear_warnings()
        try:
            self.command(text, idempotent=False)
        except StageRejected:
            raise
        except BaseException:
            self._stop_quietly()  # the move may have started even though its reply was lost
            raise
        self._pending = pending

    def _finish(self, pending: _PendingMove | None) -> None:
        self._pending = None
        flags = self.warnings()
        bad = sorted(flags & STOPPING_FLAGS, key=zp.flag_priority)
        what = pending.what if pending else "the move"
        if bad:
            flag = bad[0]
            desc, advice = zp.FLAG_INFO[flag]
            at = self.position_mm()
            raise StageFault(f"stage on {self.url}: {desc} ({flag}) during {what}, stopped at {at:.3f} mm; {advice}",
                             flag=flag)
        if pending is not None and pending.homing:
            if "WR" in flags:
                raise StageNotHomed(f"stage on {self.url} finished homing without a reference (WR): home it again")
            self._homed = True
        if pending is not None and pending.target_steps is not None:
            steps = int(self.get_setting("pos"))
            if abs(steps - pending.target_steps) > 1:
                raise StageFault(f"stage on {self.url} stopped at {steps * self._ustep_mm:.3f} mm, not at the target "
                                 f"of {what}, with no fault flag: check the load, then home it again", flag="")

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
            log.warning("could not stop the stage on %s: %s", self.url, exc)

    # ----- the wire -----------------------------------------------------------------------------------
    def command(self, text: str, axis: int | None = None, idempotent: bool | None = None) -> zp.Reply:
        """Send one command (to this stage's axis unless ``axis``), return its (joined) reply;
        ``RJ`` raises :class:`StageRejected`. See :class:`mbrig.capture.zaber_link.ZaberLink`."""
        return self._link.command(text, axis=self.axis if axis is None else axis, idempotent=idempotent)
