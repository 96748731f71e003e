"""`collect --check`: everything a flight needs, checked on the ground; nothing ever takes off.

One line per item, each `ok`, `FAIL` or `skip` (could not be checked here, and why):

- every sensor: the adapter's own `check` (a serial board answers at its prompt, joins the network and
  streams CSI from the drone's MAC at the capture rate; a UDP sensor answers STATUS);
- the drone: it connects and reports its state (battery above the take-off minimum, on the ground);
- its camera: a frame arrives;
- the markers: that frame through the pose estimator. On the ground the downward camera sees about 10 cm of
  floor, so the markers are checked only when the drone is held up (ToF above `HELD_UP_CM`).

`preflight(grid, hw, rig_options)` returns the items; `run_check(collect_options)` prints them and gives the
exit status (0: every item passed or was skipped, 1: something failed). docs/hardware.md lists the messages.
"""

from __future__ import annotations

import logging
import sys
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, TextIO

from collector.clock import Clock
from collector.grid import Grid
from collector.grid_file import load_grid
from collector.hardware import Hardware, load_hardware
from collector.ports import Drone, Sensors

if TYPE_CHECKING:
    from collector.collect import CollectOptions
    from collector.rig import RigOptions
    from collector.vision import PoseEstimator

HELD_UP_CM = 30  # ToF above this: the drone is held up over the floor, its camera can see whole markers
CAMERA_TIMEOUT_S = 5.0  # wall seconds for a first camera frame after connecting


@dataclass(frozen=True)
class Item:
    name: str
    ok: bool | None  # None: skipped (`detail` says why)
    detail: str

    def line(self) -> str:
        mark = {True: "ok", False: "FAIL", None: "skip"}[self.ok]
        return f"{mark:<4}  {self.name}: {self.detail}"


def sensor_health(sensors: Sensors, tries: int = 3) -> dict[int, str | None]:
    """The adapter's own check (it blocks until each sensor is ready or failed), asked again while a problem
    remains, up to `tries` times: one STATUS datagram may be lost, one rate window may catch a busy host. A
    serial board that failed answers at once, with its problem (docs/hardware.md)."""
    health = sensors.check()
    for _ in range(tries - 1):
        if all(problem is None for problem in health.values()):
            break
        health = sensors.check()
    return health


def sensor_items(sensors: Sensors, rate_hz: float) -> list[Item]:
    """One item per sensor, from `sensor_health`."""
    health = sensor_health(sensors)
    described = {d["id"]: d for d in sensors.describe()}  # after the check: a learned drone MAC is in it
    rates = {sid: r for part in getattr(sensors, "parts", [sensors]) for sid, r in getattr(part, "rates", {}).items()}
    items = []
    for sid in sorted(health):
        d = described.get(sid, {})
        name = f"sensor {sid} ({d.get('address', '?')})"
        problem = health[sid]
        if problem is not None:
            items.append(Item(name, False, problem.removeprefix(f"{name}: ")))
        elif sid in rates:
            items.append(Item(name, True, f"{rates[sid]:.0f} CSI frames/s from the drone ({d.get('drone_mac')}), "
                                          f"expected ~{rate_hz:.0f}"))
        else:
            items.append(Item(name, True, f"answers ({d.get('kind', 'sensor')})"))
    return items


def drone_item(drone: Drone, min_battery: int) -> tuple[Item, bool]:
    """(item, connected). Connects and reads one state sample; never takes off."""
    try:
        drone.connect()
        st = drone.state()
    except Exception as e:  # DroneError, or whatever the link raised: say it, check the rest
        return Item("drone", False, f"does not answer: {e}; check that this computer is on the drone's network "
                                    "(TELLO-XXXXXX, or the router's) and the drone is on"), False
    detail = f"connected, battery {st.battery} %, ToF {st.tof_cm} cm, {'flying' if st.flying else 'on the ground'}"
    if st.battery < min_battery:
        return Item("drone", False, f"{detail}: battery below the {min_battery} % needed to take off; charge it"), True
    if st.flying:
        return Item("drone", False, f"{detail}: land it before the check"), True
    return Item("drone", True, detail), True


