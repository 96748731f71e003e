"""Flight planning: a short open tour over the grid's point-heights, routed around keep-out boxes.

`speed` (the time cost of flying between two points), `router` (lattice A* around keep-out boxes,
`route_leg`), `search` (open-path tour search on a cost matrix), `tour` (`plan_tour`, `Tour`, `Leg`).
Pure: no I/O.
"""

from collector.planner.router import route_leg
from collector.planner.speed import SpeedProfile
from collector.planner.tour import Leg, Tour, plan_tour

__all__ = ["Leg", "SpeedProfile", "Tour", "plan_tour", "route_leg"]
