"""Recordings (and training samples) straight from the simulated world, without flying: for tests,
benchmarks and quick demos.

Each point-height gets `frames` packets per sensor computed at the target plus a hover offset (the
drone never settles exactly on the point: a few mm per visit) and a slow few-mm wander during the
capture, as a holding Tello does. Labels are the true positions plus the pose estimator's typical
error (about 3 mm), so the result has the same format and the same statistics as a flown run —
only much faster to make. A flown run (`collect`) is the real thing.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from collector.csi.frame import N_LLTF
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


Clean = Callable[[np.ndarray, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, object]]


def world_samples(grid: Grid, positions: np.ndarray, clean: Clean, frames_per_point: int = 50,
                  rate_hz: float = 50.0, seed: int = 0, session: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quick training data straight from the simulated world (tests, bench): X (N, S, 52), mask, y.

    Per point and sensor, `frames_per_point` packets at `rate_hz` go through `clean(amplitude, agc, fft)
    -> (amplitude, keep, _)` (training's clean-up: pass `localization.signal.preprocess_stream`; the
    simulator does not import the learning side); all sensors share the packet times, so alignment is by
    index. Lost packets and dropped outlier frames are masked out, as localization.dataset does.
    """
    world = CsiWorld(grid, WorldSettings(seed=seed, session=session))
    rng = np.random.default_rng([seed, session])
    ids = sorted(s.id for s in grid.room.sensors)
    P, n = len(positions), frames_per_point
    X = np.zeros((P * n, len(ids), N_LLTF), np.float32)
    mask = np.zeros((P * n, len(ids)), bool)
    power: dict[int, float | None] = dict.fromkeys(ids)
    for i, pos in enumerate(np.asarray(positions, float)):
        times = (i * (n + 25) + np.arange(n)) / rate_hz  # a gap between points, as the drone flies on
        for j, sid in enumerate(ids):
            fr = world.frames(sid, np.repeat(pos[None], n, axis=0), times, rng, power[sid])
            power[sid] = float(fr["last_power_dbm"])
            got = np.flatnonzero(~fr["lost"])  # the host never sees lost packets
            amp, keep, _ = clean(np.abs(fr["csi"][got]), fr["agc_gain"][got], fr["fft_gain"][got])
            X[i * n + got, j] = amp
            mask[i * n + got, j] = keep
    y = np.repeat(np.asarray(positions, np.float32), n, axis=0)
    rows = mask.any(axis=1)
    X[~mask] = 0.0
    return X[rows], mask[rows], y[rows]
