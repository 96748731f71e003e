"""Real-time localization (`localize live`): CSI frames in, one 3-D position per anchor frame out, as JSON lines.

The core, `LiveLocalizer`, is pure (no I/O, no threads): frames are pushed with their host time and it returns
positions and events. It cleans each sensor's stream exactly as training does (localization.dataset: DAC, frame
outliers, NaN fill, Hampel over kept frames) but CAUSALLY, from a short ring buffer of past frames. Alignment is
training's too: the anchor is the lowest-id live sensor; every other sensor contributes its frame nearest in host
time within half a frame period. The other sensors' frames for the same period may arrive just after the anchor's,
so a sample waits until each live sensor has sent a frame at or after the anchor's time, or until no nearer frame
can come (see `_decided_at`; half a period at most, when a packet was lost): latency is bounded by half a period.
A sensor silent for `lost_after_s` is dropped from the samples (event "sensor_lost") until it sends again
("sensor_back"); if it was the anchor, the next live sensor anchors. Every anchor frame yields one output line
(with null x/y/z if no sensor had a usable frame), so nothing is left behind.

`run_live` wires it to simulated sensors (SimSensors over UDP, the drone a SimTello flown along a path by the
position controller, or moved kinematically) or to real UDP sensors from a hardware file, prints the lines,
and logs positions next to the true pose to Rerun.
"""

from __future__ import annotations

import inspect
import json
import math
import queue
import sys
import threading
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from collector.clock import Clock, SimClock, WallClock
from collector.csi.frame import N_LLTF, CsiFrame
from collector.csi.parse import parse_line
from collector.grid import Grid, load_grid
from collector.sensors.client import SensorClient
from localization.checkpoint import load_checkpoint
from localization.signal import (
    BASELINE_PACKETS,
    MAD_SCALE,
    Preprocess,
    compensate,
    fill_missing,
    frame_outlier_flags,
    gain_baseline,
)
from localization.train import Trained

DEFAULT_GRID = Path(__file__).resolve().parent.parent / "grids" / "5x5.yaml"
# Burst check half-width live. A past-only window lags the energy trend of a moving drone: with training's 25
# (0.5 s of past) 5-7 % of frames along a 0.3 m/s flight were flagged, against ~1-3 % with 5; 10 past frames
# still outvote the world's longest interference burst (5 frames).
LIVE_OUTLIER_WINDOW = 5


@dataclass
class Estimate:
    """One output sample: the fused position (None: no usable frame) for the anchor frame at `time`."""

    time: float
    seq: int
    anchor: int
    sensors: tuple[int, ...]
    position: np.ndarray | None = None
    received: float = 0.0  # caller's receive stamp of the anchor frame (wall clock), for latency


_OUTLIER = {k: v.default for k, v in inspect.signature(frame_outlier_flags).parameters.items()
            if v.default is not inspect.Parameter.empty}  # the batch defaults, so live and training agree


class _Stream:
    """One sensor's causal clean-up state and its recent cleaned frames (host_time, row or None).

    Same maths as preprocess_stream(causal=True), computed for the newest frame only (the batch functions
    evaluate every window of the buffer, and NaN-padded windows take numpy's slow nanmedian path).
    """

    def __init__(self, sensor_id: int, pre: Preprocess, t0: float, outlier_window: int = _OUTLIER["window"]):
        self.sensor_id, self.pre = sensor_id, pre
        self.log_energy: deque[float] = deque(maxlen=2 * outlier_window + 1)
        self.kept: deque[np.ndarray] = deque(maxlen=2 * pre.window + 1)
        self.gains: list[tuple[float, float]] = []
        self.recent: deque[tuple[float, np.ndarray | None]] = deque(maxlen=32)
        self.last_seen, self.alive, self.frames = t0, True, 0

    def _is_outlier(self, row: np.ndarray) -> bool:
        """frame_outlier_flags' "invalid" and causal "burst" tests (no raw int8 here, as in training)."""
        nan = np.isnan(row)
        invalid = bool(nan.mean() > _OUTLIER["max_nan_fraction"])
        self.log_energy.append(math.nan if invalid else math.log(float(np.mean(row[~nan] ** 2)) + 1e-12))
        if invalid:
            return True
        w = np.array(self.log_energy)
        w = w[np.isfinite(w)]
        med = np.median(w)
        mad = np.median(np.abs(w - med))
        limit = max(_OUTLIER["n_sigmas"] * MAD_SCALE * mad, math.log(_OUTLIER["min_energy_ratio"]))
        return bool(abs(w[-1] - med) > limit)

    def clean(self, frame: CsiFrame) -> np.ndarray | None:
        amp = np.abs(np.asarray(frame.csi, dtype=np.complex64)).astype(np.float64)[None, :]
        has_gains = frame.agc_gain is not None and frame.fft_gain is not None
        agc = np.array([frame.agc_gain], float) if has_gains else None
        fft = np.array([frame.fft_gain], float) if has_gains else None
        baseline = None
        if self.pre.dac == "baseline" and has_gains:  # causal: median of the first 50 frames seen so far
            if len(self.gains) < BASELINE_PACKETS:
                self.gains.append((frame.agc_gain, frame.fft_gain))
            g = np.array(self.gains)
            baseline = gain_baseline(g[:, 0], g[:, 1])
        row = compensate(amp, agc, fft, self.pre.dac, baseline, frame.compensated)[0][0]
        if self.pre.frame_outliers and self._is_outlier(row):
            return None
        if np.isnan(row).any():
            row = fill_missing(np.vstack([*self.kept, row]))[-1]
        self.kept.append(row)
        if not self.pre.hampel:
            return row.copy()
        w = np.array(self.kept)  # past 2k kept frames and this one: hampel's causal window
        med = np.median(w, axis=0)
        mad = np.median(np.abs(w - med), axis=0)
        return np.where(np.abs(row - med) > self.pre.n_sigmas * MAD_SCALE * mad, med, row)


