"""`collect`: one call that sets up the rig (simulated or real), flies the grid and saves the run.

`collect(CollectOptions(...))` is what the command line and the tests call. The rig
(`collector.rig.Rig`: clock, drone, sensors, estimator, simulated or real) is torn down in
`finally`, whatever happened. Signals are `collector.interrupts.SignalGuard`'s for the whole call: the
first Ctrl-C / SIGTERM stops (landing and saving, or nothing yet flying during start-up), later ones only
warn, Ctrl-\\ cuts the motors.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from collector.flightlog import FlightLog, replay_command
from collector.grid_file import load_grid
from collector.hardware import load_hardware
from collector.interrupts import EmergencyStopRequested, SignalGuard
from collector.mission.machine import Mission
from collector.mission.report import MissionStats
from collector.mission.settings import MissionSettings
from collector.progress import LOG_NAME, RunConsole
from collector.recording import RunWriter
from collector.rig import Rig, RigOptions
from collector.safety import check_capture_fits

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
    """Ctrl-C (or SIGTERM) during start-up or a flight, or the emergency key: the run can be resumed.

    `landing` says what happened to the drone: "landed", "not flown" (stopped before take-off), "emergency
    stop: <why>" (motors cut: requested, or the landing itself failed)."""

    def __init__(self, run_dir: Path | None, landing: str = "not flown", signal: str = "SIGINT"):
        super().__init__(f"interrupted ({landing}); resume with: collect --resume {run_dir}")
        self.run_dir, self.landing, self.signal = run_dir, landing, signal

    @property
    def emergency(self) -> bool:
        return self.landing.startswith("emergency")


def collect(opts: CollectOptions) -> CollectResult:
    """Fly the grid (or the rest of it, on resume) and return where the run was saved."""
    guard = SignalGuard()
    with guard.installed():
        state: dict = {"writer": None, "mission": None}
        try:
            return _collect(opts, state)
        except (KeyboardInterrupt, EmergencyStopRequested) as e:
            writer, mission = state["writer"], state["mission"]
            landing = mission.stats.landing if mission is not None else "not flown"
            if writer is not None and mission is None:  # stopped during start-up: say so in meta.json
                try:
                    writer.set_status("interrupted", note=f"{e or type(e).__name__} during start-up: nothing flew")
                except Exception:  # noqa: BLE001 - the message below matters more
                    log.exception("could not record the interruption in meta.json")
            if isinstance(e, EmergencyStopRequested) and not landing.startswith("emergency"):
                landing = "emergency stop: requested by the user (nothing was flying)"
            name = guard.names[0] if guard.names else "SIGQUIT" if isinstance(e, EmergencyStopRequested) else "SIGINT"
            raise CollectInterrupted(writer.run_dir if writer else None, landing, name) from None
        finally:
            if state["writer"] is not None:
                state["writer"].close()


def _already_complete(writer: RunWriter, grid) -> CollectResult:
    """A resume of a run with every point captured (and verified): nothing to fly."""
    if writer.meta["status"] != "complete":
        writer.set_status("complete", note="resumed: every point already captured")
    n = len(grid.targets())
    summary = {"points_done": 0, "points_total": n, "points_left": 0, "already_complete": True,
               "landing": "not flown", "emergency_stops": []}
    return CollectResult(writer.run_dir, MissionStats(), summary)


