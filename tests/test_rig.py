"""The rig: registries, serial sensors from a hardware file, mixed sensor set-ups through SensorGroup, and a seeded
flight that repeats bit for bit."""

from __future__ import annotations

from collections import Counter
from dataclasses import replace

import numpy as np
import pytest
from _missions import QUICK, fly
from _sensors import capture

from collector.clock import SimClock, WallClock
from collector.csi.frame import CsiFrame
from collector.drone.base import DroneError
from collector.grid_file import load_grid
from collector.hardware import SensorLink, parse_hardware
from collector.ports import Sensors
from collector.recording import read_run
from collector.rig import Rig, RigOptions, SensorGroup, hardware_sensors, make_drone, make_sensors
from collector.sensors.client import SensorClient
from collector.sensors.server import SensorServer
from collector.sim.console_sensors import emulate_serial_sensors
from collector.sim.sensors import SimSensors
from collector.sim.world import WorldSettings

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


NETWORK = {"topology": "direct", "ssid": "TELLO-5A3CE1", "drone_mac": "auto"}
FAST = {"boot_timeout_s": 8, "join_timeout_s": 5, "csi_timeout_s": 5}  # wall seconds: generous on a busy machine


def test_serial_sensors_are_a_registered_kind_built_from_the_hardware_file():
    """A serial sensor becomes a console_test adapter on that port; a port that is not there is named in check."""
    hw = parse_hardware({"network": NETWORK, "console": FAST, "sensors": [{"id": 1, "serial": "/dev/ttyUSB97"}]},
                        "hw.yaml")
    rig = Rig(QUICK_GRID, hw, RigOptions(drone=None))
    try:
        assert isinstance(rig.clock, WallClock) and rig.sensors.ids == (1,)
        assert rig.sensors_meta == [{"id": 1, "position": [0.8, 0.8, 2.45], "kind": "serial", "simulated": False,
                                     "address": "/dev/ttyUSB97", "firmware": "esp-radar console_test",
                                     "drone_mac": None}]
        problem = rig.sensors.check()[1]
        assert problem.startswith("sensor 1 (/dev/ttyUSB97): cannot open the serial port") and "dialout" in problem
    finally:
        rig.close()


def test_emulated_serial_sensors_need_a_simulated_drone_and_a_real_time_clock():
    hw = parse_hardware({"network": NETWORK, "sensors": [{"id": 1, "serial": "emulated"}]}, "hw.yaml")
    with pytest.raises(ValueError, match=r"hw.yaml: `serial: emulated` sensors measure the simulated drone"):
        Rig(QUICK_GRID, hw, RigOptions(drone=None))
    with pytest.raises(ValueError, match="the console emulator needs a real-time clock"):
        Rig(QUICK_GRID, hw, RigOptions(clock=SimClock()))
    with pytest.raises(ValueError, match="serial sensors need a real-time clock"):
        Rig(QUICK_GRID, replace(hw, sensors=(SensorLink(1, serial="/dev/ttyUSB97"),)), RigOptions(clock=SimClock()))
    with pytest.raises(ValueError, match=r"sensors \[1\] have `serial: emulated`: emulated boards need a simulated"):
        make_sensors("serial", grid=QUICK_GRID, clock=WallClock(), links=hw.sensors, hw=hw)


def test_mixed_serial_and_udp_sensors_capture_as_one(tmp_path):
    """Sensors 1 and 2 emulated console_test boards over pyserial, sensor 3 a simulated UDP sensor: one SensorGroup,
    one capture, every sensor's frames from the same simulated drone; live streaming through the serial adapter."""
    clock = SimClock(speed=2.0)
    truth = lambda t: (3.0, 3.0, 1.0, 0.0)  # noqa: E731
    sim = SimSensors(QUICK_GRID, truth, clock, WorldSettings(seed=2))
    hw = parse_hardware({"network": NETWORK, "console": FAST,
                         "sensors": [{"id": 1, "serial": "emulated"}, {"id": 2, "serial": "emulated"},
                                     {"id": 3, "host": "127.0.0.1", "port": sim.addresses[3][1]}]}, "mixed.yaml")
    hw, closer = emulate_serial_sensors(hw, QUICK_GRID, truth, clock, WorldSettings(seed=2))
    sensors = hardware_sensors(QUICK_GRID, hw, clock, emulated={1, 2})
    live = None
    try:
        assert isinstance(sensors, SensorGroup) and sensors.ids == (1, 2, 3)
        assert [(d["kind"], d["simulated"]) for d in sensors.describe()] == [("serial", True)] * 2 + [("udp", False)]
        # as the mission does: ask up to three times (one STATUS datagram, 0.2 s, on a loaded machine)
        assert any(sensors.check() == {1: None, 2: None, 3: None} for _ in range(3))
        result = capture(sensors, clock, "mixed-1", 50, 50.0, timeout_s=6.0)
        assert not result.not_started
        for sid in (1, 2, 3):
            # serial captures are cut by host receive time: a starved reader thread gets fewer, never more
            assert 10 <= len(result.frames[sid]) <= 50 and all(f.sensor_id == sid for f in result.frames[sid])
        sensors.close()  # a port has one reader: now the live adapter's
        streamed: list[CsiFrame] = []
        live = make_sensors("serial", grid=QUICK_GRID, clock=clock, links=hw.sensors[:1], hw=hw,
                            on_frame=streamed.append)
        assert live.check() == {1: None}
        live_result = capture(live, clock, "live-1", 10**6, 50.0, timeout_s=1.0)
        assert live_result.frames[1] == [] and len(streamed) > 20 and {f.sensor_id for f in streamed} == {1}
    finally:
        if live is not None:
            live.close()
        sensors.close()
        closer()
        sim.close()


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
