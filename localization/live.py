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

`run_live` asks the rig (collector.rig) for the sensors: simulated ones over UDP (the drone a simulated Tello
flown round a path by the position controller, or moved kinematically) or the real ones of a hardware file. It
streams their frames through the Sensors port, prints the lines, and logs positions next to the true pose to
Rerun (localization.live_log).
"""

from __future__ import annotations

import itertools
import json
import math
import queue
import sys
import time
import uuid
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from collector.clock import Clock, SimClock
from collector.csi.frame import N_LLTF, CsiFrame
from collector.grid import Grid
from collector.grid_file import load_grid
from collector.ports import Sensors
from localization.checkpoint import load_checkpoint
from localization.signal import CausalCleaner, Preprocess
from localization.trained import Trained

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


class _Stream:
    """One sensor's causal clean-up (localization.signal.CausalCleaner), its recent cleaned frames
    (host_time, row or None) for alignment, and whether it is live."""

    def __init__(self, sensor_id: int, pre: Preprocess, t0: float, outlier_window: int):
        self.sensor_id = sensor_id
        self.cleaner = CausalCleaner(pre, outlier_window)
        self.recent: deque[tuple[float, np.ndarray | None]] = deque(maxlen=32)
        self.last_seen, self.alive, self.frames = t0, True, 0

    def clean(self, frame: CsiFrame) -> np.ndarray | None:
        amp = np.abs(np.asarray(frame.csi, dtype=np.complex64)).astype(np.float64)
        return self.cleaner.clean(amp, frame.agc_gain, frame.fft_gain, frame.compensated)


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

    Simulated unless `hardware` names real sensors. drone: "sim" (a simulated Tello flown round `path`, default
    a loop in the grid) or "kinematic" (moved along `path` at `speed` m/s; no take-off wait). `faults`: a
    FaultPlan (the simulator's fault injection) for the simulated sensors; `world`: WorldSettings overrides.
    """
    import torch

    from collector.hardware import load_hardware
    from collector.rig import Rig, RigOptions

    trained = load_checkpoint(model_path)
    grid = grid if isinstance(grid, Grid) else load_grid(grid or DEFAULT_GRID)
    hw = load_hardware(hardware)
    hw.check_against(grid)
    if not hw.sensors:
        clock = clock or SimClock(speed=1.0)
        if isinstance(clock, SimClock) and not clock.realtime:
            raise ValueError("run_live needs a real-time clock (SimClock(speed=...) or WallClock), not lockstep")
        if drone not in ("sim", "kinematic"):
            raise ValueError(f"run_live: drone must be 'sim' or 'kinematic', got {drone!r}")
    frames: queue.Queue[tuple[CsiFrame, float]] = queue.Queue()  # with a wall receive stamp, for latency
    opts = RigOptions(drone=None if hw.sensors else drone, seed=seed, session=session, world=world or {},
                      faults=faults, clock=clock, autopilot=True, path=path, path_speed=speed,
                      on_frame=lambda frame: frames.put((frame, time.perf_counter())))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # batch-1 inference gains nothing from threads; spinning OpenMP workers starve I/O
    rig = log = None
    try:
        rig = Rig(grid, hw, opts)
        if rerun_path or viewer:
            from localization.live_log import LiveLog

            log = LiveLog(grid, rerun_path, viewer)
        return _stream(trained, rig.sensors, frames, rig.clock, rate_hz, duration_s, out, rig.truth, log)
    finally:
        if log:
            log.close()
        if rig:
            rig.close()
        torch.set_num_threads(threads)


def warm_up(trained: Trained, n_sensors: int) -> None:
    """Pay the slow first calls before the stream starts: torch's, and the fingerprint memory's one index per
    sensor pattern (models.sensor_memory), so that a pattern a lost frame makes is not built mid-flight."""
    for pattern in itertools.product((False, True), repeat=n_sensors):
        if any(pattern):
            trained.predict(np.ones((2, n_sensors, trained.model.f), np.float32), np.tile(np.array(pattern), (2, 1)))


def _stream(trained: Trained, sensors: Sensors, frames: queue.Queue, clock: Clock, rate_hz: float,
            duration_s: float | None, out: TextIO, truth: Any, log: Any) -> LiveStats:
    stats = LiveStats()
    sensor_ids = list(sensors.ids)
    capture_id = f"live-{uuid.uuid4().hex[:8]}"
    n = int(math.ceil((duration_s + 5.0) * rate_hz)) if duration_s is not None else 2**31 - 1
    warm_up(trained, len(sensor_ids))
    t0 = clock.now()
    core = LiveLocalizer(trained, sensor_ids, rate_hz, t_start=t0)
    acked = sensors.start_capture(capture_id, n, rate_hz)
    for sid in sorted(set(sensor_ids) - acked):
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
                batch.append(frames.get(timeout=wait))
                while True:
                    batch.append(frames.get_nowait())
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
        sensors.stop_capture()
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
