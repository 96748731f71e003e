"""Tello SDK 2.0 emulator flown by stock djitellopy 2.5.0 (and by `TelloDrone`) over real UDP.

djitellopy binds 8889/8890 (and PyAV 11111) once per process and keeps one reply list per host
IP, so: one module-wide `Tello`, a lock file so two pytest processes never fight over the ports
(skip when busy), a fresh emulator per test with djitellopy's per-host entry reset.
"""

import logging
import math
import time
from pathlib import Path

import numpy as np
import pytest

dt = pytest.importorskip("djitellopy.tello")

from _tello import port_free, tello_ports  # noqa: E402

from collector.clock import SimClock, WallClock  # noqa: E402
from collector.drone.tello import TelloDrone  # noqa: E402
from collector.grid_file import load_grid  # noqa: E402
from collector.sim.drone import SimFaults, SimTello, SimTelloSettings  # noqa: E402
from collector.sim.tello_emulator import (  # noqa: E402
    H264Encoder,
    TelloEmulator,
    format_state,
    h264_available,
    udp_chunks,
)

HOST = "127.0.0.1"  # djitellopy matches replies by exact IP
GRID = load_grid(Path(__file__).resolve().parents[1] / "grids" / "quick.yaml")


def wait_for(cond, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.02)
    return False


@pytest.fixture(scope="module")
def tello():
    with tello_ports():
        level = dt.Tello.LOGGER.level
        dt.Tello.LOGGER.setLevel(logging.WARNING)
        t = dt.Tello(HOST, retry_count=1)
        yield t
        t.is_flying = t.stream_on = False  # so its __del__/end() sends nothing to a stopped emulator
        dt.Tello.LOGGER.setLevel(level)


def make_rig(tello, speed=5.0, video=False, **settings):
    clock = SimClock(speed=speed)
    drone = SimTello(clock, GRID, SimTelloSettings(pad=(3.0, 3.0), **settings), faults=SimFaults(tof_dropout_rate=0.0))
    emu = TelloEmulator(drone, clock, video=video).start()
    dt.drones[HOST] = {"responses": [], "state": {}}  # a TelloDrone's end() may have removed it
    tello.address, tello.is_flying, tello.stream_on = emu.address, False, False
    return emu, drone, clock


@pytest.fixture
def rig(tello):
    emu, drone, clock = make_rig(tello)
    yield tello, emu, drone, clock
    emu.stop()


# -- pure pieces -----------------------------------------------------------------------------------


def test_lockstep_clock_is_refused_realtime_clocks_are_fine():
    with pytest.raises(ValueError, match="real-time clock"):
        TelloEmulator(SimTello(SimClock(), GRID), SimClock())
    for clock in (WallClock(), SimClock(speed=1.0)):
        emu = TelloEmulator(SimTello(clock, GRID), clock, video=False)
        assert emu.address[0] == HOST and emu.address[1] not in (0, 8889)
        emu.stop()
        assert emu.address[1] > 0  # still known after stop


def test_state_line_is_exactly_what_djitellopy_parses():
    drone = SimTello(SimClock(speed=1.0), GRID)
    st = drone.state()
    line = format_state(st, templ=50, temph=53, baro_m=51.234, flight_time_s=7)
    assert line.endswith(";\r\n") and line.isascii()
    parsed = dt.Tello.parse_state(line)
    assert list(parsed) == ["pitch", "roll", "yaw", "vgx", "vgy", "vgz", "templ", "temph", "tof", "h", "bat",
                            "baro", "time", "agx", "agy", "agz"]
    assert (parsed["tof"], parsed["h"], parsed["bat"], parsed["templ"], parsed["time"]) == (10, 0, 100, 50, 7)
    assert parsed["baro"] == 51.23 and parsed["agz"] == -1000.0


