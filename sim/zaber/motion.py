"""Trapezoidal motion profiles for the simulated Zaber axis (pure functions, no I/O).

Positions are in microsteps, velocities in microsteps/s, accelerations in microsteps/s^2,
times in (simulated) seconds. A plan is a sequence of constant-acceleration phases
``(duration_s, accel)`` starting from ``(x0, v0)``; it may start while moving (a new target
during a move) and then first decelerates if it must.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from mbrig.capture.zaber_protocol import move_time_s  # re-exported: the driver needs it without the simulator

__all__ = ["Motion", "plan_phases", "stop_phases", "move_time_s"]

_EPS = 1e-9


def plan_phases(x0: float, v0: float, target: float, vmax: float, amax: float) -> list[tuple[float, float]]:
    """Phases taking the carriage from ``(x0, v0)`` to rest at ``target``."""
    if vmax <= 0 or amax <= 0:
        raise ValueError("vmax and amax must be > 0")
    phases: list[tuple[float, float]] = []
    x, v = x0, v0
    d = target - x
    if abs(v) > _EPS and (v * d <= 0 or v * v / (2 * amax) > abs(d) + _EPS):
        # moving away from the target or too fast to stop before it: stop first
        t = abs(v) / amax
        a = -math.copysign(amax, v)
        phases.append((t, a))
        x += v * t + 0.5 * a * t * t
        v = 0.0
        d = target - x
    if abs(d) < _EPS:
        return phases
    s = 1.0 if d > 0 else -1.0
    u, dist = abs(v), abs(d)
    if u > vmax:  # maxspeed was lowered during the move: slow down to it first
        t = (u - vmax) / amax
        phases.append((t, -s * amax))
        dist -= u * t - 0.5 * amax * t * t
        u = vmax
    dist = max(dist, 0.0)
    peak = math.sqrt((2 * amax * dist + u * u) / 2)
    if peak <= vmax:
        phases += [((peak - u) / amax, s * amax), (peak / amax, -s * amax)]
    else:
        d_acc = (vmax * vmax - u * u) / (2 * amax)
        d_dec = vmax * vmax / (2 * amax)
        cruise = max(dist - d_acc - d_dec, 0.0) / vmax
        phases += [((vmax - u) / amax, s * amax), (cruise, 0.0), (vmax / amax, -s * amax)]
    return [(t, a) for t, a in phases if t > 0]


def stop_phases(v0: float, amax: float) -> list[tuple[float, float]]:
    """Decelerate from ``v0`` to rest."""
    if abs(v0) < _EPS:
        return []
    return [(abs(v0) / amax, -math.copysign(amax, v0))]


@dataclass(frozen=True)
class Motion:
    """One planned motion: from ``(x0, v0)`` at time ``t0`` through ``phases`` to ``target``."""

    t0: float
    x0: float
    v0: float
    phases: tuple[tuple[float, float], ...]
    target: float
    kind: str = "move"  # "move", "home" or "stop"
    end_flag: str = ""  # a flag set when it ends (WL: ran into the physical end unhomed)

    @property
    def duration(self) -> float:
        return sum(t for t, _ in self.phases)

    @property
    def end(self) -> float:
        return self.t0 + self.duration

    def state_at(self, t: float) -> tuple[float, float]:
        """(position, velocity) at time ``t``; at or after the end: (target, 0)."""
        if t >= self.end:
            return self.target, 0.0
        x, v = self.x0, self.v0
        remaining = max(t - self.t0, 0.0)
        for dt, a in self.phases:
            step = min(dt, remaining)
            x += v * step + 0.5 * a * step * step
            v += a * step
            remaining -= step
            if remaining <= 0:
                break
        return x, v
