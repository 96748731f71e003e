"""A CSI sensor on USB: read its serial console (esp-csi / esp-radar lines among log text) with pyserial.

Lines that are not CSI (boot log, prompts, half lines after a reset) are counted per reason and skipped.
Each frame is stamped with `host_time = clock.now()` when its line is complete.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator

import serial

from collector.clock import Clock
from collector.csi.frame import CsiFrame
from collector.csi.parse import MAX_LINE_CHARS, ParseOptions, ParseStats, try_parse_line


class SerialLink:
    def __init__(self, port: str, clock: Clock, sensor_id: int = 0, baudrate: int = 921600, timeout: float = 0.1,
                 fmt: str | None = None, options: ParseOptions | None = None, link: serial.SerialBase | None = None):
        """`port` is a device path or any pyserial URL; `link` injects an already open port."""
        self.clock = clock
        self.sensor_id = sensor_id
        self.fmt = fmt
        self.options = options or ParseOptions()
        self.stats = ParseStats()
        try:
            self._serial = link or serial.serial_for_url(port, baudrate=baudrate, timeout=timeout)
        except serial.SerialException as exc:
            raise OSError(f"cannot open CSI sensor serial port {port!r}: {exc}") from exc
        self._pending = b""

    def write_line(self, command: str) -> None:
        """Send one console command (e.g. esp-radar's `radar --csi_output_type LLFT`)."""
        self._serial.write(command.encode("ascii") + b"\n")

    def _lines(self, stop: threading.Event | None, idle_timeout: float | None) -> Iterator[bytes]:
        idle = 0.0
        timeout = self._serial.timeout or 0.1
        while stop is None or not stop.is_set():
            chunk = self._serial.read(max(1, self._serial.in_waiting))
            if not chunk:
                idle += timeout
                if idle_timeout is not None and idle >= idle_timeout:
                    return
                continue
            idle = 0.0
            self._pending += chunk
            *complete, self._pending = self._pending.split(b"\n")
            yield from complete
            if len(self._pending) > MAX_LINE_CHARS:  # no newline in sight: garbage on the wire
                self.stats.oversized += 1
                self._pending = b""

    def frames(self, max_frames: int | None = None, stop: threading.Event | None = None,
               idle_timeout: float | None = None) -> Iterator[CsiFrame]:
        """Yield CsiFrames until `max_frames`, `stop`, or `idle_timeout` seconds without a byte."""
        count = 0
        for line in self._lines(stop, idle_timeout):
            result = try_parse_line(line, self.fmt, self.sensor_id, self.clock.now(), self.options)
            if isinstance(result, str):
                setattr(self.stats, result, getattr(self.stats, result) + 1)
                if result == "not_csi" and line.strip().startswith(b"type,"):
                    self.stats.headers += 1
                continue
            self.stats.parsed += 1
            count += 1
            yield result
            if max_frames is not None and count >= max_frames:
                return

    def close(self) -> None:
        self._serial.close()

    def __enter__(self) -> SerialLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
