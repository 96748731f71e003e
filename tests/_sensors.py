"""The mission's capture loop without a drone, for tests of the Sensors adapters."""

from __future__ import annotations

from collections.abc import Callable

from collector.clock import Clock
from collector.ports import CaptureResult, Sensors


def capture(sensors: Sensors, clock: Clock, capture_id: str, n: int, rate: float, timeout_s: float,
            step: Callable[[float], None] | None = None) -> CaptureResult:
    """start_capture, then poll and sleep one frame period (or call `step`) until done or `timeout_s`, stop."""
    step = step or clock.sleep
    t0 = clock.now()
    sensors.start_capture(capture_id, n, rate)
    while not sensors.poll() and clock.now() - t0 < timeout_s:
        step(1.0 / rate)
    return sensors.stop_capture()
