"""Serial sensors on stock console_test, against the pty emulator through pyserial: prompt, join, capture,
MAC filter, each fault, and each preflight failure with its message."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
import serial

from collector.clock import SimClock, WallClock
from collector.grid_file import load_grid
from collector.hardware import parse_hardware
from collector.sensors.console_port import ConsoleSensors
from collector.sim.console_emulator import FAIL, FOREIGN_MAC, ConsoleFaults
from collector.sim.console_sensors import start_console_emulators
from collector.sim.world import DRONE_MAC, WorldSettings

ROOT = Path(__file__).resolve().parents[1]
GRID = load_grid(ROOT / "grids" / "quick.yaml")
FAST = {"boot_timeout_s": 5, "join_timeout_s": 5, "csi_timeout_s": 4}  # wall seconds: generous on a busy machine


def _pose(t: float) -> tuple[float, float, float, float]:
    return (3.0 + 0.1 * np.sin(t), 3.0, 1.0, 0.0)


def _hw(ports: dict[int, str], network: dict | None = None, **console):
    return parse_hardware({"network": {"ssid": "TELLO-5A3CE1", **(network or {})},
                           "sensors": [{"id": i, "serial": p} for i, p in ports.items()],
                           "console": {**FAST, **console}}, "hw.yaml")


@pytest.fixture
def rig(request):
    """(sensors, emulators), the emulators started with the options the test passes (indirect parameter)."""
    kw = dict(getattr(request, "param", {}))
    network = kw.pop("network", None)
    clock = WallClock()
    ports, closer = start_console_emulators(GRID, _pose, clock, WorldSettings(loss_probability=0.0), **kw)
    sensors = ConsoleSensors(_hw(ports, network), GRID, clock, simulated=True)
    yield sensors, closer.emulators
    sensors.close()
    closer()


def _capture(sensors, cid="0-1", n=40, rate=50.0, timeout=6.0):
    started = sensors.start_capture(cid, n, rate)
    t0 = time.monotonic()
    while not sensors.poll() and time.monotonic() - t0 < timeout:
        time.sleep(0.02)
    return started, sensors.stop_capture()


def test_emulator_answers_like_the_firmware_through_pyserial():
    clock = WallClock()
    ports, closer = start_console_emulators(GRID, _pose, clock)
    try:
        with serial.serial_for_url(ports[1], baudrate=2_000_000, timeout=0.2) as port:
            time.sleep(0.4)
            assert port.read(8192).endswith(b"csi> ")  # opening the port flushed the boot log: the prompt is left
            port.write(b"restart\r\n")
            time.sleep(0.5)
            boot = port.read(8192)
            assert b"ESP-ROM:esp32s3" in boot and boot.endswith(b"csi> ")
            port.write(b"frobnicate\r\n")
            time.sleep(0.1)
            assert b"Unrecognized command\r\ncsi> " in port.read(4096)
            port.write(b"radar --bogus 1\r\n")
            time.sleep(0.1)
            assert f'radar: invalid option "--bogus"\r\n{FAIL}\r\ncsi> '.encode() in port.read(4096)
    finally:
        closer()


@pytest.mark.parametrize("rig", [dict(faults={2: ConsoleFaults(foreign_rate=0.4)})], indirect=True)
def test_prompt_join_capture_and_mac_filter(rig):
    sensors, emulators = rig
    assert sensors.check(rate_window_s=0.3) == {1: None, 2: None, 3: None}
    started, result = _capture(sensors)
    assert started == {1, 2, 3} and result.complete and not result.timed_out
    for sid in (1, 2, 3):
        frames = result.frames[sid]
        assert len(frames) == 40 and result.stats[sid].frames == 40 and result.stats[sid].lost == 0
        assert {f.mac for f in frames} == {DRONE_MAC} and all(f.agc_gain is not None for f in frames)
        assert all(f.sensor_id == sid for f in frames)
        assert np.isfinite(np.abs(frames[-1].csi)).sum() >= 48
    assert emulators[2].injected["foreign"] > 5 and sensors.sensors[2].macs[FOREIGN_MAC] > 5
    # the capture is tagged on the chip: later lines carry the tag in the taget column
    assert "radar --collect_number 1 --collect_tagets 0-1 --collect_duration 1220" in emulators[1].commands
    assert result.frames[1][-1].extra["taget"] == "0-1"
    # what the host configured, in order, with the firmware's own pings at the capture rate (20 ms = 50 Hz)
    assert emulators[1].commands[:4] == ["radar --csi_output_type LLFT --csi_output_format decimal",
                                         "radar --csi_start", "radar --send_data_interval 20",
                                         'wifi_config --ssid "TELLO-5A3CE1"']
    assert sensors.sensors[1].drone_mac == DRONE_MAC  # learned from the join (the AP's bssid)
    assert [d["kind"] for d in sensors.describe()] == ["serial"] * 3


@pytest.mark.parametrize("rig", [dict(auto_ping=False)], indirect=True)
def test_older_build_without_own_pings_gets_ping_command(rig):
    sensors, emulators = rig
    assert sensors.check(rate_window_s=0.3) == {1: None, 2: None, 3: None}
    assert "ping -i 20" in emulators[1].commands
    assert _capture(sensors)[1].complete


@pytest.mark.parametrize("rig", [dict(faults={3: ConsoleFaults(drop_rate=0.15)})], indirect=True)
def test_lines_lost_on_the_wire_are_counted_from_sequence_gaps(rig):
    sensors, emulators = rig
    assert sensors.check(rate_window_s=0.3)[3] is None
    _, result = _capture(sensors, n=60)
    st = result.stats[3]
    assert st.frames == len(result.frames[3]) >= 50 and 3 <= st.lost <= 25
    assert result.stats[1].lost == 0


@pytest.mark.parametrize("rig", [dict(faults={1: ConsoleFaults(glue_rate=0.3)})], indirect=True)
def test_log_text_glued_into_csi_lines(rig):
    sensors, emulators = rig
    assert sensors.check(rate_window_s=0.3)[1] is None
    _, result = _capture(sensors, n=60)
    s = sensors.sensors[1]
    assert emulators[1].injected["glued"] > 10
    assert s.skipped["glued"] >= 5  # glued in front: the line after the text is kept
    assert s.skipped["bad"] >= 3  # glued mid-line: the line is broken, counted, skipped
    assert len(result.frames[1]) == 60 and {f.mac for f in result.frames[1]} == {DRONE_MAC}


def test_sensor_reboot_mid_flight_is_configured_again():
    clock = WallClock()
    fault = ConsoleFaults()
    ports, closer = start_console_emulators(GRID, _pose, clock, faults={2: fault})
    sensors = ConsoleSensors(_hw(ports), GRID, clock)
    try:
        assert sensors.check(rate_window_s=0.3) == {1: None, 2: None, 3: None}
        fault.reboot_at = (clock.now() + 1.0,)  # 1 s into the next capture
        _, during = _capture(sensors, n=100)
        assert len(during.frames[1]) == 100 and sensors.sensors[2].reboots == 1
        seqs = [f.seq for f in during.frames[2]]
        restart = next(i for i in range(1, len(seqs)) if seqs[i] < seqs[i - 1])  # the chip's counter restarted
        assert during.frames[2][restart].host_time - during.frames[2][restart - 1].host_time > 0.2  # the outage
        deadline = time.monotonic() + 8
        while sensors.sensors[2].state != "streaming" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sensors.sensors[2].reboots == 1 and emulators_commands(closer, 2).count("radar --csi_start") == 2
        _, after = _capture(sensors, n=40)
        assert after.complete and len(after.frames[2]) == 40
    finally:
        sensors.close()
        closer()


def emulators_commands(closer, sid: int) -> list[str]:
    return closer.emulators[sid].commands


@pytest.mark.parametrize("faults, network, fragment", [
    (ConsoleFaults(mute=True), None, "no `csi> ` prompt within 5 s"),
    (ConsoleFaults(join_fails=True), None, "did not join 'TELLO-5A3CE1' within 5 s"),
    (None, {"password": "wrongpassword"}, "did not join 'TELLO-5A3CE1'"),
    (ConsoleFaults(silent=True), None, "but printed no CSI in 4 s"),
    (None, {"drone_mac": "60:60:1f:00:00:01"}, "prints CSI only from ['60:60:1f:5a:3c:e1'], none from the drone"),
])
def test_preflight_failures_name_sensor_what_was_seen_and_what_to_check(faults, network, fragment):
    clock = WallClock()
    ports, closer = start_console_emulators(GRID, _pose, clock, faults={2: faults} if faults else None)
    sensors = ConsoleSensors(_hw({2: ports[2]}, network), GRID, clock)
    try:
        problem = sensors.check(rate_window_s=0.3)[2]
        assert problem is not None and problem.startswith(f"sensor 2 ({ports[2]}): ") and fragment in problem, problem
        assert "check" in problem
        assert sensors.start_capture("0-1", 10, 50.0) == set()  # nothing starts on a sensor that is not streaming
        assert sensors.stop_capture().not_started == [2]
    finally:
        sensors.close()
        closer()


def test_preflight_port_missing_and_port_silent(tmp_path):
    master, slave = os.openpty()  # a port where nobody answers
    try:
        hw = _hw({1: str(tmp_path / "ttyUSB9"), 2: os.ttyname(slave)})
        with ConsoleSensors(hw, GRID, WallClock()) as sensors:
            problems = sensors.check(rate_window_s=0.1)
        assert "sensor 1" in problems[1] and "cannot open the serial port" in problems[1] and "dialout" in problems[1]
        assert problems[2].startswith("sensor 2") and "nothing received in 5 s" in problems[2]
    finally:
        os.close(master)
        os.close(slave)


def test_unplugged_mid_flight_is_reported_and_the_others_go_on():
    clock = WallClock()
    ports, closer = start_console_emulators(GRID, _pose, clock)
    sensors = ConsoleSensors(_hw(ports), GRID, clock)
    try:
        assert sensors.check(rate_window_s=0.3) == {1: None, 2: None, 3: None}
        closer.emulators[1].close()  # the pty's other end is gone: as a pulled USB cable
        deadline = time.monotonic() + 5
        while sensors.sensors[1].state != "failed" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "sensor 1" in sensors.sensors[1].problem and "check the USB cable" in sensors.sensors[1].problem
        started, result = _capture(sensors, n=20)
        assert started == {2, 3} and result.not_started == [1] and len(result.frames[2]) == 20
    finally:
        sensors.close()
        closer()


def test_serial_needs_a_real_time_clock():
    from collector.sim.console_emulator import ConsoleEmulator

    with pytest.raises(ValueError, match="real-time clock"):
        ConsoleEmulator(1, lambda times: [], SimClock(), "TELLO-5A3CE1", None, DRONE_MAC)
    with pytest.raises(ValueError, match="real-time clock"):
        ConsoleSensors(_hw({1: "/dev/null"}), GRID, SimClock())
