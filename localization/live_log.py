"""Rerun logging for `localize live`: estimated positions next to the true pose (simulator)."""

from __future__ import annotations

import uuid
from pathlib import Path

import numpy as np

from collector.grid import Grid


class LiveLog:
    """Rerun: estimated positions next to the true pose (file and/or a spawned viewer); 20 Hz at most."""

    PERIOD_S = 0.05

    def __init__(self, grid: Grid, path: str | Path | None, viewer: bool):
        import rerun as rr

        self.rr, self._last, self._trail = rr, -1e9, {"true": [], "estimate": []}
        self.rec = rr.RecordingStream("ciuav_live", recording_id=str(uuid.uuid4()))
        sinks = [rr.FileSink(str(path))] if path else []
        if viewer:
            rr.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        self.rec.set_sinks(*sinks)
        self.rec.log("room/sensors", rr.Points3D(grid.sensor_positions(), radii=0.08, colors=(60, 140, 255),
                                                 labels=[f"sensor {s.id}" for s in grid.room.sensors]), static=True)

    def log(self, t: float, estimate: np.ndarray | None, truth: np.ndarray | None) -> None:
        if t - self._last < self.PERIOD_S:
            return
        self._last = t
        rr = self.rr
        self.rec.set_time("live_time", duration=t)
        for name, p, color in (("estimate", estimate, (255, 60, 200)), ("true", truth, (0, 200, 255))):
            if p is None:
                continue
            self.rec.log(f"room/drone/{name}", rr.Points3D([p], radii=0.06, colors=color))
            trail = self._trail[name]
            trail.append(np.asarray(p, float))
            del trail[:-300]
            if len(trail) > 1:
                self.rec.log(f"room/trail/{name}", rr.LineStrips3D([np.array(trail)], colors=color, radii=0.01))
        if estimate is not None and truth is not None:
            self.rec.log("plots/error_m", rr.Scalars([float(np.linalg.norm(estimate - truth))]))

    def event(self, t: float, text: str) -> None:
        self.rec.set_time("live_time", duration=t)
        self.rec.log("log/live", self.rr.TextLog(text, level="WARN"))

    def close(self) -> None:
        self.rec.flush()
        self.rec.disconnect()
