"""The planner's cost model: the expected *time* to fly from a to b, because time (battery) is what a
collection run spends.

The position controller runs one PID per axis at the same time and limits the horizontal command as a
vector, so a leg is a straight line: the horizontal and the vertical parts are flown together and the
leg takes the longer of the two,

    t(a, b) = max(T(|dxy|, v_h, acc), T(|dz|, v_v, acc)) + settle_s,

where T is the time of a trapezoidal speed profile that starts and ends at rest (the drone stops at
every target to capture). The settle time is paid once per target reached.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from collector.control import ControlLimits
from collector.grid import Vec3

DEFAULT_LIMITS = ControlLimits()


@dataclass(frozen=True)
class SpeedProfile:
    """How the drone flies between targets (defaults: a cautious indoor Tello)."""

    horizontal_mps: float = 0.5
    vertical_mps: float = 0.4
    accel_mps2: float = 0.5
    settle_s: float = 2.0  # time to stop oscillating within tolerance before a capture starts

    def __post_init__(self) -> None:
        for name in ("horizontal_mps", "vertical_mps", "accel_mps2"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"SpeedProfile.{name} must be a finite number > 0, got {v!r}")
        if not (isinstance(self.settle_s, (int, float)) and math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValueError(f"SpeedProfile.settle_s must be a finite number >= 0, got {self.settle_s!r}")

    @classmethod
    def for_drone(cls, profile: Any, xy_rc: int = DEFAULT_LIMITS.xy_rc, z_rc: int = DEFAULT_LIMITS.z_rc,
                  accel_mps2: float = 0.5, settle_s: float = 2.0) -> SpeedProfile:
        """Cruise speeds the position controller flies a `DroneProfile` at (its rc limits x speed at rc 100)."""
        return cls(profile.max_horizontal_speed * xy_rc / 100.0, profile.max_vertical_speed * z_rc / 100.0,
                   accel_mps2, settle_s)

    def flight_time(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Flight time (no settle) between points a and b, (..., 3) arrays broadcast together."""
        d = np.asarray(b, float) - np.asarray(a, float)
        th = _trapezoid_time(np.hypot(d[..., 0], d[..., 1]), self.horizontal_mps, self.accel_mps2)
        tv = _trapezoid_time(np.abs(d[..., 2]), self.vertical_mps, self.accel_mps2)
        return np.maximum(th, tv)

    def path_time(self, waypoints: list[Vec3]) -> float:
        """Flight time along a waypoint list, stopping at each waypoint (conservative)."""
        w = np.asarray(waypoints, float)
        return float(self.flight_time(w[:-1], w[1:]).sum()) if len(w) > 1 else 0.0


def _trapezoid_time(dist: np.ndarray, vmax: float, acc: float) -> np.ndarray:
    """Rest-to-rest time over `dist`: accelerate, cruise at vmax if reached, brake."""
    dist = np.asarray(dist, float)
    full = dist / vmax + vmax / acc
    short = 2.0 * np.sqrt(dist / acc)
    return np.where(dist >= vmax * vmax / acc, full, short)


def as_speed_profile(profile: Any) -> SpeedProfile:
    """A SpeedProfile as is; a `DroneProfile` (max_horizontal_speed, ...) via `SpeedProfile.for_drone`."""
    if isinstance(profile, SpeedProfile):
        return profile
    if hasattr(profile, "max_horizontal_speed") and hasattr(profile, "max_vertical_speed"):
        return SpeedProfile.for_drone(profile)
    raise TypeError(f"planner: profile must be a SpeedProfile or a DroneProfile, got {profile!r}")
