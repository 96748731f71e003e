"""Simulated ESP32-S3 sensors: real UDP servers on 127.0.0.1 fed by the simulated world.

Each sensor computes every frame from the drone's true position at that frame's time (the
drone simulator's pose history), so a frame is exactly what a real sensor on the ceiling would
have seen then. Packet loss happens on the sensor's send path, as on a real link.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from collector.clock import Clock
from collector.grid import Grid
from collector.sensors.server import SensorServer
from collector.sim.faults import FaultPlan, SensorFaults
from collector.sim.world import CsiWorld, WorldSettings

TruePose = Callable[[float], tuple[float, float, float, float]]


class SimSensors:
    """Three (or however many the grid has) simulated sensors and their addresses."""

    def __init__(self, grid: Grid, truth: TruePose, clock: Clock, settings: WorldSettings | None = None,
                 faults: FaultPlan | None = None):
        settings = settings or WorldSettings()
        self.loss = settings.loss_probability
        # The world computes every frame; loss is applied by the server on its send path.
        self.world = CsiWorld(grid, replace(settings, loss_probability=0.0))
        self.truth = truth
        self.servers: dict[int, SensorServer] = {}
        for s in grid.room.sensors:
            rng = np.random.default_rng([settings.seed, settings.session, s.id])
            self.servers[s.id] = SensorServer(s.id, self._source(s.id, rng), clock, loss=self.loss,
                                              seed=settings.seed * 1000 + s.id,
                                              fault=SensorFaults(faults, clock, s.id) if faults else None,
                                              batch_source=self._batch(s.id, rng))

    def _source(self, sensor_id: int, rng: np.random.Generator):
        def frame(seq: int, t: float):
            return self._batch(sensor_id, rng)([seq], [t])[0]

        return frame

    def _batch(self, sensor_id: int, rng: np.random.Generator):
        def frames(seqs: list[int], times: list[float]):
            many = getattr(self.truth, "positions", None)  # the sensors' process: all of a step's times at once
            positions = many(times) if many is not None else np.array([self.truth(t)[:3] for t in times])
            return self.world.frame_list(sensor_id, positions, times, seqs, rng)

        return frames

    @property
    def addresses(self) -> dict[int, tuple[str, int]]:
        return {sid: srv.address for sid, srv in self.servers.items()}

    def close(self) -> None:
        for srv in self.servers.values():
            srv.close()