def test_udp_chunks_keep_order_and_the_1460_byte_limit():
    data = bytes(range(256)) * 20
    chunks = udp_chunks(data)
    assert max(map(len, chunks)) == 1460 and b"".join(chunks) == data and len(chunks) == 4


@pytest.mark.skipif(not h264_available(), reason="PyAV has no libx264")
def test_h264_repeats_sps_pps_idr_each_gop_and_round_trips_grey():
    import av

    encoder = H264Encoder(320, 240, fps=30, gop=5)
    image = np.full((240, 320), 120, np.uint8)
    image[60:180, 100:220] = 30
    units = [encoder.encode(image) for _ in range(6)]
    nal_types = [[b[i + 3] & 0x1F for i in range(len(b) - 3) if b[i:i + 3] == b"\x00\x00\x01"] for b in units]
    assert {7, 8, 5} <= set(nal_types[0]) and {7, 8, 5} <= set(nal_types[5]) and 7 not in nal_types[1]
    decoder = av.CodecContext.create("h264", "r")
    frames = [f for b in units for p in decoder.parse(b) for f in decoder.decode(p)]
    grey = frames[0].to_ndarray(format="gray")
    assert grey.shape == (240, 320) and np.abs(grey.astype(int) - image).mean() < 3


def test_forward_camera_is_a_flat_960x720_placeholder():
    clock = SimClock(speed=1.0)
    emu = TelloEmulator(SimTello(clock, GRID), clock, video=False)
    assert emu._camera_image().shape == (720, 960)
    emu.downvision = 1
    assert emu._camera_image().shape == (240, 320)
    emu.stop()


# -- stock djitellopy ------------------------------------------------------------------------------


def test_stock_djitellopy_connects_queries_takes_off_rcs_and_lands(rig):
    tello, emu, drone, clock = rig
    assert tello.send_command_with_return("takeoff") == "error"  # not in SDK mode yet
    assert not drone.is_flying
    tello.connect()
    assert emu.received[-1] == "command" and tello.get_battery() == 100
    assert tello.query_battery() == 100 and tello.query_distance_tof() == 10.0
    assert tello.send_read_command("height?") == "0dm" and tello.query_sdk_version() == "20"
    assert tello.query_attitude() == {"pitch": 0, "roll": 0, "yaw": 0}
    assert tello.send_command_with_return("flyaway") == "error"
    tello.takeoff()
    assert drone.is_flying and wait_for(lambda: tello.get_height() >= 70)
    x0 = drone.true_pose_now()[0]
    tello.send_rc_control(0, 60, 0, 0)  # no reply: the next answers must still be their own
    assert tello.query_battery() == drone.state().battery
    assert tello.send_read_command("sn?") == emu.serial
    assert emu.received.count("rc 0 60 0 0") == 1
    assert wait_for(lambda: drone.true_pose_now()[0] - x0 > 0.2)  # yaw 0: forward is room +x
    state = tello.get_current_state()
    assert 60 <= state["tof"] <= 100 and state["bat"] >= 95 and state["agz"] < -900
    tello.send_rc_control(0, 0, 0, 0)
    tello.land()
    assert drone.mode == "landed" and wait_for(lambda: tello.get_height() == 0)
    assert tello.send_command_with_return("land") == "error Motor stop"


def test_error_replies_for_bad_arguments_and_low_battery(rig):
    tello, emu, drone, clock = rig
    tello.connect()
    assert tello.send_command_with_return("rc 0 0 0 150") == "error"  # out of range: answered
    assert tello.send_command_with_return("speed 5") == "error"
    assert tello.send_command_with_return("speed 50") == "ok" and tello.send_read_command("speed?") == "50.0"
    assert tello.send_command_with_return("forward 50") == "error Motor stop"  # on the ground
    assert tello.send_command_with_return("downvision 2") == "error"
    drone.battery = 5.0
    with pytest.raises(dt.TelloException, match="error"):
        tello.takeoff()
    tello.is_flying = False
    assert not drone.is_flying


