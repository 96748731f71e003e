"""The rig: registries, mixed sensor set-ups through SensorGroup, and a seeded flight that repeats bit for bit."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
from _missions import QUICK, fly
from _sensors import capture

from collector.clock import SimClock
from collector.csi.frame import CsiFrame
from collector.drone.base import DroneError
from collector.grid import load_grid
from collector.hardware import parse_hardware
from collector.ports import Sensors
from collector.recording import read_run
from collector.rig import Rig, RigOptions, SensorGroup, make_drone, make_sensors
from collector.sensors.client import SensorClient
from collector.sensors.server import SensorServer

QUICK_GRID = load_grid(QUICK)


def _source(sensor_id: int):
    def frame(seq: int, t: float) -> CsiFrame:
        csi = (np.arange(52) + 1j * sensor_id).astype(np.complex64)
        return CsiFrame(sensor_id=sensor_id, seq=seq, host_time=0.0, timestamp=int(t * 1e6), rssi=-50,
                        noise_floor=-96, agc_gain=55, fft_gain=-52, channel=11, secondary_channel=0, cwb=0,
                        first_word_invalid=False, csi=csi, raw=np.zeros(0, np.int8))
    return frame


def test_registries_name_what_they_know():
    with pytest.raises(DroneError, match="unknown drone kind 'rocket'; known: sim, tello"):
        make_drone("rocket")
    with pytest.raises(ValueError, match="unknown sensors kind 'carrier-pigeon'; known: serial, sim, udp"):
        make_sensors("carrier-pigeon", grid=QUICK_GRID, clock=SimClock())


def test_sensor_group_fans_out_over_adapters():
    """Two UDP adapters (sensors 1+2 and 3) as one Sensors: one capture, every sensor's frames, merged stats."""
    clock = SimClock()
    servers = {sid: SensorServer(sid, _source(sid), clock, loss=0.05 * (sid - 1), seed=sid) for sid in (1, 2, 3)}
    a = SensorClient({s: servers[s].address for s in (1, 2)}, clock, info={1: {"position": [0, 0, 2]}})
    b = SensorClient({3: servers[3].address}, clock)
    group = SensorGroup([a, b])
    try:
        assert isinstance(group, Sensors) and group.ids == (1, 2, 3)
        assert [d["id"] for d in group.describe()] == [1, 2, 3] and group.describe()[0]["position"] == [0, 0, 2]
        assert group.check() == {1: None, 2: None, 3: None}
        result = capture(group, clock, "g1", 60, 50.0, timeout_s=5.0)
        assert result.complete and not result.timed_out and not result.not_started
        for sid, server in servers.items():
            assert result.stats[sid].sent == 60 and len(result.frames[sid]) == 60 - server.dropped
            assert all(f.sensor_id == sid for f in result.frames[sid])
        assert sum(server.dropped for server in servers.values()) > 0
        with pytest.raises(ValueError, match="distinct sensor ids"):
            SensorGroup([a, a])
    finally:
        group.close()
        for s in servers.values():
            s.close()


def test_serial_sensors_are_a_registered_kind_with_a_clear_message():
    hw = parse_hardware({"sensors": [{"id": 1, "serial": "/dev/ttyUSB0"}]}, "hw.yaml")
    with pytest.raises(NotImplementedError, match=r"sensors \[1\] on serial ports"):
        Rig(QUICK_GRID, hw, RigOptions(drone="tello"))


def test_simulated_sensors_need_a_simulated_drone():
    with pytest.raises(ValueError, match="simulated sensors need a simulated drone"):
        Rig(QUICK_GRID, parse_hardware({}, "hw.yaml"), RigOptions(drone=None))


def test_seeded_quick_run_repeats_bit_for_bit(tmp_path):
    """Same seed, same grid: the same frames per point and sensor, and the same raw CSI (host times aside)."""
    runs = [read_run(fly(tmp_path / str(k), seed=3).run_dir).frames for k in (0, 1)]
    keys = []
    for f in runs:
        order = np.lexsort((f.seq, f.sensor_id, f.point_id))
        keys.append((f.point_id[order], f.sensor_id[order], f.seq[order], f.csi[order], f.agc_gain[order],
                     f.timestamp[order]))
    (pa, sa, qa, ca, ga, ta), (pb, sb, qb, cb, gb, tb) = keys
    counts = [Counter(zip(pp.tolist(), ss.tolist(), strict=True)) for pp, ss in ((pa, sa), (pb, sb))]
    assert counts[0] == counts[1] and len(counts[0]) == 8 * 3
    np.testing.assert_array_equal(qa, qb)
    np.testing.assert_array_equal(np.nan_to_num(ca), np.nan_to_num(cb))
    np.testing.assert_array_equal(np.nan_to_num(ga), np.nan_to_num(gb))
    np.testing.assert_array_equal(ta, tb)
