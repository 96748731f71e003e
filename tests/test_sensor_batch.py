"""The CSIB protocol extension: simulated sensors pack the frames due at one moment into one datagram."""

from __future__ import annotations

import numpy as np
import pytest
from _sensors import capture
from test_sensor_udp import synthetic

from collector.clock import SimClock
from collector.sensors import protocol as p
from collector.sensors.client import SensorClient
from collector.sensors.server import SensorServer


def test_batch_messages_round_trip_and_refuse_bad_counts() -> None:
    assert p.decode(p.encode(p.Start("c1", 500, 50.0, batch=True))) == p.Start("c1", 500, 50.0, True)
    assert p.encode(p.Start("c1", 5, 50.0)) == b"START c1 5 50"  # what a real sensor sees: unchanged
    lines = [b"CSI_DATA,1,2", b"CSI_DATA,3,4"]
    assert p.is_batch(p.encode_batch(lines)) and p.decode_batch(p.encode_batch(lines)) == lines
    for bad in (b"CSIB 3\nCSI_DATA,1", b"CSIB x\nCSI_DATA,1", b"CSIB\nCSI_DATA,1"):
        with pytest.raises(p.ProtocolError):
            p.decode_batch(bad)
    assert p.decode_stamped_batch(p.encode_batch(lines, sent_at=0.1 + 0.2)) == (lines, 0.1 + 0.2)  # to the bit
    assert p.decode_stamped_batch(p.encode_batch(lines)) == (lines, None)
    for bad in (b"CSIB 1 nan\nCSI_DATA,1", b"CSIB 1 soon\nCSI_DATA,1", b"CSIB 1 2.0 3\nCSI_DATA,1"):
        with pytest.raises(p.ProtocolError):
            p.decode_stamped_batch(bad)
    with pytest.raises(p.ProtocolError):
        p.decode(b"START c1 5 50 fast")
    with pytest.raises(p.ProtocolError):
        p.encode_batch([])


def _capture(batch: bool) -> tuple[dict, dict]:
    clock = SimClock()
    servers = {sid: SensorServer(sid, synthetic(sid), clock, loss=0.05, seed=sid) for sid in (1, 2)}
    client = SensorClient({sid: s.address for sid, s in servers.items()}, clock, simulated=batch)
    try:
        result = capture(client, clock, "b1", 300, 50.0, timeout_s=10.0, step=lambda dt: clock.sleep(0.2))
        return result, {sid: s.sent_datagrams for sid, s in servers.items()}
    finally:
        client.close()
        for s in servers.values():
            s.close()


def test_batched_capture_gives_the_frames_of_one_line_per_datagram() -> None:
    single, single_dgrams = _capture(batch=False)
    batched, batched_dgrams = _capture(batch=True)
    assert single.complete and batched.complete
    for sid in (1, 2):
        a, b = single.frames[sid], batched.frames[sid]
        assert [f.seq for f in a] == [f.seq for f in b] and len(a) == single.stats[sid].frames
        assert all(np.array_equal(x.csi, y.csi) and x.host_time == y.host_time for x, y in zip(a, b, strict=True))
        assert batched.stats[sid].lost == single.stats[sid].lost > 0
        assert single_dgrams[sid] == len(a) and batched_dgrams[sid] <= len(a) / 5  # ~10 frames per 0.2 s step