def camera_items(drone: Drone, estimator: PoseEstimator, clock: Clock, grid: Grid,
                 timeout_s: float = CAMERA_TIMEOUT_S) -> list[Item]:
    """The camera (a frame arrives) and the markers (that frame through the pose estimator)."""
    deadline = time.monotonic() + timeout_s
    frame = drone.frame()
    while frame is None and time.monotonic() < deadline:
        drone.keepalive()
        clock.sleep(0.05)
        frame = drone.frame()
    if frame is None:
        return [Item("camera", False, f"no frame in {timeout_s:.0f} s; check the video stream (nothing else may "
                                      "hold UDP port 11111) and the downward camera"),
                Item("markers", None, "no camera frame to look at")]
    h, w = frame.image.shape[:2]
    items = [Item("camera", True, f"{w}x{h} frame")]
    st = drone.state()
    pose = estimator.update(clock.now(), frame.image, st.tof_cm, st.pitch, st.roll)
    _, ids = estimator.detector.detect_markers(frame.image)
    known = sorted(int(i) for i in ids if int(i) in {m.id for m in grid.aruco.markers})
    if known and pose.valid:
        items.append(Item("markers", True, f"{len(known)} in view (ids {known}), pose x {pose.x:.2f} y {pose.y:.2f} "
                                           f"z {pose.z:.2f} m"))
    elif not (st.tof_valid and st.tof_cm > HELD_UP_CM):  # on the ground the ToF reads ~10 cm, or out of range
        tof = f"ToF {st.tof_cm} cm" if st.tof_valid else "ToF out of range"
        items.append(Item("markers", None, f"not checked on the ground ({tof}: the camera sees ~10 cm of floor); "
                                           "hold the drone ~1 m over the markers, camera down, and run the check "
                                           "again"))
    else:
        seen = f"ids {known} seen but no pose" if known else "none in view"
        items.append(Item("markers", False, f"{seen} at ToF {st.tof_cm} cm; check the lighting, that the markers "
                                            f"are {grid.aruco.dictionary} and where the grid file says, and the "
                                            "camera lens"))
    return items


def preflight(grid: Grid, hw: Hardware, opts: RigOptions, min_battery: int = 25) -> list[Item]:
    """Build the rig (emulated boards included), check everything, tear it down. No take-off."""
    from collector.rig import Rig  # here: the mission imports this module for `sensor_health` only

    rig = Rig(grid, hw, opts)
    try:
        items: list[Item] = []
        connected = False
        if rig.drone is not None:
            drone, connected = drone_item(rig.drone, min_battery)
            items.append(drone)
        items[:0] = sensor_items(rig.sensors, grid.capture.rate_hz)
        if connected:
            items += camera_items(rig.drone, rig.estimator, rig.clock, grid)
        return items
    finally:
        rig.close()


def run_check(opts: CollectOptions, out: TextIO | None = None) -> int:
    """`collect --check`: print one line per item and a verdict; 0 when nothing failed, else 1."""
    if opts.grid is None:
        raise ValueError("collect --check needs --grid GRID.yaml (the sensors' places, the rate, the markers)")
    grid = load_grid(opts.grid)
    hw = load_hardware(opts.hardware)
    hw.check_against(grid)
    console_log = logging.getLogger("ciuav.console")
    level = console_log.level
    console_log.setLevel(logging.ERROR)  # its warnings are the items' own messages: print them once, below
    try:
        items = preflight(grid, hw, opts.rig_options(), opts.mission.min_takeoff_battery)
    finally:
        console_log.setLevel(level)
    out = out or sys.stdout
    for item in items:
        out.write(item.line() + "\n")
    failed = [i.name for i in items if i.ok is False]
    skipped = sum(i.ok is None for i in items)
    if failed:
        verdict = f"{len(failed)} of {len(items)} checks failed ({', '.join(failed)})"
    else:
        verdict = f"{len(items) - skipped} of {len(items)} checks passed" + (f", {skipped} skipped" if skipped else "")
    out.write(f"preflight: {verdict}; nothing took off\n")
    out.flush()
    return 1 if failed else 0
