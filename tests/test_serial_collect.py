"""`collect --hardware FILE` with three emulated console_test boards (`serial: emulated`): the simulated drone flies
the quick grid while each board, on its own pseudo-terminal read through pyserial, prints the simulated world's
CSI for the drone's true pose. Faults: lines dropped on one board, a reboot mid-flight on another, a board that
cannot join (the flight must stop before take-off). `collect --check` on a good and a bad file.

Serial is wall time, so these run on a real-time clock at 2x (`emulator_speed`): a minute at most each."""

from __future__ import annotations

import json
import logging
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from _missions import QUICK, check_run, fly

from collector.collect import CollectOptions
from collector.grid_file import load_grid
from collector.hardware import Hardware
from collector.mission.settings import MissionAborted
from collector.preflight import camera_items, drone_item, run_check
from collector.recording import read_run
from collector.rig import Rig, RigOptions
from collector.sim.console_emulator import ConsoleFaults

ROOT = Path(__file__).resolve().parents[1]
SPEED = 2.0  # simulated seconds per wall second
REBOOT_AT = 26.0  # clock seconds: the flight starts after a few seconds of pre-flight and lasts ~40


def _hardware(path: Path, ports: dict[int, str] | None = None) -> Path:
    ports = ports or {}
    path.write_text("network: {topology: direct, ssid: TELLO-5A3CE1, drone_mac: auto}\n"
                    "sensors:\n" + "".join(f"  - {{id: {i}, serial: {ports.get(i, 'emulated')}}}\n" for i in (1, 2, 3))
                    + "console: {boot_timeout_s: 8, join_timeout_s: 5, csi_timeout_s: 5}\n")
    return path


def test_collect_flies_the_quick_grid_through_three_emulated_console_sensors(tmp_path, caplog):
    faults = {1: ConsoleFaults(), 2: ConsoleFaults(drop_rate=0.1), 3: ConsoleFaults(reboot_at=(REBOOT_AT,))}
    caplog.set_level(logging.WARNING, logger="ciuav.console")
    result = fly(tmp_path / "runs", hardware=_hardware(tmp_path / "hw.yaml"), emulator_speed=SPEED,
                 console_faults=faults)
    run = check_run(result.run_dir, sensors=(1, 2))  # complete, every point once, readable, no duplicates
    assert [(s["kind"], s["simulated"], s["firmware"]) for s in run.meta["sensors"]] == \
        [("serial", True, "esp-radar console_test")] * 3
    f, n_points = run.frames, len(run.grid.targets())
    counts = {sid: [int(((f.point_id == p) & (f.sensor_id == sid)).sum()) for p in np.unique(f.point_id)]
              for sid in (1, 2, 3)}
    lost, inj = result.summary["lost_per_sensor"], {sid: fa.injected for sid, fa in faults.items()}
    # sensor 1, no fault: nothing lost unless the host was too slow to read the pty (heavy load)
    assert lost["1"] == 0 or inj[1]["overrun"], (lost, inj[1])
    # sensor 2 drops 10 % of its lines: the gaps in the chip's counter are the lines lost, at most those dropped
    assert 0.5 * 0.1 * sum(counts[2]) <= lost["2"], (lost, counts[2])
    assert lost["2"] <= inj[2]["dropped"] or inj[2]["overrun"], (lost, inj[2])
    # sensor 3 rebooted once, after take-off: boot log seen, configured again (joined twice), flight went on
    takeoff_t = next(t for t, _, new, _ in result.stats.transitions if new == "takeoff")
    assert takeoff_t < REBOOT_AT and inj[3]["reboots"] == 1 and inj[3]["joins"] == 2
    assert [r.getMessage() for r in caplog.records if "rebooted" in r.getMessage()] == \
        [f"sensor 3 ({run.meta['sensors'][2]['address']}) rebooted (boot log in its stream); configuring it again"]
    missing = {p: v for p, v in run.meta["progress"]["missing_sensors"].items() if v}
    diag = (counts, missing, result.summary["recaptures"], {sid: dict(i) for sid, i in inj.items()})
    assert all(v == [3] for v in missing.values()) and len(missing) <= 1, diag  # at most the point it rebooted in
    assert sum(c >= 80 for c in counts[3]) >= n_points - 1 and max(counts[3]) <= 100


