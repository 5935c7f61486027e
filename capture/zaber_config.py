"""What a Zaber stage is opened with: :class:`LinkConfig` (the serial line) inside
:class:`ZaberConfig` (the axis, its profile, its limits and what the driver changes on open).

The one place of their defaults and checks::

    from mbrig.capture.zaber import ZaberStage
    from mbrig.capture.zaber_config import LinkConfig, ZaberConfig
    cfg = ZaberConfig(soft_limits_mm=(0.0, 20.0), link=LinkConfig(reply_timeout_s=1.0))
    with ZaberStage("/dev/ttyUSB0", cfg) as stage: ...

A bad value is a :class:`~mbrig.errors.UsageError` when the :class:`ZaberConfig` is built,
before any port is opened. The command line (``mbrig stage``, ``mbrig capture``) maps its flags onto these fields.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from mbrig.capture.zaber_profile import StageProfile
from mbrig.errors import UsageError

__all__ = ["LinkConfig", "ZaberConfig"]


@dataclass(frozen=True)
class LinkConfig:
    """The serial line to one Zaber device: its address on the daisy chain (1-99), the seconds
    to wait for each reply, the resends of an idempotent query after a reply timeout, the baud
    rate. Checked here, so a line opened from Python (:class:`~mbrig.capture.zaber_link.ZaberLink`,
    ``restore_on_port``) is checked as the stage's is."""

    device: int = 1
    reply_timeout_s: float = 0.5
    retries: int = 2
    baudrate: int = 115200

    def __post_init__(self) -> None:
        if isinstance(self.device, bool) or not isinstance(self.device, int) or not 1 <= self.device <= 99:
            raise UsageError(f"stage device address {self.device!r} must be 1-99")
        if not (isinstance(self.reply_timeout_s, (int, float)) and math.isfinite(self.reply_timeout_s)
                and self.reply_timeout_s > 0):
            raise UsageError(f"stage reply timeout {self.reply_timeout_s!r} s must be a finite number > 0")
        if isinstance(self.retries, bool) or not isinstance(self.retries, int) or self.retries < 0:
            raise UsageError(f"stage retries {self.retries!r} must be a whole number >= 0")
        if isinstance(self.baudrate, bool) or not isinstance(self.baudrate, int) or self.baudrate <= 0:
            raise UsageError(f"stage baud rate {self.baudrate!r} must be a whole number > 0")


@dataclass(frozen=True)
class ZaberConfig:
    """One axis of a Zaber ASCII device, as :class:`~mbrig.capture.zaber.ZaberStage` opens it.

    ``profile``: None picks the profile from the device ID and refuses an unknown one; a profile
    given here is used whatever the device ID says. ``soft_limits_mm``: the rig's travel (low,
    high), intersected with the device's. ``allow_unhomed``: moves before homing. ``axis``: 1-9.
    ``approach_mm``: the one-sided approach's overshoot (None: the profile's; 0: straight to each
    target). ``reply_checksums``: turn ``comm.checksum`` on while the port is open. ``knob_off``:
    disable the knob while the port is open. ``restore_leftovers``: on open, put back what an
    mbrig that did not close cleanly left changed (False leaves it to ``restore_settings``).
    ``poll_interval_s``: the pause between status polls while a move runs."""

    profile: StageProfile | None = None
    soft_limits_mm: tuple[float, float] | None = None
    allow_unhomed: bool = False
    axis: int = 1
    approach_mm: float | None = None
    reply_checksums: bool = True
    knob_off: bool = True
    restore_leftovers: bool = True
    poll_interval_s: float = 0.01
    link: LinkConfig = field(default_factory=LinkConfig)

    def __post_init__(self) -> None:
        if not 1 <= self.axis <= 9:
            raise UsageError(f"stage axis {self.axis} must be 1-9")
        if self.approach_mm is not None and not (math.isfinite(self.approach_mm) and 0 <= self.approach_mm <= 50):
            raise UsageError(f"approach overshoot {self.approach_mm!r} mm must be 0..50 mm")
        if self.soft_limits_mm is not None:
            lo, hi = (float(v) for v in self.soft_limits_mm)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise UsageError(f"soft limits {self.soft_limits_mm!r} must be two finite numbers, low < high (mm)")
            object.__setattr__(self, "soft_limits_mm", (lo, hi))
