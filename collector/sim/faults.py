"""Fault injection for the simulator (and so for the tests): one `FaultPlan` per run.

Faults are windows of simulated time, so a test says *when* something goes wrong and the real
mission code has to cope: markers hidden from the camera, the camera seeing a wrong place (a
bogus estimate), sensors falling silent, datagrams corrupted, duplicated or reordered. Drone-side
switches (ToF dropouts, battery drain, command latency, stale state) live in
`collector.drone.sim.SimFaults`; `FaultPlan.drone` carries them.
"""

from __future__ import annotations

import random
from collections import Counter
from dataclasses import dataclass, field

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
    drone: object | None = None  # collector.drone.sim.SimFaults
    seed: int = 0
    injected: Counter = field(default_factory=Counter)  # what actually happened, for the logs and tests


class FaultyCamera:
    """Wraps the simulated camera: hides the markers or renders from a wrong place in fault windows."""

    def __init__(self, camera, plan: FaultPlan, clock):
        self.camera, self.plan, self.clock = camera, plan, clock
        self._rng = np.random.default_rng(plan.seed)

    def render(self, position, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
        t = self.clock.now()
        if _active(self.plan.hide_markers, t):
            self.plan.injected["markers_hidden_frames"] += 1
            return np.clip(120 + self._rng.normal(0, 3, (240, 320)), 0, 255).astype(np.uint8)
        pos = np.array(position, dtype=float)
        for t0, t1, dx, dy in self.plan.vision_offset:
            if t0 <= t < t1:
                self.plan.injected["vision_offset_frames"] += 1
                pos[:2] += (dx, dy)
        return self.camera.render(pos, yaw_deg, pitch_deg, roll_deg)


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