def test_a_sensor_that_cannot_join_stops_the_flight_before_take_off(tmp_path):
    out = tmp_path / "runs"
    with pytest.raises(MissionAborted) as e:
        fly(out, hardware=_hardware(tmp_path / "hw.yaml"), emulator_speed=SPEED,
            console_faults={2: ConsoleFaults(join_fails=True)})
    message = str(e.value)
    assert message.startswith("sensors not ready, the drone did not take off: sensor 2 (/dev/")
    assert "did not join 'TELLO-5A3CE1' within 5 s" in message and "sensor 1" not in message
    (run_dir,) = out.iterdir()
    meta = json.loads((run_dir / "meta.json").read_text())
    info = meta["status_info"]
    assert meta["status"] == "aborted" and "sensor 2 (" in info["error"]
    assert info["stats"]["flight_time_s"] == 0 and info["stats"]["points_done"] == 0
    assert not read_run(run_dir).frames.point_id.size


def test_collect_check_on_a_good_and_a_bad_hardware_file(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "MPLBACKEND": "Agg"}
    good = subprocess.run([sys.executable, "-m", "collector.cli", "--check", "--grid", str(QUICK), "--hardware",
                           str(_hardware(tmp_path / "good.yaml")), "--emulator-speed", str(SPEED)],
                          capture_output=True, text=True, env=env, timeout=120)
    lines = good.stdout.splitlines()
    assert good.returncode == 0, good.stdout + good.stderr
    assert [line.split()[:3] for line in lines[:3]] == [["ok", "sensor", str(i)] for i in (1, 2, 3)]
    assert all("CSI frames/s from the drone (60:60:1f:5a:3c:e1), expected ~50" in line for line in lines[:3])
    assert lines[3].startswith("ok    drone: connected, battery 100 %") and lines[4] == "ok    camera: 320x240 frame"
    assert lines[5].startswith("skip  markers: not checked on the ground")
    assert lines[6] == "preflight: 5 of 6 checks passed, 1 skipped; nothing took off"
    assert not list(tmp_path.glob("recordings")) and not list(Path.cwd().glob("recordings/*check*"))

    bad = subprocess.run([sys.executable, "-m", "collector.cli", "--check", "--grid", str(QUICK), "--hardware",
                          str(_hardware(tmp_path / "bad.yaml", {2: "/dev/ttyCIUAV9"})), "--emulator-speed",
                          str(SPEED)], capture_output=True, text=True, env=env, timeout=120)
    assert bad.returncode == 1, bad.stdout + bad.stderr
    fails = [line for line in bad.stdout.splitlines() if line.startswith("FAIL")]
    assert fails[0].startswith("FAIL  sensor 2 (/dev/ttyCIUAV9): cannot open the serial port"), bad.stdout
    assert all("expected ~50" in line for line in fails[1:]), bad.stdout  # a host too loaded to read: the rate
    assert bad.stdout.splitlines()[-1].endswith("(/dev/ttyCIUAV9)); nothing took off")


def test_check_names_a_sensor_that_cannot_join(tmp_path, capsys):
    opts = CollectOptions(grid=QUICK, hardware=_hardware(tmp_path / "hw.yaml"), emulator_speed=SPEED,
                          console_faults={3: ConsoleFaults(join_fails=True)}, rerun=False, progress=False)
    assert run_check(opts) == 1
    lines = capsys.readouterr().out.splitlines()
    (fail,) = [line for line in lines if line.startswith("FAIL")]
    assert fail.startswith("FAIL  sensor 3 (/dev/") and "did not join 'TELLO-5A3CE1' within 5 s" in fail
    assert "check network.ssid and network.password" in fail
    assert sum(line.startswith("ok    sensor") for line in lines) == 2


def test_drone_and_marker_items_in_the_air_and_on_a_low_battery():
    """The markers item passes once the camera is high enough to see them (held up; here: hovering), and a
    battery below the take-off minimum fails the drone item. Lockstep simulator, no sensors involved."""
    grid = load_grid(QUICK)
    rig = Rig(grid, Hardware(), RigOptions())
    try:
        item, connected = drone_item(rig.drone, 25)
        assert connected and item.ok and item.line().startswith("ok    drone: connected, battery 100 %")
        rig.drone.takeoff()
        camera, markers = camera_items(rig.drone, rig.estimator, rig.clock, grid)
        assert camera.ok and markers.ok, markers.line()
        m = re.fullmatch(r"(\d+) in view \(ids \[[\d, ]+\]\), pose x ([\d.]+) y ([\d.]+) z ([\d.]+) m", markers.detail)
        x, y, _, _ = rig.truth(rig.clock.now())
        assert m and int(m[1]) >= 1 and abs(float(m[2]) - x) < 0.1 and abs(float(m[3]) - y) < 0.1, markers.detail
        rig.drone.land()
        rig.sim_drone.battery = 20.0
        rig.clock.sleep(0.5)  # the next state samples (10 Hz) carry it
        item, _ = drone_item(rig.drone, 25)
        assert item.ok is False and "battery below the 25 % needed to take off" in item.detail
    finally:
        rig.close()