def test_auto_land_after_15_s_without_commands(tello):
    emu, drone, clock = make_rig(tello, speed=20.0)  # 15 s of sim time in 0.75 s
    try:
        tello.connect()
        tello.takeoff()
        assert drone.is_flying and emu.received[-1] == "takeoff"
        end = time.monotonic() + 3.0
        while drone.mode not in ("landing", "landed") and time.monotonic() < end:
            time.sleep(0.002)
        quiet = clock.now() - emu.last_command_time  # since the takeoff datagram arrived
        assert drone.mode in ("landing", "landed") and 15.0 <= quiet <= 15.5
        assert wait_for(lambda: tello.get_height() == 0 and tello.get_current_state()["tof"] <= 15)
        tello.is_flying = False
    finally:
        emu.stop()


def test_distance_and_turn_commands_fly_their_distance(rig):
    tello, emu, drone, clock = rig
    tello.connect()
    tello.takeoff()
    x0, y0, _, yaw0 = drone.true_pose_now()
    tello.move_forward(50)
    x1, y1, _, _ = drone.true_pose_now()
    assert math.hypot(x1 - x0 - 0.5, y1 - y0) < 0.06
    tello.rotate_clockwise(90)
    assert abs(drone.true_pose_now()[3] - yaw0 - 90) < 4
    tello.emergency()  # djitellopy does not wait, but the Tello answers: that "ok" is left over
    assert wait_for(lambda: drone.mode == "landed") and not tello.is_flying
    assert dt.drones[HOST]["responses"] == [b"ok"]


def test_telloDrone_flies_the_emulator(tello):
    emu, drone, clock = make_rig(tello)
    try:
        td = TelloDrone(HOST, clock, command_port=emu.address[1], video=False, retry_count=1)
        td.connect()
        td.takeoff()
        assert td.is_flying and wait_for(lambda: td.state().height_cm >= 70)
        x0 = drone.true_pose_now()[0]
        vgx = []
        for _ in range(15):  # 1.5 s of clock time at rc fb 80
            td.send_rc(0, 80, 0, 0)
            td.keepalive()
            vgx.append(td.state().vgx)
            clock.sleep(0.1)
        td.send_rc(0, 0, 0, 0)
        assert drone.true_pose_now()[0] - x0 > 0.6 and max(vgx) > 40
        assert td.state().age(clock.now()) < 0.5
        drone.faults.stale_state = True  # on the wire: state packets stop
        time.sleep(0.5)
        assert td.state().age(clock.now()) > 1.5
        drone.faults.stale_state = False
        assert wait_for(lambda: td.state().age(clock.now()) < 0.5)
        td.land()
        assert drone.mode == "landed" and not td.is_flying
        td.disconnect()
    finally:
        emu.stop()


@pytest.mark.skipif(not h264_available(), reason="PyAV has no libx264: the emulator streams no video")
def test_djitellopy_frame_reader_decodes_the_downward_camera(tello):
    if not port_free(11111):
        pytest.skip("UDP port 11111 is busy")
    emu, drone, clock = make_rig(tello, video=True, wind_accel_std=0.0)
    try:
        tello.connect()
        tello.takeoff()  # at 0.8 m several floor markers are in view
        tello.set_video_direction(1)
        tello.streamon()
        reader = tello.get_frame_read()
        assert wait_for(lambda: reader.frame.shape == (240, 320, 3), timeout=5.0)
        grey = reader.frame[..., 0].astype(float)
        rendered = drone.frame().image.astype(float)
        assert grey.std() > 20 and np.corrcoef(grey.ravel(), rendered.ravel())[0, 1] > 0.8
        reader.stop()  # its decode loop exits on the next frame, releasing port 11111
        reader.worker.join(2.0)
        assert not reader.worker.is_alive()
        tello.streamoff()
        tello.land()
    finally:
        emu.stop()
