"""Fault injection for the simulator (and so for the tests): one `FaultPlan` per run.

Faults are windows of simulated time, so a test says *when* something goes wrong and the real
mission code has to cope: markers hidden from the camera, the camera seeing a wrong place (a
bogus estimate) or repeating an old image (a frozen video stream), sensors falling silent,
datagrams corrupted, duplicated or reordered. Drone-side switches (ToF dropouts, battery drain,
command latency, stale state, wind) live in `collector.sim.drone.SimFaults`; `FaultPlan.drone`
carries them for the whole run, `drone_windows` flips them for a while. `FaultyDrone` (what
`wrap_drone` returns) applies the windows, adds ToF spikes to the state the host reads and jumps
the simulated clock, all at the moments the mission looks at the drone's state.
"""

from __future__ import annotations

import dataclasses
import random
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np

Window = tuple[float, float]


def _active(windows: list[Window], t: float) -> bool:
    return any(a <= t < b for a, b in windows)


@dataclass
class FaultPlan:
    hide_markers: list[Window] = field(default_factory=list)  # camera sees a blank floor
    vision_offset: list[tuple[float, float, float, float]] = field(default_factory=list)  # (t0, t1, dx, dy)
    silent_sensors: dict[int, list[Window]] = field(default_factory=dict)  # sensor id -> windows
    corrupt_rate: float = 0.0  # share of CSI datagrams with bytes flipped or cut
    duplicate_rate: float = 0.0
    reorder_rate: float = 0.0  # share of datagrams held back and sent after the next one
    freeze_video: list[Window] = field(default_factory=list)  # camera repeats the image seen before the window
    tof_spikes: list[tuple[float, float, int]] = field(default_factory=list)  # (t0, t1, cm added to the ToF)
    drone_windows: list[tuple[float, float, str, Any]] = field(default_factory=list)  # (t0, t1, SimFaults field, value)
    clock_jumps: list[tuple[float, float]] = field(default_factory=list)  # (at t, seconds): SimClock.jump once
    drone: object | None = None  # collector.sim.drone.SimFaults, for the whole run
    seed: int = 0
    injected: Counter = field(default_factory=Counter)  # what actually happened, for the logs and tests

    def wrap_drone(self, drone, clock) -> FaultyDrone:
        """The simulated drone as the host sees it under this plan."""
        return FaultyDrone(drone, self, clock)


class FaultyCamera:
    """Wraps the simulated camera: hides the markers or renders from a wrong place in fault windows."""

    def __init__(self, camera, plan: FaultPlan, clock):
        self.camera, self.plan, self.clock = camera, plan, clock
        self._rng = np.random.default_rng(plan.seed)
        self._last: np.ndarray | None = None

    def render(self, position, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
        t = self.clock.now()
        if _active(self.plan.freeze_video, t) and self._last is not None:
            self.plan.injected["video_frozen_frames"] += 1
            return self._last
        if _active(self.plan.hide_markers, t):
            self.plan.injected["markers_hidden_frames"] += 1
            return np.clip(120 + self._rng.normal(0, 3, (240, 320)), 0, 255).astype(np.uint8)
        pos = np.array(position, dtype=float)
        for t0, t1, dx, dy in self.plan.vision_offset:
            if t0 <= t < t1:
                self.plan.injected["vision_offset_frames"] += 1
                pos[:2] += (dx, dy)
        self._last = self.camera.render(pos, yaw_deg, pitch_deg, roll_deg)
        return self._last


class FaultyDrone:
    """A simulated drone seen through a fault plan; everything not overridden goes to the drone.

    Drone-side windows, ToF spikes and clock jumps are applied whenever the host reads the state
    (10 Hz in the mission), which is where a real host would first notice them."""

    def __init__(self, drone, plan: FaultPlan, clock):
        self.drone, self.plan, self.clock = drone, plan, clock
        fields_used = {f for _, _, f, _ in plan.drone_windows}
        unknown = fields_used - {f.name for f in dataclasses.fields(drone.faults)}
        if unknown:
            raise ValueError(f"FaultPlan.drone_windows: unknown SimFaults field(s) {sorted(unknown)}")
        self._base = {f: getattr(drone.faults, f) for f in fields_used}
        self._active: set[int] = set()
        self._jumped: set[int] = set()
        self._last_state_t: float | None = None

    def __getattr__(self, name: str):
        return getattr(self.drone, name)

    def _poll(self) -> None:
        p, t = self.plan, self.clock.now()
        for i, (at, dt) in enumerate(p.clock_jumps):
            if t >= at and i not in self._jumped:
                self._jumped.add(i)
                p.injected["clock_jumps"] += 1
                self.clock.jump(dt)
        t = self.clock.now()
        values = dict(self._base)
        for i, (t0, t1, name, value) in enumerate(p.drone_windows):
            if t0 <= t < t1:
                values[name] = value
                if i not in self._active:
                    self._active.add(i)
                    p.injected[f"drone_{name}_windows"] += 1
        for name, value in values.items():
            setattr(self.drone.faults, name, value)

    def state(self):
        self._poll()
        st = self.drone.state()
        t = self.clock.now()
        for t0, t1, delta_cm in self.plan.tof_spikes:
            if t0 <= t < t1 and st.tof_valid:
                if st.time != self._last_state_t:
                    self.plan.injected["tof_spike_samples"] += 1
                self._last_state_t = st.time
                return dataclasses.replace(st, tof_cm=max(10, st.tof_cm + int(delta_cm)))
        return st


class SensorFaults:
    """The `fault` hook of a simulated sensor's send path (`SensorServer.fault.outgoing`)."""

    def __init__(self, plan: FaultPlan, clock, sensor_id: int):
        self.plan, self.clock, self.sensor_id = plan, clock, sensor_id
        self._rng = random.Random(plan.seed * 7919 + sensor_id)
        self._held: bytes | None = None

    def outgoing(self, payload: bytes, seq: int) -> list[bytes]:
        p, t = self.plan, self.clock.now()
        if _active(p.silent_sensors.get(self.sensor_id, []), t):
            p.injected[f"sensor_{self.sensor_id}_silent_frames"] += 1
            return []
        out = [payload]
        r = self._rng.random
        if p.corrupt_rate and r() < p.corrupt_rate:
            p.injected["corrupted_datagrams"] += 1
            b = bytearray(payload)
            if r() < 0.5:
                b = b[: self._rng.randrange(1, len(b))]  # cut short
            else:
                for _ in range(4):
                    b[self._rng.randrange(len(b))] = self._rng.randrange(256)
            out = [bytes(b)]
        if p.duplicate_rate and r() < p.duplicate_rate:
            p.injected["duplicated_datagrams"] += 1
            out = out + out
        if self._held is not None:
            out, self._held = out + [self._held], None
        elif p.reorder_rate and r() < p.reorder_rate:
            p.injected["reordered_datagrams"] += 1
            self._held, out = out[-1], out[:-1]
        return out
