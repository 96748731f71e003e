"""The mission's settings and the error that ends it (the drone lands, the run is saved as aborted)."""

from __future__ import annotations

from dataclasses import dataclass


class MissionAborted(RuntimeError):
    pass


@dataclass
class MissionSettings:
    dt: float = 0.1  # control period (s); the Tello's state comes at 10 Hz
    tol_xy: float = 0.05  # settle tolerance (m)
    tol_z: float = 0.05
    tol_yaw: float = 5.0  # deg
    hold_s: float = 1.0  # in tolerance this long before capturing
    settle_timeout_s: float = 20.0
    waypoint_radius: float = 0.15  # intermediate waypoints count as reached within this
    goto_timeout_s: float = 60.0
    yaw_setpoint: float = 0.0
    capture_vision_period_s: float = 0.3  # camera period while holding for a capture (labels interpolate)
    capture_dt: float = 0.2  # control period while holding for a capture: the drone barely moves
    max_out_of_tolerance: float = 0.2  # re-capture a point when more of its frames were out of tolerance
    max_recaptures: int = 2
    min_sensor_share: float = 0.8  # a sensor delivering fewer frames (of those asked for) is retried...
    missing_below_share: float = 0.2  # ...and, still under this share after the retries, recorded missing
    sensor_retries: int = 2
    capture_timeout_factor: float = 2.0  # capture timeout = factor * frames / rate + 2 s
    battery_reserve_pct: float = 15.0
    min_takeoff_battery: int = 25
    lost_hover_s: float = 1.0  # on losing the markers: hover this long, then climb to look wider
    recover_timeout_s: float = 20.0
    stale_state_s: float = 0.5  # state older than this: hover and count
    stale_abort_s: float = 5.0
    max_battery_swaps: int = 20
    early_done_hold_s: float = 0.5  # after an early (forged) DONE: hold this long past the last frame's due time
