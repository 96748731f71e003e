"""Datagrams forged from a simulated sensor's own socket, as a spoofer on the network would send them (its
address, the capture's id): shared by tests/test_spoofed_datagrams.py and tests/test_soak.py."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from collector.csi.frame import CsiFrame
from collector.csi.write import ESP_RADAR, format_line
from collector.sensors import protocol as proto
from collector.sensors.server import SensorServer


@dataclasses.dataclass
class Sent:
    """The frame a simulated sensor has just sent: the `n`-th (from 1) of capture `capture_id`, to `addr`."""

    server: SensorServer
    addr: Any
    frame: CsiFrame
    seq: int
    n: int
    capture_id: str

    def forge_line(self, **fields: Any) -> None:
        """One well-formed CSI line: this frame with `fields` replaced, under a sequence number never used."""
        bad = dataclasses.replace(self.frame, **fields)
        self.server._sock.sendto(format_line(bad, ESP_RADAR, seq=self.seq + 10**6).encode("ascii"), self.addr)

    def forge_done(self, sent: int) -> None:
        """A DONE claiming the capture is over after `sent` frames."""
        self.server._sock.sendto(proto.encode(proto.Done(self.capture_id, sent)), self.addr)


def spoof_after_each_frame(monkeypatch: Any, forge: Callable[[Sent], None]) -> None:
    """Call `forge` after every frame each simulated sensor sends (the sensors then run in this process)."""
    monkeypatch.setenv("CIUAV_SIM_SENSORS", "thread")  # the patched servers must be this process's
    real_run, real_send = SensorServer._run, SensorServer._send_frame

    def run(server, msg, addr, *a):
        server._spoof = [msg.capture_id, 0]
        return real_run(server, msg, addr, *a)

    def send_frame(server, addr, frame, seq, batch=None):
        real_send(server, addr, frame, seq, batch)
        server._spoof[1] += 1
        forge(Sent(server, addr, frame, seq, server._spoof[1], server._spoof[0]))

    monkeypatch.setattr(SensorServer, "_run", run)
    monkeypatch.setattr(SensorServer, "_send_frame", send_frame)
