"""A simulated drone that flies by itself, for `localize live`: a SimTello flown round a loop by the
position controller on its true pose, or a kinematic point moved along the loop."""

from __future__ import annotations

import math
import threading

import numpy as np

from collector.clock import Clock
from collector.control import PositionController
from collector.grid import Grid
from collector.sim.drone import SimTello


class PathMover:
    """Kinematic drone: constant speed along the closed polyline of waypoints, starting at t0."""

    def __init__(self, waypoints: np.ndarray, speed: float = 0.5, t0: float = 0.0):
        self.points = np.vstack([waypoints, waypoints[:1]]).astype(float)
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.cum = np.r_[0.0, np.cumsum(seg)]
        self.speed, self.t0 = speed, t0

    def true_pose(self, t: float) -> tuple[float, float, float, float]:
        if self.cum[-1] == 0:
            return (*self.points[0], 0.0)
        s = (max(t - self.t0, 0.0) * self.speed) % self.cum[-1]
        p = np.array([np.interp(s, self.cum, self.points[:, k]) for k in range(3)])
        return float(p[0]), float(p[1]), float(p[2]), 0.0


class Pilot(threading.Thread):
    """Flies a SimTello round the waypoints with the position controller on its true pose (20 Hz)."""

    def __init__(self, drone: SimTello, waypoints: np.ndarray, clock: Clock):
        super().__init__(name="live-pilot", daemon=True)
        self.drone, self.waypoints, self.clock = drone, waypoints, clock
        self.controller = PositionController.for_profile(drone.profile)
        self.stop = threading.Event()

    def run(self) -> None:
        i = 0
        while not self.stop.is_set():
            pose = self.drone.true_pose_now()
            if math.dist(pose[:3], self.waypoints[i]) < 0.15:
                i = (i + 1) % len(self.waypoints)
            rc = self.controller.update((*self.waypoints[i], 0.0), pose, 0.05)
            self.drone.send_rc(*rc.as_tuple())
            self.clock.sleep(0.05)


def default_path(grid: Grid) -> np.ndarray:
    """A loop round the middle half of the grid area at the middle height."""
    t = np.array([p.xyz for p in grid.targets()])
    lo, hi = t.min(axis=0), t.max(axis=0)
    c, h = (lo + hi) / 2, (hi - lo) / 4
    z = float(np.mean(grid.heights))
    return np.array([[c[0] - h[0], c[1] - h[1], z], [c[0] + h[0], c[1] - h[1], z],
                     [c[0] + h[0], c[1] + h[1], z], [c[0] - h[0], c[1] + h[1], z]])