class LiveLocalizer:
    """Frames in (any order across sensors, time order per sensor), Estimates and event dicts out."""

    def __init__(self, trained: Trained, sensor_ids: list[int], rate_hz: float, preprocess: Preprocess | None = None,
                 lost_after_s: float | None = None, t_start: float = 0.0, outlier_window: int = LIVE_OUTLIER_WINDOW):
        if trained.model.n_sensors != len(sensor_ids):
            raise ValueError(f"model expects {trained.model.n_sensors} sensors, the live setup has {len(sensor_ids)} "
                             f"({sorted(sensor_ids)})")
        if trained.model.f != N_LLTF:
            raise ValueError(f"model expects f={trained.model.f} amplitudes; live feeds the {N_LLTF} LLTF subcarriers")
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        self.trained, self.rate_hz = trained, float(rate_hz)
        self.sensor_ids = sorted(int(s) for s in sensor_ids)
        self.tol = 0.5 / self.rate_hz
        self.lost_after_s = lost_after_s if lost_after_s is not None else max(0.2, 10.0 / self.rate_hz)
        self.all_silent_s = max(1.0, self.lost_after_s)
        # The checkpoint records how its training data was cleaned (`localize train`): the same, causally.
        pre = preprocess or Preprocess(**{**trained.meta.get("preprocess", {}), "causal": True})
        self.streams = {s: _Stream(s, pre, t_start, outlier_window) for s in self.sensor_ids}
        self.pending: deque[Estimate] = deque()
        self._ready: list[Estimate] = []  # settled by later frames, predicted at the next poll
        self.anchor_frames = 0

    @property
    def anchor(self) -> int | None:
        return next((s for s in self.sensor_ids if self.streams[s].alive), None)

    def push(self, frame: CsiFrame, now: float, received: float = 0.0) -> list[Estimate | dict]:
        """Add one frame (stamped frame.host_time); returns events (sensor_back). Positions come out of `poll`,
        which the caller runs once its queue of received frames is drained: silence is judged only then, and
        a backlog is predicted in one batch."""
        st = self.streams.get(frame.sensor_id)
        if st is None:
            return [{"event": "unknown_sensor", "sensor": frame.sensor_id, "time": round(now, 4)}]
        out: list[Estimate | dict] = []
        if not st.alive:
            st.alive = True
            out.append({"event": "sensor_back", "sensor": st.sensor_id, "time": round(frame.host_time, 4),
                        "silent_s": round(frame.host_time - st.last_seen, 3)})
        st.last_seen, st.frames = frame.host_time, st.frames + 1
        st.recent.append((frame.host_time, st.clean(frame)))
        if frame.sensor_id == self.anchor:
            self.anchor_frames += 1
            self.pending.append(Estimate(frame.host_time, frame.seq, frame.sensor_id, (), None, received))
        self._ready += self._pop_ready(None, False)
        return out

    def poll(self, now: float, flush: bool = False) -> list[Estimate | dict]:
        """Detect silent sensors and emit the samples that are decided by `now` (all of them if flush)."""
        out: list[Estimate | dict] = []
        # Silent while the others talk; or all silent for a while (a host stall alone must not drop sensors).
        newest = max(st.last_seen for st in self.streams.values())
        for st in self.streams.values():
            quiet = now - st.last_seen
            if st.alive and quiet > self.lost_after_s and (newest - st.last_seen > self.lost_after_s
                                                           or quiet > self.all_silent_s):
                st.alive = False
                out.append({"event": "sensor_lost", "sensor": st.sensor_id, "time": round(now, 4),
                            "last_frame": round(st.last_seen, 4)})
        ready, self._ready = self._ready + self._pop_ready(now, flush), []
        return out + self._predict(ready)

    def _pop_ready(self, now: float | None, flush: bool) -> list[Estimate]:
        """Samples whose every live sensor has reported past the anchor time, or (given `now`) whose half
        period is over; `now` is left out while frames may still wait in the caller's queue."""
        ready = []
        while self.pending and (flush or self._decided(self.pending[0], now)):
            ready.append(self.pending.popleft())
        return ready

    def next_deadline(self) -> float | None:
        return self._decided_at(self.pending[0]) if self.pending else None

    def _decided_at(self, est: Estimate) -> float:
        """When the clock alone settles `est`: a live sensor whose newest frame is d <= half a period before
        the anchor cannot send a nearer one after anchor time + d (its next frame is a period later)."""
        at = est.time
        for st in self.streams.values():
            if st.sensor_id == est.anchor or not st.alive:
                continue
            newest = st.recent[-1][0] if st.recent else -math.inf
            if newest < est.time:
                at = max(at, est.time + min(self.tol, est.time - newest))
        return at

    def _decided(self, est: Estimate, now: float | None) -> bool:
        if now is not None and now >= self._decided_at(est):
            return True
        return all(st.sensor_id == est.anchor or not st.alive or (st.recent and st.recent[-1][0] >= est.time)
                   for st in self.streams.values())

    def _row(self, st: _Stream, t: float) -> np.ndarray | None:
        best, best_d = None, self.tol
        for ft, row in st.recent:
            d = abs(ft - t)
            if row is not None and d <= best_d:
                best, best_d = row, d
        return best

    def _predict(self, ready: list[Estimate]) -> list[Estimate]:
        if not ready:
            return []
        S = len(self.sensor_ids)
        X = np.zeros((len(ready), S, N_LLTF), np.float32)
        mask = np.zeros((len(ready), S), bool)
        for i, est in enumerate(ready):
            for j, sid in enumerate(self.sensor_ids):
                st = self.streams[sid]
                row = self._row(st, est.time) if st.alive or sid == est.anchor else None
                if row is not None:
                    X[i, j], mask[i, j] = row, True
            est.sensors = tuple(s for s, m in zip(self.sensor_ids, mask[i], strict=True) if m)
        usable = mask.any(axis=1)
        if usable.any():
            pred = self.trained.predict(X[usable], mask[usable])
            for est, p in zip((e for e, u in zip(ready, usable, strict=True) if u), pred, strict=True):
                est.position = p.astype(np.float64)
        return ready


