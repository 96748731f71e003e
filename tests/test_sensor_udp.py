"""Simulated sensors over real UDP on 127.0.0.1, driven by a lockstep SimClock."""

from __future__ import annotations

import socket
import threading

import numpy as np
import pytest
from _sensors import capture

from collector.clock import SimClock
from collector.csi.frame import CsiFrame
from collector.sensors import protocol as p
from collector.sensors.client import SensorClient
from collector.sensors.server import SensorServer


def synthetic(sensor_id: int):
    def source(seq: int, t: float) -> CsiFrame:
        k = np.arange(52)
        csi = (np.round(20 * np.cos(k / 5 + t)) + 1j * np.round(20 * np.sin(k / 7 + sensor_id))).astype(np.complex64)
        return CsiFrame(sensor_id=sensor_id, seq=seq, host_time=0.0, timestamp=int(t * 1e6), rssi=-50 - sensor_id,
                        noise_floor=-96, agc_gain=55 + seq % 3, fft_gain=-52, channel=11, secondary_channel=0, cwb=0,
                        first_word_invalid=False, csi=csi, raw=np.zeros(0, np.int8))
    return source


@pytest.fixture
def clock() -> SimClock:
    return SimClock()


def test_protocol_round_trip() -> None:
    for msg in (p.Start("cap-1", 500, 50.0), p.Stop("cap-1"), p.StatusRequest(), p.Ack("START", "cap-1"),
                p.Done("cap-1", 500), p.Status(2, "idle", None, 0), p.Error("bad thing")):
        assert p.decode(p.encode(msg)) == msg
    for bad in (b"START x", b"START a 5 -1", b"START a/b 5 50", b"\xff", b"", b"HELLO"):
        with pytest.raises(p.ProtocolError):
            p.decode(bad)


def test_three_sensors_500_frames_with_loss(clock: SimClock) -> None:
    losses = {1: 0.0, 2: 0.05, 3: 0.1}
    servers = {sid: SensorServer(sid, synthetic(sid), clock, loss=loss, seed=sid) for sid, loss in losses.items()}
    client = SensorClient({sid: s.address for sid, s in servers.items()}, clock)
    try:
        result = capture(client, clock, "p001", 500, 50.0, timeout_s=15.0)
        assert result.complete and not result.timed_out and not result.not_started
        assert 9.9 <= result.duration_s < 11.0  # 500 frames at 50 Hz, in simulated seconds
        for sid, server in servers.items():
            st, frames = result.stats[sid], result.frames[sid]
            assert st.sent == 500 and st.frames == len(frames) == 500 - server.dropped
            assert st.lost == server.dropped and st.duplicates == 0
            if losses[sid] == 0:
                assert st.lost == 0
            else:
                assert 0 < st.lost < 500 * losses[sid] * 2
            assert all(f.sensor_id == sid and f.agc_gain is not None and f.fft_gain == -52 for f in frames)
            assert [f.seq for f in frames] == sorted({f.seq for f in frames})
            times = np.array([f.host_time for f in frames])
            assert np.all(np.diff(times) >= 0) and times[-1] - times[0] > 9.0
        assert {s: st.state for s, st in client.status().items()} == {1: "idle", 2: "idle", 3: "idle"}
        again = capture(client, clock, "p002", 20, 50.0, timeout_s=5.0)  # sequence numbers keep counting
        assert again.complete and again.frames[1][0].seq == 500
    finally:
        client.close()
        for s in servers.values():
            s.close()


def test_unknown_sender_dropped_and_counted(clock: SimClock) -> None:
    server = SensorServer(1, synthetic(1), clock)
    client = SensorClient({1: server.address}, clock)
    intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        intruder.sendto(b"DONE x 1", client.address)
        result = capture(client, clock, "c1", 10, 50.0, timeout_s=5.0)
        assert result.complete and result.stats[1].frames == 10
        assert client.unknown_dropped == 1
    finally:
        intruder.close()
        client.close()
        server.close()


class DropFirstStart:
    """A proxy in front of a sensor that swallows the first START (a lost datagram)."""

    def __init__(self, target: tuple[str, int]):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.target, self.client, self.swallowed, self.running = target, None, 0, True
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()

    def run(self) -> None:
        while self.running:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            if addr == self.target:
                self.sock.sendto(data, self.client)
            else:
                self.client = addr
                if data.startswith(b"START") and not self.swallowed:
                    self.swallowed += 1
                    continue
                self.sock.sendto(data, self.target)

    def close(self) -> None:
        self.running = False
        self.thread.join()
        self.sock.close()


def test_unacknowledged_start_is_resent(clock: SimClock) -> None:
    server = SensorServer(1, synthetic(1), clock)
    proxy = DropFirstStart(server.address)
    client = SensorClient({1: proxy.sock.getsockname()}, clock, ack_timeout=0.1)
    try:
        result = capture(client, clock, "r1", 25, 50.0, timeout_s=5.0)
        assert proxy.swallowed == 1 and result.stats[1].start_resends == 1
        assert result.complete and result.stats[1].frames == 25
    finally:
        client.close()
        proxy.close()
        server.close()


def test_silent_sensor_times_out_cleanly(clock: SimClock) -> None:
    server = SensorServer(1, synthetic(1), clock)
    silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    silent.bind(("127.0.0.1", 0))  # a sensor that never answers
    client = SensorClient({1: server.address, 2: silent.getsockname()}, clock, ack_timeout=0.05, retries=2)
    try:
        result = capture(client, clock, "s1", 50, 50.0, timeout_s=3.0)
        assert not result.complete and result.timed_out == [2] and result.not_started == [2]
        assert result.stats[1].frames == 50 and result.stats[2].frames == 0 and result.stats[2].start_resends == 2
        assert client.status(timeout=0.1)[2] is None
    finally:
        client.close()
        server.close()
        silent.close()
