"""The battery budget: does the charge cover the next point and the way home, above the reserve?"""

from __future__ import annotations

import numpy as np

from collector.drone.base import DroneProfile
from collector.grid import Capture, Vec3


def point_need_s(here: Vec3, there: Vec3, pad: Vec3, profile: DroneProfile, capture: Capture,
                 hold_s: float) -> float:
    """Seconds of flight to fly from `here` to `there`, settle, capture, fly back over the pad and land."""
    here_a, there_a, pad_a = np.array(here), np.array(there), np.array(pad)
    fly_s = (np.linalg.norm(there_a - here_a) + np.linalg.norm(pad_a - there_a)) / (0.6 * profile.max_horizontal_speed)
    capture_s = capture.frames / capture.rate_hz + 2 * hold_s
    return fly_s + capture_s + there[2] / (0.5 * profile.max_vertical_speed) + 5.0


class BatteryBudget:
    """The drain rate is the larger of the profile's (hover endurance) and the one measured since take-off,
    so an old battery or a cold room shortens the legs by itself."""

    def __init__(self, profile: DroneProfile, reserve_pct: float):
        self.profile, self.reserve_pct = profile, reserve_pct
        self._at_takeoff: tuple[float, int] = (0.0, 100)

    def took_off(self, t: float, battery: int) -> None:
        self._at_takeoff = (t, battery)

    def covers(self, need_s: float, battery: int, now: float) -> bool:
        """Does `battery` (%) at `now` last `need_s` more seconds of flight and keep the reserve?"""
        rate = 100.0 / self.profile.hover_endurance_s
        t0, b0 = self._at_takeoff
        if now - t0 > 5.0 and b0 > battery:
            rate = max(rate, (b0 - battery) / (now - t0))
        return battery - need_s * rate >= self.reserve_pct
