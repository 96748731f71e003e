"""`collect`: one call that sets up the rig (simulated or real), flies the grid and saves the run.

`collect(CollectOptions(...))` is what the command line and the tests call. The rig
(`collector.rig.Rig`: clock, drone, sensors, estimator, simulated or real) is torn down in
`finally`, whatever happened.
"""

from __future__ import annotations

import logging
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from collector.flightlog import FlightLog
from collector.grid import load_grid
from collector.hardware import load_hardware
from collector.mission import Mission, MissionSettings, MissionStats
from collector.recording import RunWriter
from collector.rig import Rig, RigOptions

if TYPE_CHECKING:
    from collector.sim.console_emulator import ConsoleFaults
    from collector.sim.faults import FaultPlan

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
    console_faults: dict[int, ConsoleFaults] | None = None  # per `serial: emulated` sensor of the hardware file

    def rig_options(self) -> RigOptions:
        return RigOptions(drone=self.drone, tello_host=self.tello_host, tello_port=self.tello_port, seed=self.seed,
                          session=self.session, realtime=self.realtime, emulator_speed=self.emulator_speed,
                          world=self.world, faults=self.faults, console_faults=self.console_faults)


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
    rig = Rig(grid, hw, opts.rig_options())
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
             f"replay: rerun {result.run_dir}/flight.rrd"]
    return "\n".join(lines)