def _collect(opts: CollectOptions, state: dict) -> CollectResult:
    if opts.resume is not None:
        writer = state["writer"] = RunWriter.open(opts.resume)
        grid = writer.grid
        meta = writer.meta
        opts.session, opts.seed = meta["session"], meta["seed"] if meta["seed"] is not None else opts.seed
        for problem in writer.problems:
            log.warning("resume: %s", problem)
        if writer.is_complete():
            log.info("resume: %s is complete (every point captured and verified): nothing to fly", writer.run_dir)
            return _already_complete(writer, grid)
    else:
        if opts.grid is None:
            raise ValueError("collect needs --grid GRID.yaml (or --resume RUN_DIR)")
        grid = load_grid(opts.grid)
        writer = None
    hw = load_hardware(opts.hardware)
    hw.check_against(grid)
    rig = Rig(grid, hw, opts.rig_options())
    flightlog = console = None
    try:
        check_capture_fits(grid, rig.drone.profile, opts.mission)
        if writer is None:
            writer = state["writer"] = RunWriter.create(opts.out, grid, session=opts.session, seed=opts.seed,
                                                        drone=opts.drone, sensors_meta=rig.sensors_meta)
        rec_id = writer.meta.get("rerun_recording_id")
        flightlog = FlightLog(writer.run_dir, recording_id=rec_id, viewer=opts.viewer, enabled=opts.rerun)
        if rec_id is None:
            writer.update(rerun_recording_id=flightlog.recording_id)
        total, done = len(grid.targets()), len(writer.done_points())
        console = RunConsole(writer.run_dir, total, done, bar=opts.progress)
        log.debug("segment starts in %s: %d of %d points done, drone %s, session %d, seed %d",
                  writer.run_dir, done, total, opts.drone, opts.session, opts.seed)
        rig.drone.connect()
        mission = Mission(grid, rig.drone, rig.sensors, writer, rig.clock, rig.estimator, flightlog=flightlog,
                          settings=opts.mission, truth=rig.truth, swap_battery=rig.swap_battery,
                          progress=console.update, seed=opts.seed)
        state["mission"] = mission
        stats = mission.run()
        return CollectResult(writer.run_dir, stats, mission.summary())
    finally:
        if console is not None:
            console.close()
        if flightlog is not None:
            flightlog.close()
            if writer is not None and (report := flightlog.report()):
                try:
                    writer.update(flight_log={**writer.meta.get("flight_log", {}), **report})
                except Exception:  # the disk may be full: the log already said why the flight log stopped
                    log.exception("could not record the flight log's failure in meta.json")
        rig.close()


def format_summary(result: CollectResult, rerun: bool = True) -> str:
    """The end-of-run lines for a person; `rerun=False` (--no-rerun) leaves out the replay command."""
    s = result.summary

    def cm(key: str) -> str:  # NaN: no ground truth (a real drone)
        return f"{100 * s[key]:.1f} cm" if math.isfinite(s[key]) else "n/a"

    lines = [f"run: {result.run_dir} (full log: {LOG_NAME})",
             f"points: {s['points_done']} flown this segment, {s['points_total'] - s['points_left']} of "
             f"{s['points_total']} done",
             "frames per sensor: " + ", ".join(f"{k}: {v}" for k, v in s["frames_per_sensor"].items()),
             "lost per sensor: " + ", ".join(f"{k}: {v}" for k, v in s["lost_per_sensor"].items()),
             f"re-captures: {s['recaptures']}, sensor-points recorded missing: {s['missing_sensor_points']}, "
             f"battery swaps: {s['battery_swaps']}, marker-loss recoveries: {s['recoveries']}",
             f"flight time: {s['flight_time_s']:.0f} s (capturing {s['capture_time_s']:.0f} s), "
             f"tour: {s['tour_length_m']:.1f} m, {s['tour_cost_s']:.0f} s planned vs lower bound "
             f"{s['tour_lower_bound_s']:.0f} s",
             f"label error vs truth: x-y median {cm('label_error_xy_median_m')}, "
             f"p95 {cm('label_error_xy_p95_m')}; z median {cm('label_error_z_median_m')}",
             _client_line(s)]
    if rerun and (cmd := replay_command(result.run_dir)):
        lines.append(f"replay: {cmd}")
    return "\n".join(lines)


def _client_line(s: dict) -> str:
    """The sensor client's counts (per sensor, only the non-zero ones) and what the mission made of them."""
    per = [f"{sid}: " + (", ".join(f"{k} {v}" for k, v in c.items() if v) or "clean")
           for sid, c in s.get("client_per_sensor", {}).items()]
    return (f"sensor client: {'; '.join(per) or '-'}; short sensor-points {s.get('short_sensor_points', 0)}, "
            f"early DONEs ignored {s.get('early_done', 0)}, "
            f"datagrams from unknown senders {s.get('unknown_dropped', 0)}")
