"""The sensor port for a set of console_test sensors (collector/sensors/console.py does one board).

`open_console_sensors(hw, grid, clock)` opens every serial sensor of a hardware file. The mission polls:
`start_capture` tags the capture on each board that streams, `poll` (non-blocking) says when every started
board has its frames or its window is over, `stop_capture` returns frames and per-sensor stats in the same
`CaptureResult` as the UDP client. `check` is the preflight: it waits until each board streams CSI from the
drone, then measures the rate, and returns one line per sensor with a problem (`rates` keeps what it measured).
With `on_frame` every frame from the drone goes to that callback as it arrives (`localize live`) instead of
into a capture. A port named `emulated` is a board the simulator puts on a pseudo-terminal
(collector/sim/console_sensors.py): the rig starts those before it opens the sensors.
"""

from __future__ import annotations

import time
from collections.abc import Collection

from collector.clock import Clock
from collector.grid import Grid
from collector.hardware import Hardware
from collector.ports import CaptureResult
from collector.sensors.client import FrameSink
from collector.sensors.console import ConsoleSensor, Opener, _open

EMULATED = "emulated"  # the `serial:` value of a board the simulator emulates (never a device)

WINDOW_SLACK = 1.15  # a capture's window: n / rate times this, plus WINDOW_GRACE_S (radio loss, USB latency)
WINDOW_GRACE_S = 0.3
MIN_RATE_SHARE = 0.5  # preflight: at least this share of the expected frame rate from the drone


class ConsoleSensors:
    def __init__(self, hw: Hardware, grid: Grid, clock: Clock, simulated: bool | Collection[int] = False,
                 opener: Opener = _open, on_frame: FrameSink | None = None):
        """`simulated`: True (all), or the ids of the emulated boards (for meta.json)."""
        links = hw.serial_sensors
        if not links:
            raise ValueError(f"{hw.source}: no serial sensors")
        if unstarted := [s.id for s in links if s.serial == EMULATED]:
            raise ValueError(f"{hw.source}: sensors {unstarted} have `serial: {EMULATED}`: emulated boards need a "
                             "simulated drone (collect --drone sim, or the Tello emulator), which starts them")
        if getattr(clock, "realtime", True) is False:  # a lockstep SimClock would stamp lines with frozen time
            raise ValueError("serial sensors need a real-time clock: WallClock or SimClock(speed=...)")
        self.clock, self.settings = clock, hw.console
        self.simulated = {s.id for s in links} if simulated is True else set(simulated or ())
        self.rate_hz = grid.capture.rate_hz
        self.positions = {s.id: list(s.position) for s in grid.room.sensors}
        self.sensors = {s.id: ConsoleSensor(s, hw.network, hw.console, self.rate_hz, clock, opener, on_frame)
                        for s in sorted(links, key=lambda s: s.id)}
        self.ids = tuple(self.sensors)
        self.rates: dict[int, float] = {}  # CSI frames/s from the drone, as the last check measured
        self._started: set[int] = set()
        self._capture: tuple[str, float] | None = None
        self._n = 0

    def describe(self) -> list[dict]:
        return [{"id": sid, "position": self.positions.get(sid), "kind": "serial", "address": s.port,
                 "simulated": sid in self.simulated, "firmware": "esp-radar console_test", "drone_mac": s.drone_mac}
                for sid, s in self.sensors.items()]

    def check(self, rate_window_s: float = 1.0) -> dict[int, str | None]:
        """Preflight (blocks, wall time): each board answers, joins and streams CSI from the drone at the rate."""
        st = self.settings
        budget = st.boot_timeout_s * 2 + st.join_timeout_s * 2 + st.csi_timeout_s + 2.0
        deadline = time.monotonic() + budget
        out = {sid: s.wait_ready(max(0.0, deadline - time.monotonic())) for sid, s in self.sensors.items()}
        healthy = [sid for sid, p in out.items() if p is None]
        start = {sid: self.sensors[sid].drone_frames for sid in healthy}
        t0 = self.clock.now()
        time.sleep(rate_window_s)
        elapsed = max(self.clock.now() - t0, 1e-6)  # clock seconds: the rate is per clock second (emulators)
        for sid in healthy:
            s = self.sensors[sid]
            rate = self.rates[sid] = (s.drone_frames - start[sid]) / elapsed
            if rate < MIN_RATE_SHARE * self.rate_hz:
                out[sid] = (f"{s.name}: {rate:.0f} CSI frames/s from the drone ({s.drone_mac}), expected "
                            f"~{self.rate_hz:.0f}; check the drone's distance and the channel's traffic, and the "
                            f"baud rate ({s.baud}: each frame is a ~450-byte line)")
        return out

    def start_capture(self, capture_id: str, n: int, rate_hz: float) -> set[int]:
        window = n / rate_hz * WINDOW_SLACK + WINDOW_GRACE_S
        self._capture, self._n = (capture_id, self.clock.now()), n
        self._started = {sid for sid, s in self.sensors.items() if s.begin(capture_id, n, rate_hz, window)}
        return set(self._started)

    def poll(self) -> bool:
        now = self.clock.now()
        return all(self.sensors[sid].finished(now) for sid in self._started)

    def stop_capture(self) -> CaptureResult:
        capture_id, t0 = self._capture or ("", self.clock.now())
        frames, stats = {}, {}
        for sid, s in self.sensors.items():
            frames[sid], stats[sid] = s.end()
        short = sorted(sid for sid in self.ids if len(frames[sid]) < self._n)  # "timed out": window over first
        self._capture = None
        return CaptureResult(capture_id, frames, stats, not short, short,
                             sorted(set(self.ids) - self._started), self.clock.now() - t0)

    def close(self) -> None:
        for s in self.sensors.values():
            s.close()

    def __enter__(self) -> ConsoleSensors:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_console_sensors(hw: Hardware, grid: Grid, clock: Clock, simulated: bool | Collection[int] = False,
                         on_frame: FrameSink | None = None) -> ConsoleSensors:
    """Every serial sensor of the hardware file, opened and configuring in the background."""
    return ConsoleSensors(hw, grid, clock, simulated, on_frame=on_frame)
