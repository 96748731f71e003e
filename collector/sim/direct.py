"""Recordings straight from the simulated world, without flying: for tests, benchmarks and quick demos.

Each point-height gets `frames` packets per sensor computed at the target plus a hover offset (the
drone never settles exactly on the point: a few mm per visit) and a slow few-mm wander during the
capture, as a holding Tello does. Labels are the true positions plus the pose estimator's typical
error (about 3 mm), so the result has the same format and the same statistics as a flown run —
only much faster to make. A flown run (`collect`) is the real thing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from collector.grid import Grid
from collector.recording import RunWriter
from collector.sim.world import CsiWorld, WorldSettings


def simulate_run(grid: Grid, out: Path, session: int = 0, seed: int = 0, frames: int | None = None,
                 hover_offset_m: float = 0.004, wander_m: float = 0.002, label_noise_m: float = 0.003,
                 world: dict | None = None, name: str | None = None) -> Path:
    """Write a complete run (every target of `grid`) under `out`; returns the run folder."""
    n = frames or grid.capture.frames
    settings = WorldSettings(seed=seed, session=session, **(world or {}))
    csi_world = CsiWorld(grid, settings)
    rng = np.random.default_rng([seed, session, 7])
    writer = RunWriter.create(out, grid, session=session, seed=seed, drone="direct-sim",
                              sensors_meta=[{"id": s.id, "position": list(s.position), "simulated": True}
                                            for s in grid.room.sensors],
                              name=name, notes="made by collector.sim.direct.simulate_run (no flight)")
    period = 1.0 / grid.capture.rate_hz
    t = 0.0
    for target in grid.targets():
        offset = rng.normal(0.0, hover_offset_m, 3)
        walk = np.cumsum(rng.normal(0.0, wander_m / np.sqrt(n), (n, 3)), axis=0)
        truth = np.asarray(target.xyz) + offset + walk
        frames_all, labels = [], {k: [] for k in ("pose_x", "pose_y", "pose_z", "true_x", "true_y", "true_z")}
        for k, s in enumerate(grid.room.sensors):
            times = t + (np.arange(n) + k / len(grid.room.sensors)) * period  # sensors are not in phase
            got = csi_world.frame_list(s.id, truth, times, range(n), rng)
            kept = [i for i, f in enumerate(got) if f is not None]
            frames_all += [got[i] for i in kept]
            pose = truth[kept] + rng.normal(0.0, label_noise_m, (len(kept), 3))
            for j, axis in enumerate("xyz"):
                labels[f"pose_{axis}"].append(pose[:, j])
                labels[f"true_{axis}"].append(truth[kept, j])
        cat = {k: np.concatenate(v) for k, v in labels.items()}
        m = len(frames_all)
        cat.update(pose_yaw=np.zeros(m), pose_valid=np.ones(m, bool), in_tolerance=np.ones(m, bool))
        writer.write_capture(target, frames_all, cat)
        t += n * period + 5.0  # fly to the next point
    writer.set_status("complete")
    return writer.run_dir
