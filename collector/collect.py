"""`collect`: one call that sets up the rig (simulated or real), flies the grid and saves the run.

`collect(CollectOptions(...))` is what the command line and the tests call. The rig is built
from small adapters: a clock, a drone (sim / tello), a sensor client (simulated UDP sensors by
default, or the real ones named in a hardware file) and the vision estimator. Everything is torn
down in `finally`, whatever happened.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path

from collector.clock import SimClock, WallClock
from collector.drone import make_drone
from collector.drone.base import TELLO
from collector.flightlog import FlightLog, replay_command
from collector.grid import Grid, load_grid
from collector.hardware import Hardware, load_hardware
from collector.mission import Mission, MissionSettings, MissionStats
from collector.recording import RunWriter
from collector.sensors.client import SensorClient
from collector.sim.faults import FaultPlan
from collector.vision import EstimatorConfig, MarkerDetector, PoseEstimator

log = logging.getLogger("ciuav.collect")


@dataclass
class CollectOptions:
    grid: Path | None = None
    drone: str = "sim"
    tello_host: str | None = None
    tello_port: int | None = None  # command port of a Tello emulator on this host (port remap)
    session: int = 0
    seed: int = 0
    resume: Path | None = None
    out: Path = Path("recordings")
    viewer: bool = False
    rerun: bool = True
    hardware: Path | None = None
    realtime: bool = False  # simulator: follow the wall clock instead of running as fast as possible
    emulator_speed: float = 1.0  # Tello emulator: simulated seconds per wall second
    progress: bool = True
    mission: MissionSettings = field(default_factory=MissionSettings)
    world: dict = field(default_factory=dict)  # WorldSettings overrides for the simulator
    faults: FaultPlan | None = None  # simulator fault injection (tests, soak)


@dataclass
class CollectResult:
    run_dir: Path
    stats: MissionStats
    summary: dict


class CollectInterrupted(KeyboardInterrupt):
    """Ctrl-C (or SIGTERM) during a flight: the drone landed and the run can be resumed."""

    def __init__(self, run_dir: Path | None):
        super().__init__(f"interrupted; resume with: collect --resume {run_dir}")
        self.run_dir = run_dir


class Rig:
    """Clock, drone, sensors and estimator for one flight segment."""

    def __init__(self, grid: Grid, opts: CollectOptions, hw: Hardware):
        self._closers = []
        simulated_drone = opts.drone == "sim"
        host = opts.tello_host or hw.tello_host or "192.168.10.1"
        # `--drone tello --tello-host 127.0.0.1` without real sensors: stock djitellopy flies the Tello
        # emulator (a simulated drone on the wire), with the port remap of REFERENCE.md section 4.
        self.emulated = opts.drone == "tello" and host == "127.0.0.1" and not hw.sensors
        self.sim_drone = None
        if simulated_drone or self.emulated:
            speed = 1.0 if opts.realtime else None
            if self.emulated:  # djitellopy times out in wall seconds: the world must keep wall time
                speed = opts.emulator_speed
            self.clock = SimClock(speed=speed)
            from collector.drone.sim import SimFaults
            from collector.sim.camera import FloorCamera
            from collector.sim.faults import FaultyCamera

            plan = opts.faults
            camera = FloorCamera(grid.aruco, TELLO.intrinsics(), opts.seed)
            self.sim_drone = make_drone("sim", clock=self.clock, grid=grid, seed=opts.seed,
                                        camera=FaultyCamera(camera, plan, self.clock) if plan else camera,
                                        faults=(plan.drone if plan and plan.drone else None) or SimFaults())
            if plan is not None:
                self.sim_drone = plan.wrap_drone(self.sim_drone, self.clock)
            self.truth = self.sim_drone.true_pose
            self.swap_battery = self.sim_drone.swap_battery
        else:
            self.clock = WallClock()
            self.truth = None
            self.swap_battery = _ask_for_battery
        if simulated_drone:
            self.drone = self.sim_drone
        elif self.emulated:
            from collector.sim.tello_emulator import TelloEmulator

            self.emulator = TelloEmulator(self.sim_drone, self.clock).start()
            self._closers.append(self.emulator.stop)
            self.drone = make_drone("tello", host=host, clock=self.clock, command_port=self.emulator.address[1])
        else:
            self.drone = make_drone("tello", host=host, clock=self.clock, command_port=opts.tello_port)
        self._closers.append(self.drone.disconnect)
        self.sim_sensors = None
        if hw.sensors:
            udp = {s.id: (s.host, s.port) for s in hw.sensors if s.kind == "udp"}
            if len(udp) != len(hw.sensors):
                raise NotImplementedError(f"{hw.source}: collect talks to sensors over UDP; sensors on serial "
                                          "ports can be recorded with `localize import esp-csi` for now")
            addresses = udp
            self.sensors_meta = [{"id": s.id, "position": list(p.position), "simulated": False,
                                  "address": f"{s.host}:{s.port}"}
                                 for s in hw.sensors for p in grid.room.sensors if p.id == s.id]
        else:
            if self.sim_drone is None:
                raise ValueError("simulated sensors need a simulated drone (they compute CSI from its true pose): "
                                 "fly --drone sim, or the emulator (--drone tello --tello-host 127.0.0.1), "
                                 "or give real sensors with --hardware FILE")
            from collector.sim.sensors import SimSensors
            from collector.sim.world import WorldSettings
            world = WorldSettings(seed=opts.seed, session=opts.session, **opts.world)
            self.sim_sensors = SimSensors(grid, self.sim_drone.true_pose, self.clock, world, faults=opts.faults)
            self._closers.append(self.sim_sensors.close)
            addresses = self.sim_sensors.addresses
            self.sensors_meta = [{"id": s.id, "position": list(s.position), "simulated": True,
                                  "address": "{}:{}".format(*addresses[s.id])} for s in grid.room.sensors]
        self.sensors = SensorClient(addresses, self.clock)
        self._closers.append(self.sensors.close)
        profile = self.drone.profile
        detector = MarkerDetector(grid.aruco, profile.intrinsics(), camera_offset=profile.camera_offset)
        self.estimator = PoseEstimator(detector, EstimatorConfig())

    def close(self) -> None:
        for close in reversed(self._closers):
            try:
                close()
            except Exception:
                log.exception("while closing the rig")


def _ask_for_battery() -> None:
    input("Land complete. Swap the Tello's battery, put it on the pad, then press Enter... ")


def _progress_bar(total: int, done: int, enabled: bool):
    if not enabled:
        return None, lambda *a: None
    from tqdm import tqdm

    bar = tqdm(total=total, initial=done, unit="pt", desc="points", file=sys.stderr, dynamic_ncols=True)

    def update(n_done: int, n_total: int) -> None:
        bar.update(n_done - bar.n)

    return bar, update


def collect(opts: CollectOptions) -> CollectResult:
    """Fly the grid (or the rest of it, on resume) and return where the run was saved."""
    if opts.resume is not None:
        writer = RunWriter.open(opts.resume)
        grid = writer.grid
        meta = writer.meta
        opts.session, opts.seed = meta["session"], meta["seed"] if meta["seed"] is not None else opts.seed
        for problem in writer.problems:
            log.warning("resume: %s", problem)
    else:
        if opts.grid is None:
            raise ValueError("collect needs --grid GRID.yaml (or --resume RUN_DIR)")
        grid = load_grid(opts.grid)
        writer = None
    hw = load_hardware(opts.hardware)
    hw.check_against(grid)
    rig = Rig(grid, opts, hw)
    flightlog = bar = None
    try:
        if writer is None:
            writer = RunWriter.create(opts.out, grid, session=opts.session, seed=opts.seed, drone=opts.drone,
                                      sensors_meta=rig.sensors_meta)
        rec_id = writer.meta.get("rerun_recording_id")
        flightlog = FlightLog(writer.run_dir, recording_id=rec_id, viewer=opts.viewer, enabled=opts.rerun)
        if rec_id is None:
            writer.update(rerun_recording_id=flightlog.recording_id)
        total, done = len(grid.targets()), len(writer.done_points())
        bar, progress = _progress_bar(total, done, opts.progress)
        rig.drone.connect()
        mission = Mission(grid, rig.drone, rig.sensors, writer, rig.clock, rig.estimator, flightlog=flightlog,
                          settings=opts.mission, truth=rig.truth, swap_battery=rig.swap_battery,
                          progress=progress, seed=opts.seed)
        stats = mission.run()
        return CollectResult(writer.run_dir, stats, mission.summary())
    except KeyboardInterrupt:
        raise CollectInterrupted(writer.run_dir if writer else None) from None
    finally:
        if bar is not None:
            bar.close()
        if flightlog is not None:
            flightlog.close()
            if writer is not None and (report := flightlog.report()):
                try:
                    writer.update(flight_log={**writer.meta.get("flight_log", {}), **report})
                except Exception:  # the disk may be full: the log already said why the flight log stopped
                    log.exception("could not record the flight log's failure in meta.json")
        rig.close()


def format_summary(result: CollectResult) -> str:
    s = result.summary
    lines = [f"run: {result.run_dir}",
             f"points: {s['points_done']} flown this segment, {s['points_total'] - s['points_left']} of "
             f"{s['points_total']} done",
             "frames per sensor: " + ", ".join(f"{k}: {v}" for k, v in s["frames_per_sensor"].items()),
             "lost per sensor: " + ", ".join(f"{k}: {v}" for k, v in s["lost_per_sensor"].items()),
             f"re-captures: {s['recaptures']}, sensor-points recorded missing: {s['missing_sensor_points']}, "
             f"battery swaps: {s['battery_swaps']}, marker-loss recoveries: {s['recoveries']}",
             f"flight time: {s['flight_time_s']:.0f} s (capturing {s['capture_time_s']:.0f} s), "
             f"tour: {s['tour_length_m']:.1f} m, {s['tour_cost_s']:.0f} s planned vs lower bound "
             f"{s['tour_lower_bound_s']:.0f} s",
             f"label error vs truth: x-y median {100 * s['label_error_xy_median_m']:.1f} cm, "
             f"p95 {100 * s['label_error_xy_p95_m']:.1f} cm; z median {100 * s['label_error_z_median_m']:.1f} cm",
             *([f"replay: {cmd}"] if (cmd := replay_command(result.run_dir)) else [])]
    return "\n".join(lines)
