"""The quick grid's captures through three emulated console_test sensors, driven the way the mission drives
any sensor port (start_capture, poll while holding, stop_capture), saved with RunWriter and read back.

The drone is scripted here (it sits on each target while that target is captured); `collect --hardware` with
the simulated drone flying is tests/test_serial_collect.py.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from collector.clock import SimClock
from collector.grid_file import load_grid
from collector.hardware import load_hardware
from collector.recording import RunWriter, read_run
from collector.sensors.console_port import open_console_sensors
from collector.sim.console_emulator import ConsoleFaults
from collector.sim.console_sensors import emulate_serial_sensors
from collector.sim.world import WorldSettings

ROOT = Path(__file__).resolve().parents[1]
GRID = load_grid(ROOT / "grids" / "quick.yaml")


def test_quick_grid_captures_through_three_emulated_serial_sensors(tmp_path):
    clock = SimClock(speed=2.0)  # serial is wall time: a real-time clock, 2x faster than real
    at = {"xyz": (3.0, 3.0, 0.0)}
    truth = lambda t: (*at["xyz"], 0.0)  # noqa: E731
    faults = {3: ConsoleFaults(drop_rate=0.05, glue_rate=0.05)}
    path = tmp_path / "hw.yaml"
    path.write_text("network: {topology: direct, ssid: TELLO-5A3CE1, drone_mac: auto}\n"
                    "sensors:\n" + "".join(f"  - {{id: {i}, serial: emulated}}\n" for i in (1, 2, 3)) +
                    "console: {boot_timeout_s: 8, join_timeout_s: 5, csi_timeout_s: 5}\n")
    hw, closer = emulate_serial_sensors(load_hardware(path), GRID, truth, clock, WorldSettings(seed=1), faults)
    assert all(s.serial.startswith("/dev/") for s in hw.sensors)
    sensors = open_console_sensors(hw, GRID, clock, simulated=True)
    cap = GRID.capture
    try:
        assert sensors.check() == {1: None, 2: None, 3: None}
        writer = RunWriter.create(tmp_path / "runs", GRID, session=0, seed=1, drone="scripted",
                                  sensors_meta=sensors.describe())
        lost = dict.fromkeys(sensors.ids, 0)
        for k, target in enumerate(GRID.targets()):
            at["xyz"] = target.xyz
            started = sensors.start_capture(f"{target.point_id}-{k}", cap.frames, cap.rate_hz)
            t0 = clock.now()
            while not sensors.poll() and clock.now() - t0 < 2.0 * cap.frames / cap.rate_hz + 2.0:
                clock.sleep(0.2)  # the mission's hold step
            result = sensors.stop_capture()
            assert started == {1, 2, 3} and not result.not_started
            frames = [f for sid in sorted(result.frames) for f in result.frames[sid]]
            writer.write_capture(target, frames)
            for sid, st in result.stats.items():
                lost[sid] += st.lost
        writer.set_status("complete")
    finally:
        sensors.close()
        closer()
    run = read_run(writer.run_dir)
    assert run.meta["status"] == "complete" and [s["kind"] for s in run.meta["sensors"]] == ["serial"] * 3
    f = run.frames
    for pid in np.unique(f.point_id):
        for sid in (1, 2, 3):
            n = int(((f.point_id == pid) & (f.sensor_id == sid)).sum())
            assert 0.85 * cap.frames <= n <= cap.frames, (pid, sid, n)  # the window outlasts 2 % radio loss
    injected = closer.emulators[3].injected
    overrun = {i: e.injected["overrun"] for i, e in closer.emulators.items()}  # a host too slow to read (load)
    assert all(lost[i] == 0 or overrun[i] for i in (1, 2)), (lost, overrun)
    assert 0 < lost[3] <= injected["dropped"] + injected["glued"] + (cap.frames if overrun[3] else 0)
    # each point's CSI comes from the simulated world at that point: the sensors see different amplitudes
    pids = sorted(np.unique(f.point_id))
    amp = {pid: np.nanmean(np.abs(f.csi[(f.point_id == pid) & (f.sensor_id == 1)]), axis=0) for pid in pids}
    assert np.linalg.norm(amp[pids[0]] - amp[pids[-1]]) > 0.5
