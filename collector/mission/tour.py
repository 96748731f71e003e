"""The segment's tour over the points left: planned after take-off (again after a battery swap or a lost
start), each leg's waypoints handed out when it is flown, each leg's planned time and length kept for the
stats. Routing between any two places (recovery, the way home) goes around the keep-out boxes the same way.
"""

from __future__ import annotations

import logging

from collector.drone.base import DroneProfile
from collector.grid import Grid, Target, Vec3
from collector.planner import plan_tour, route_leg

log = logging.getLogger("ciuav.mission")


class SegmentTour:
    def __init__(self, grid: Grid, profile: DroneProfile, seed: int):
        self.grid, self.profile, self.seed = grid, profile, seed
        self.planned = False
        self.lower_bound_s = 0.0  # of the first plan of this segment (the whole problem)
        self._legs: dict[int, tuple[float, float]] = {}  # point_id -> (planned seconds, metres) of its leg
        self._ways: dict[int, list[Vec3]] = {}  # point_id -> the tour's waypoints there

    def plan(self, remaining: list[Target], start: Vec3) -> list[Target]:
        """The points in the order to fly them from `start`."""
        tour = plan_tour(remaining, start, self.profile, keep_out=self.grid.keep_out, seed=self.seed,
                         bounds=self.grid.geofence)
        # A replan (after a battery swap or a resume) covers only what is left: count each leg when it is
        # flown, and hold it against the bound of the first plan of this segment (the whole problem).
        self._legs = {leg.target.point_id: (leg.time_s, leg.length_m) for leg in tour.legs}
        self._ways = {leg.target.point_id: list(leg.waypoints) for leg in tour.legs}
        if not self.planned:
            self.lower_bound_s = tour.lower_bound_s
        self.planned = True
        head, *detail = tour.report().splitlines()
        log.info("%s", head)
        for line in detail:  # how it was planned, seed by seed: collect.log only
            log.debug("%s", line)
        return list(tour.order)

    def way_to(self, target: Target, here: Vec3) -> list[Vec3]:
        """Waypoints to `target`: the tour's leg (routed from the previous point, where the drone now holds)
        the first time, else routed from `here`."""
        way = self._ways.pop(target.point_id, None)
        return list(way) if way else self.route(here, target.xyz)

    def route(self, a: Vec3, b: Vec3) -> list[Vec3]:
        return list(route_leg(a, b, self.grid.keep_out, self.profile, bounds=self.grid.geofence))

    def leg(self, point_id: int) -> tuple[float, float]:
        """(planned seconds, metres) of the leg to `point_id`; zeros for a point the tour did not route."""
        return self._legs.get(point_id, (0.0, 0.0))
