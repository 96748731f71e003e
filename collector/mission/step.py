"""One control period of the mission: observe, estimate, command (through the guard), log, let it pass.

Safety: every rc command passes the `SafetyGuard` (geofence, speed, altitude, valid estimate). A stalled
video stream's repeated picture is no image; a stale drone state commands nothing but a hover, and too long
a stale state aborts the mission (which then lands).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from collector.clock import Clock
from collector.control import PositionController, RcCommand
from collector.drone.base import DroneState
from collector.grid import Box
from collector.mission.report import MissionStats
from collector.mission.settings import MissionAborted, MissionSettings
from collector.ports import Drone, Estimator, FlightLogger
from collector.safety import SafetyGuard

Setpoint = tuple[float, float, float, float]


class ControlStep:
    """The closed loop the mission's states fly by; `pose` is the latest estimate."""

    def __init__(self, drone: Drone, estimator: Estimator, clock: Clock, geofence: Box, settings: MissionSettings,
                 stats: MissionStats, flightlog: FlightLogger | None = None,
                 truth: Callable[[float], tuple[float, float, float, float]] | None = None):
        self.drone, self.estimator, self.clock, self.s, self.stats = drone, estimator, clock, settings, stats
        self.flightlog, self.truth = flightlog, truth
        self.controller = PositionController.for_profile(drone.profile)
        self.guard = SafetyGuard.for_profile(geofence, drone.profile)
        self.pose = None
        self.last_vision_t = -math.inf  # when the camera last gave a (new) image
        self._last_frame_t = -math.inf
        self._last_image: np.ndarray | None = None
        self._stale_since: float | None = None

    def __call__(self, setpoint: Setpoint | None, climb: int = 0, vision: bool = True, dt: float | None = None) -> None:
        """Observe, estimate, command (through the guard), log, then let one period pass.

        `vision=False` skips the camera this step (ToF still updates z): while holding for a capture
        the drone barely moves, and the detector is the most expensive thing in the loop."""
        dt, t = dt or self.s.dt, self.clock.now()
        st = self.drone.state()
        frame = self.drone.frame() if vision else None
        image = None
        if frame is not None and frame.time > self._last_frame_t:
            self._last_frame_t = frame.time
            # A stalled video stream can hand out the same picture as a new frame; a real camera never
            # repeats a frame pixel for pixel (sensor noise), so treat it as no image: a frozen fix would
            # overrule the ToF height and fly the drone into the ceiling or the floor.
            if self._last_image is not None and np.array_equal(frame.image, self._last_image):
                self.stats.frozen_frames += 1
            else:
                image = self._last_image = frame.image
                self.last_vision_t = t
        stale = st.age(t) > self.s.stale_state_s
        if stale:
            self.stats.stale_states += 1
            self._stale_since = t if self._stale_since is None else self._stale_since
            if t - self._stale_since > self.s.stale_abort_s:
                raise MissionAborted(f"drone state stale for {t - self._stale_since:.1f} s")
            self.pose = self.estimator.update(t, image, None)
        else:
            self._stale_since = None
            self.pose = self.estimator.update(t, image, st.tof_cm, st.pitch, st.roll)
        if stale:  # the drone's own state is old: the link may be gone, command nothing but a hover
            rc = RcCommand.hover()
            guarded = rc
        elif climb:  # x, y unknown: a vertical-only command, checked against the ToF height
            rc = RcCommand(0, 0, climb, 0)
            guarded = self.guard.check_climb(climb, self.estimator.tof_z(st.tof_cm, st.pitch, st.roll), dt)
        else:
            rc = RcCommand.hover() if setpoint is None else self.controller.update(setpoint, self.pose, dt)
            guarded = self.guard.check(rc, self.pose, dt)
        if guarded != rc:
            self.stats.guard_interventions += 1
        self.drone.send_rc(guarded.lr, guarded.fb, guarded.ud, guarded.yaw)
        self.drone.keepalive()
        if st.flying:
            self.stats.flight_time_s += dt
        self._log(t, st, image, setpoint, guarded)
        self.clock.sleep(dt)

    def _log(self, t: float, st: DroneState, image: np.ndarray | None, setpoint: Setpoint | None,
             rc: RcCommand) -> None:
        fl = self.flightlog
        if not fl:
            return
        p, nan3 = self.pose, (math.nan,) * 3
        err = self.controller.errors if setpoint is not None else {}
        terms = {k: self.controller.pids[k].components for k in ("x", "y")} if setpoint is not None else {}
        fl.log_step(t, estimate=(p.x, p.y, p.z, p.yaw_deg) if p.valid else None,
                    truth=self.truth(t) if self.truth else None, setpoint=setpoint, image=image,
                    attitude=(st.pitch, st.roll),
                    series={"height": [st.tof_cm / 100 if st.tof_valid else math.nan, st.height_cm / 100],
                            "pid_error": [err.get(k, math.nan) for k in ("x", "y", "z")],
                            "pid_terms": [*terms.get("x", nan3), *terms.get("y", nan3)],
                            "rc": [rc.lr, rc.fb, rc.ud, rc.yaw], "battery": [st.battery]})
