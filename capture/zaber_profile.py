"""Stage profiles: what mbrig needs to know about a Zaber stage model to convert units.

Re-exported by :mod:`mbrig.capture.zaber` (``from mbrig.capture.zaber import StageProfile,
A_LSQ600D``); kept in its own module so the simulator can use it without the driver.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["StageProfile", "A_LSQ600D", "PROFILES", "FULL_STEPS_PER_REV", "TRAVEL_TOLERANCE", "profile_by_name",
           "profile_for_device_id", "lead_mm"]

#: Full steps per motor revolution the lead arithmetic assumes (a 1.8 degree stepper; unverified
#: for each Zaber stage: docs/stage.md).
FULL_STEPS_PER_REV = 200
#: limit.max x microstep must be within this fraction of the profile's travel.
TRAVEL_TOLERANCE = 0.01


def lead_mm(microstep_mm: float, resolution: int) -> float:
    """The lead screw (mm per revolution) a microstep implies at ``resolution`` microsteps per
    full step and :data:`FULL_STEPS_PER_REV` full steps per revolution."""
    return microstep_mm * resolution * FULL_STEPS_PER_REV


@dataclass(frozen=True)
class StageProfile:
    """A Zaber stage model.

    ``microstep_mm`` is the microstep size at ``default_resolution`` (microsteps per full
    step); when a device reports another ``resolution`` the driver scales it. It is a
    catalogue value: check it against your unit's datasheet and override it in the rig
    config (``profile.with_microstep(...)``); the stage calibration measures the true scale.
    """

    name: str
    travel_mm: float
    microstep_mm: float
    default_resolution: int = 64
    default_maxspeed_mm_s: float = 50.0
    default_accel_mm_s2: float = 300.0
    max_speed_mm_s: float = 100.0
    #: ``device.id`` (firmware 7) / ``deviceid`` (firmware 6) values this model reports.
    device_ids: tuple[int, ...] = ()
    #: One-sided approach: overshoot past the target by this much, then come back (mm).
    approach_overshoot_mm: float = 0.5
    #: Where ``microstep_mm`` came from (``mbrig stage info`` prints it).
    microstep_source: str = "profile (catalogue value, unverified)"

    def __post_init__(self) -> None:
        if not self.travel_mm > 0 or not self.microstep_mm > 0 or self.default_resolution <= 0:
            raise ValueError(f"stage profile {self.name!r}: travel, microstep and resolution must be > 0")
        if not self.approach_overshoot_mm >= 0:
            raise ValueError(f"stage profile {self.name!r}: approach_overshoot_mm must be >= 0")

    def microstep_mm_at(self, resolution: int) -> float:
        """Microstep size, mm, when the device's ``resolution`` setting is ``resolution``."""
        if resolution <= 0:
            raise ValueError(f"resolution {resolution} must be > 0")
        return self.microstep_mm * self.default_resolution / resolution

    def travel_microsteps(self, resolution: int | None = None) -> int:
        res = self.default_resolution if resolution is None else resolution
        return int(round(self.travel_mm / self.microstep_mm_at(res)))

    def with_microstep(self, microstep_mm: float, source: str = "given (--microstep-mm or the rig config)"
                       ) -> "StageProfile":
        """The same model with a measured/overridden microstep size (mm at default resolution);
        ``source`` says where it came from."""
        return dataclasses.replace(self, microstep_mm=float(microstep_mm), microstep_source=source)

    def with_lead(self, lead: float) -> "StageProfile":
        """The same model with a lead screw of ``lead`` mm per revolution (microstep = lead /
        (:data:`FULL_STEPS_PER_REV` x ``default_resolution``); the travel stays)."""
        if not lead > 0:
            raise ValueError(f"lead {lead!r} mm must be > 0")
        return self.with_microstep(lead / (FULL_STEPS_PER_REV * self.default_resolution),
                                   source=f"a {lead:g} mm lead ({FULL_STEPS_PER_REV} steps/rev x {self.default_resolution})")

    def implied_microstep_mm(self, limit_max: int) -> float:
        """The microstep (mm, at the device's resolution) for which ``limit_max`` microsteps are
        this model's travel."""
        if limit_max <= 0:
            raise ValueError(f"limit.max {limit_max} must be > 0")
        return self.travel_mm / limit_max

    def travel_fits(self, limit_max: int, resolution: int) -> bool:
        """``limit_max`` microsteps of this profile's microstep at ``resolution`` are its travel
        within :data:`TRAVEL_TOLERANCE`."""
        travel = limit_max * self.microstep_mm_at(resolution)
        return abs(travel - self.travel_mm) <= TRAVEL_TOLERANCE * self.travel_mm


# Zaber A-LSQ600D: 600 mm travel, 6.35 mm lead screw ("D"), 200 full steps/rev, 64 microsteps
# per step -> 6.35 / 12800 mm = 0.49609375 um per microstep (catalogue value; check yours).
A_LSQ600D = StageProfile(
    name="A-LSQ600D",
    travel_mm=600.0,
    microstep_mm=0.49609375e-3,
    default_resolution=64,
    default_maxspeed_mm_s=50.0,
    default_accel_mm_s2=300.0,
    max_speed_mm_s=100.0,
    device_ids=(20053,),  # one open-source device table's value, UNVERIFIED: check `mbrig stage info`
    approach_overshoot_mm=0.5,  # mbrig's choice, larger than a lead screw's backlash (unverified spec)
)

#: The profiles mbrig knows, by name (``--profile NAME``).
PROFILES: dict[str, StageProfile] = {A_LSQ600D.name: A_LSQ600D}


def profile_by_name(name: str) -> StageProfile:
    """The profile called ``name`` (case-insensitive); ``KeyError`` naming the known ones."""
    for key, profile in PROFILES.items():
        if key.lower() == name.lower():
            return profile
    raise KeyError(f"unknown stage profile {name!r}: known are {', '.join(PROFILES)}")


def profile_for_device_id(device_id: int) -> StageProfile | None:
    """The known profile whose model reports ``device_id``, or None."""
    for profile in PROFILES.values():
        if device_id in profile.device_ids:
            return profile
    return None
