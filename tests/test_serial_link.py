"""The USB serial transport, through a pseudo-terminal: CSI lines among log text."""

from __future__ import annotations

import os
import threading

import numpy as np
from _paths import CSI_FIXTURES

from collector.clock import SimClock
from collector.csi.parse import parse_line
from collector.sensors.serial_link import SerialLink

TOOL = CSI_FIXTURES / "esp32-csi-tool_example.csv"


def test_serial_link_reads_csi_among_log_text() -> None:
    master, slave = os.openpty()
    clock = SimClock(start=12.5)
    lines = TOOL.read_text().splitlines()
    stream = (
        b"ets Jun  8 2016 00:22:57\r\nrst:0x1 (POWERON_RESET)\r\n" + lines[0].encode() + b"\r\n"
        + b"".join(line.encode() + b"\r\n" for line in lines[1:11])
        + b"I (1234) wifi: \xff\xfe garbled\r\n" + lines[11].encode()[:100] + b"\r\n" + lines[12].encode() + b"\n"
    )
    link = SerialLink(os.ttyname(slave), clock, sensor_id=3, baudrate=115200, timeout=0.05)
    try:
        writer = threading.Thread(target=lambda: [os.write(master, stream[i:i + 256])
                                                  for i in range(0, len(stream), 256)])
        writer.start()
        frames = list(link.frames(max_frames=11, idle_timeout=2.0))
        writer.join()
    finally:
        link.close()
        os.close(master)
        os.close(slave)
    assert len(frames) == 11
    assert all(f.sensor_id == 3 and f.host_time == 12.5 and f.fmt == "csi-tool" for f in frames)
    expected = [parse_line(line) for line in lines[1:11] + lines[12:13]]
    for got, want in zip(frames, expected, strict=True):
        np.testing.assert_array_equal(got.raw, want.raw)
    assert link.stats.parsed == 11 and link.stats.headers == 1 and link.stats.truncated == 1
    assert link.stats.not_csi == 3 and link.stats.non_utf8 == 1


def test_serial_link_idle_timeout_returns() -> None:
    master, slave = os.openpty()
    link = SerialLink(os.ttyname(slave), SimClock(), timeout=0.05)
    try:
        assert list(link.frames(idle_timeout=0.2)) == []
    finally:
        link.close()
        os.close(master)
        os.close(slave)