class _StreamingClient(SensorClient):
    """SensorClient whose frames go to a queue as they arrive (with a wall receive stamp), not to a capture."""

    def __init__(self, sensors: dict[int, tuple[str, int]], clock: Clock):
        self.frames: queue.Queue[tuple[CsiFrame, float]] = queue.Queue()
        self._recent_seq: dict[int, deque[int]] = {}
        self.duplicates = self.bad = 0
        super().__init__(sensors, clock)

    def _on_frame(self, sid: int, data: bytes) -> None:
        received = time.perf_counter()
        frame = parse_line(data, sensor_id=sid, host_time=self.clock.now())
        if frame is None:
            self.bad += 1
            return
        seen = self._recent_seq.setdefault(sid, deque(maxlen=256))
        if frame.seq in seen:
            self.duplicates += 1
            return
        seen.append(frame.seq)
        self.frames.put((frame, received))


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


class _Pilot(threading.Thread):
    """Flies a SimTello round the waypoints with the position controller on its true pose (20 Hz)."""

    def __init__(self, drone: Any, waypoints: np.ndarray, clock: Clock):
        super().__init__(name="live-pilot", daemon=True)
        from collector.control import PositionController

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


def world_samples(grid: Grid, positions: np.ndarray, frames_per_point: int = 50, rate_hz: float = 50.0,
                  seed: int = 0, session: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Quick training data straight from the simulated world (tests, bench): X (N, S, 52), mask, y.

    Per point and sensor, `frames_per_point` packets at `rate_hz` go through training's clean-up
    (preprocess_stream, centred); all sensors share the packet times, so alignment is by index. Lost packets
    and dropped outlier frames are masked out, as localization.dataset does.
    """
    from collector.sim.world import CsiWorld, WorldSettings
    from localization.signal import preprocess_stream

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
            amp, keep, _ = preprocess_stream(np.abs(fr["csi"][got]), fr["agc_gain"][got], fr["fft_gain"][got])
            X[i * n + got, j] = amp
            mask[i * n + got, j] = keep
    y = np.repeat(np.asarray(positions, np.float32), n, axis=0)
    rows = mask.any(axis=1)
    X[~mask] = 0.0
    return X[rows], mask[rows], y[rows]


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


@dataclass
class LiveStats:
    frames_in: dict[int, int] = field(default_factory=dict)
    anchor_frames: int = 0
    positions: int = 0  # output lines, null positions included
    positions_without_estimate: int = 0
    events: list[dict] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)  # anchor frame received -> line written
    errors_m: list[float] = field(default_factory=list)  # vs the simulator's truth
    by_sensor_count: dict[int, int] = field(default_factory=dict)
    duration_s: float = 0.0

    def summary(self) -> dict:
        lat, err = np.array(self.latency_ms), np.array(self.errors_m)
        q = (lambda a, p: float(np.percentile(a, p)) if len(a) else None)  # noqa: E731
        return {"positions": self.positions, "anchor_frames": self.anchor_frames, "frames_in": self.frames_in,
                "positions_per_s": self.positions / self.duration_s if self.duration_s else 0.0,
                "latency_p50_ms": q(lat, 50), "latency_p99_ms": q(lat, 99), "error_median_m": q(err, 50),
                "error_mean_m": float(err.mean()) if len(err) else None, "error_p90_m": q(err, 90),
                "by_sensor_count": self.by_sensor_count, "events": len(self.events)}


def run_live(model_path: str | Path, duration_s: float | None = None, rate_hz: float = 50.0,
             grid: str | Path | Grid | None = None, hardware: str | Path | None = None, out: TextIO = sys.stdout,
             rerun_path: str | Path | None = None, viewer: bool = False, path: Any = None,
             clock: Clock | None = None, seed: int = 0, session: int = 0, drone: str = "sim",
             faults: Any = None, world: dict | None = None, speed: float = 0.5) -> LiveStats:
    """Localize live until `duration_s` (clock seconds) or Ctrl-C; one JSON object per line on `out`.

    Simulated unless `hardware` names real sensors. drone: "sim" (SimTello flown round `path`, default a loop
    in the grid) or "kinematic" (moved along `path` at `speed` m/s; no take-off wait). `faults`: a
    collector.sim.faults.FaultPlan for the simulated sensors; `world`: WorldSettings overrides.
    """
    from collector.hardware import load_hardware

    trained = load_checkpoint(model_path)
    grid = grid if isinstance(grid, Grid) else load_grid(grid or DEFAULT_GRID)
    hw = load_hardware(hardware)
    hw.check_against(grid)
    closers: list[Any] = []
    truth = None
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batch-1 inference gains nothing from threads; spinning OpenMP workers starve I/O
    closers.append(lambda: torch.set_num_threads(threads))
    try:
        if hw.sensors:
            if any(s.kind != "udp" for s in hw.sensors):
                raise NotImplementedError(f"{hw.source}: live streaming talks to UDP sensors only")
            clock = clock or WallClock()
            addresses = {s.id: (s.host, s.port) for s in hw.sensors}
        else:
            clock = clock or SimClock(speed=1.0)
            if isinstance(clock, SimClock) and not clock.realtime:
                raise ValueError("run_live needs a real-time clock (SimClock(speed=...) or WallClock), not lockstep")
            from collector.sim.sensors import SimSensors
            from collector.sim.world import WorldSettings

            waypoints = np.asarray(path if path is not None else default_path(grid), float).reshape(-1, 3)
            if drone == "kinematic":
                truth = PathMover(waypoints, speed, clock.now()).true_pose
            elif drone == "sim":
                from collector.drone.sim import SimTello, SimTelloSettings

                tello = SimTello(clock, grid, SimTelloSettings(pad=tuple(waypoints[0, :2])), seed=seed)
                tello.connect()
                tello.takeoff()
                pilot = _Pilot(tello, waypoints, clock)
                pilot.start()
                closers += [tello.disconnect, pilot.join, pilot.stop.set]
                truth = tello.true_pose
            else:
                raise ValueError(f"run_live: drone must be 'sim' or 'kinematic', got {drone!r}")
            sim = SimSensors(grid, truth, clock, WorldSettings(seed=seed, session=session, **(world or {})), faults)
            closers.append(sim.close)
            addresses = sim.addresses
        client = _StreamingClient(addresses, clock)
        closers.append(client.close)
        log = LiveLog(grid, rerun_path, viewer) if (rerun_path or viewer) else None
        if log:
            closers.append(log.close)
        return _stream(trained, grid, client, clock, rate_hz, duration_s, out, truth, log)
    finally:
        for close in reversed(closers):
            close()


def _stream(trained: Trained, grid: Grid, client: _StreamingClient, clock: Clock, rate_hz: float,
            duration_s: float | None, out: TextIO, truth: Any, log: LiveLog | None) -> LiveStats:
    stats = LiveStats()
    sensor_ids = sorted(s.id for s in grid.room.sensors)
    capture_id = f"live-{uuid.uuid4().hex[:8]}"
    n = int(math.ceil((duration_s + 5.0) * rate_hz)) if duration_s is not None else 2**31 - 1
    for k in range(1, len(sensor_ids) + 1):  # torch's first calls are slow: pay that before the stream starts
        mask = np.tile(np.arange(len(sensor_ids)) < k, (2, 1))
        trained.predict(np.ones((2, len(sensor_ids), N_LLTF), np.float32), mask)
    t0 = clock.now()
    core = LiveLocalizer(trained, sensor_ids, rate_hz, t_start=t0)
    acked = client.start(capture_id, n, rate_hz)
    for sid in sorted(set(client.sensors) - acked):
        stats.events.append({"event": "no_ack", "sensor": sid})
        out.write(json.dumps(stats.events[-1]) + "\n")
    wall0 = time.perf_counter()

    def emit(items: list[Estimate | dict]) -> None:
        for item in items:
            if isinstance(item, dict):
                stats.events.append(item)
                line = json.dumps(item)
                if log:
                    log.event(item.get("time", 0.0), line)
            else:
                line = json.dumps(_record(item, truth, stats))
            out.write(line + "\n")
            if not isinstance(item, dict):
                stats.latency_ms.append(1e3 * (time.perf_counter() - item.received))
                if log:
                    p = item.position
                    log.log(item.time, p, np.array(truth(item.time)[:3]) if truth else None)
        out.flush()

    try:
        while duration_s is None or clock.now() - t0 < duration_s:
            deadline = core.next_deadline()
            wait = 0.02 if deadline is None else min(0.02, max(deadline - clock.now(), 0.0005))
            batch = []
            try:
                batch.append(client.frames.get(timeout=wait))
                while True:
                    batch.append(client.frames.get_nowait())
            except queue.Empty:
                pass
            items: list[Estimate | dict] = []
            for frame, received in batch:
                items += core.push(frame, clock.now(), received)
            emit(items + core.poll(clock.now()))
    except KeyboardInterrupt:
        pass
    finally:
        emit(core.poll(clock.now(), flush=True))
        stats.duration_s = time.perf_counter() - wall0
        client.stop(capture_id)
    stats.anchor_frames = core.anchor_frames
    stats.frames_in = {s: st.frames for s, st in core.streams.items()}
    return stats


def _record(est: Estimate, truth: Any, stats: LiveStats) -> dict:
    stats.positions += 1
    stats.by_sensor_count[len(est.sensors)] = stats.by_sensor_count.get(len(est.sensors), 0) + 1
    rec: dict[str, Any] = {"time": round(est.time, 4), "seq": est.seq, "anchor": est.anchor,
                           "sensors": list(est.sensors)}
    if est.position is None:
        stats.positions_without_estimate += 1
        rec.update(x=None, y=None, z=None)
    else:
        rec.update(x=round(float(est.position[0]), 4), y=round(float(est.position[1]), 4),
                   z=round(float(est.position[2]), 4))
    if truth is not None:
        t = truth(est.time)
        rec["truth"] = [round(float(v), 4) for v in t[:3]]
        if est.position is not None:
            err = float(np.linalg.norm(est.position - np.array(t[:3])))
            rec["error_m"] = round(err, 4)
            stats.errors_m.append(err)
    return rec
