"""One rig for every kind of hardware: the clock, drone, sensors and estimator of one flight.

Drones and sensors are adapters behind the ports of `collector.ports`, built by name from two
registries, `make_drone(kind, ...)` ("sim", "tello") and `make_sensors(kind, ...)` ("sim", "udp",
"serial"); the simulator is registered exactly like the real hardware. Adapters are imported only
when asked for, so a real flight never loads the simulated world and the simulator never needs
djitellopy. `Rig` is what `collect`, `localize live` and the tests use; `SensorGroup` combines
several sensor adapters (some UDP, some serial, ...) into one. Sensors with `serial: emulated` get emulated
console_test boards fed by the simulated drone. The learning side (`localization/`) reaches the simulator
only through this module.
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Collection
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from collector.clock import Clock, SimClock, WallClock
from collector.drone.base import TELLO, DroneError
from collector.grid import Grid
from collector.hardware import Hardware, SensorLink
from collector.ports import CaptureResult, Drone, Sensors
from collector.sensors.client import FrameSink, SensorClient

if TYPE_CHECKING:
    from collector.sim.console_emulator import ConsoleFaults
    from collector.sim.faults import FaultPlan
    from collector.vision import PoseEstimator

log = logging.getLogger("ciuav.rig")
TruePose = Callable[[float], tuple[float, float, float, float]]

# -- registries --------------------------------------------------------------------------------------

_DRONES: dict[str, Callable[..., Drone]] = {}
_SENSORS: dict[str, Callable[..., Sensors]] = {}


def register_drone(kind: str, factory: Callable[..., Drone]) -> None:
    """Make `make_drone(kind, **kwargs)` call `factory(**kwargs)`."""
    _DRONES[kind] = factory


def register_sensors(kind: str, factory: Callable[..., Sensors]) -> None:
    """Make `make_sensors(kind, grid=, clock=, links=, on_frame=, **kwargs)` call `factory` with those."""
    _SENSORS[kind] = factory


def make_drone(kind: str, **kwargs: Any) -> Drone:
    """A drone adapter by name ("sim", "tello"); keyword arguments go to its constructor."""
    try:
        factory = _DRONES[kind]
    except KeyError:
        raise DroneError(f"unknown drone kind {kind!r}; known: {', '.join(sorted(_DRONES))}") from None
    return factory(**kwargs)


def make_sensors(kind: str, *, grid: Grid, clock: Clock, links: tuple[SensorLink, ...] = (),
                 on_frame: FrameSink | None = None, **kwargs: Any) -> Sensors:
    """A sensors adapter by name: "sim" (needs `truth`; optional `world`, `faults`), "udp" or "serial" (the
    hardware file's `links` of that kind). `on_frame` streams every frame as it arrives (`localize live`)."""
    try:
        factory = _SENSORS[kind]
    except KeyError:
        raise ValueError(f"unknown sensors kind {kind!r}; known: {', '.join(sorted(_SENSORS))}") from None
    return factory(grid=grid, clock=clock, links=links, on_frame=on_frame, **kwargs)


def _sim_drone(**kwargs: Any) -> Drone:
    from collector.sim.drone import SimTello

    return SimTello(**kwargs)


def _tello_drone(**kwargs: Any) -> Drone:
    from collector.drone.tello import TelloDrone

    return TelloDrone(**kwargs)


def _positions(grid: Grid) -> dict[int, dict]:
    return {s.id: {"position": list(s.position)} for s in grid.room.sensors}


def _sim_sensors(*, grid: Grid, clock: Clock, links: tuple[SensorLink, ...], on_frame: FrameSink | None,
                 truth: TruePose, world: Any = None, faults: FaultPlan | None = None) -> Sensors:
    """Simulated ESP32-S3s: UDP servers on 127.0.0.1 fed by the simulated world, read by the UDP client. On the
    lockstep clock they run in their own process (collector/sim/sensorproc.py; CIUAV_SIM_SENSORS=thread keeps
    them in this one), with a fault plan or a real-time clock in this process's threads."""
    import os

    from collector.sim.sensors import SimSensors

    if faults is None and getattr(clock, "lockstep", False) and os.environ.get("CIUAV_SIM_SENSORS") != "thread":
        from collector.sim.sensorproc import SensorProcess, history_of

        rows = history_of(truth)
        if rows is not None:
            proc = SensorProcess(grid, rows, clock, world)
            try:
                client = SensorClient(proc.addresses, clock, kind="sim", simulated=True, info=_positions(grid),
                                      on_frame=on_frame, on_close=proc.close)
            except BaseException:
                proc.close()
                raise
            proc.set_host(client.address)
            return client
    sim = SimSensors(grid, truth, clock, world, faults=faults)
    return SensorClient(sim.addresses, clock, kind="sim", simulated=True, info=_positions(grid), on_frame=on_frame,
                        on_close=sim.close)


def _udp_sensors(*, grid: Grid, clock: Clock, links: tuple[SensorLink, ...], on_frame: FrameSink | None,
                 hw: Hardware | None = None) -> Sensors:
    """Real sensors speaking docs/sensor-protocol.md over UDP."""
    return SensorClient({s.id: (s.host, s.port) for s in links}, clock, kind="udp", info=_positions(grid),
                        on_frame=on_frame)


def _serial_sensors(*, grid: Grid, clock: Clock, links: tuple[SensorLink, ...], on_frame: FrameSink | None,
                    hw: Hardware, simulated: Collection[int] = ()) -> Sensors:
    """ESP32-S3s on stock esp-radar console_test firmware over pyserial (collector/sensors/console_port.py);
    `hw` gives the network they join and the console settings, `simulated` the ids of emulated boards."""
    from collector.sensors.console_port import ConsoleSensors

    return ConsoleSensors(replace(hw, sensors=links), grid, clock, simulated, on_frame=on_frame)


register_drone("sim", _sim_drone)
register_drone("tello", _tello_drone)
register_sensors("sim", _sim_sensors)
register_sensors("udp", _udp_sensors)
register_sensors("serial", _serial_sensors)


# -- mixed set-ups -----------------------------------------------------------------------------------

class SensorGroup:
    """Several Sensors adapters as one: every call fans out to all parts (ids must not overlap)."""

    def __init__(self, parts: list[Sensors]):
        ids = [sid for p in parts for sid in p.ids]
        if not parts or len(set(ids)) != len(ids):
            raise ValueError(f"SensorGroup needs parts with distinct sensor ids, got {ids}")
        self.parts, self.ids = list(parts), tuple(sorted(ids))
        self._capture_id = ""

    def describe(self) -> list[dict]:
        return sorted((d for p in self.parts for d in p.describe()), key=lambda d: d["id"])

    def check(self) -> dict[int, str | None]:
        return {sid: problem for p in self.parts for sid, problem in p.check().items()}

    def start_capture(self, capture_id: str, n: int, rate_hz: float) -> set[int]:
        self._capture_id = capture_id
        return set().union(*(p.start_capture(capture_id, n, rate_hz) for p in self.parts))

    def poll(self) -> bool:
        return all([p.poll() for p in self.parts])  # a list: every part takes in what arrived

    def stop_capture(self) -> CaptureResult:
        rs = [p.stop_capture() for p in self.parts]
        return CaptureResult(self._capture_id, {k: v for r in rs for k, v in r.frames.items()},
                             {k: v for r in rs for k, v in r.stats.items()}, all(r.complete for r in rs),
                             sorted(s for r in rs for s in r.timed_out), sorted(s for r in rs for s in r.not_started),
                             max(r.duration_s for r in rs))

    def close(self) -> None:
        for p in reversed(self.parts):
            try:
                p.close()
            except Exception:
                log.exception("while closing %s", type(p).__name__)


def hardware_sensors(grid: Grid, hw: Hardware, clock: Clock, on_frame: FrameSink | None = None,
                     emulated: Collection[int] = ()) -> Sensors:
    """The sensors of a hardware file: one adapter per kind (each gets `hw`), grouped when there are several
    kinds. `emulated`: ids of serial sensors whose boards the simulator runs (already on their ptys in `hw`)."""
    kinds: dict[str, list[SensorLink]] = {}
    for s in hw.sensors:
        kinds.setdefault(s.kind, []).append(s)
    parts: list[Sensors] = []
    try:
        for kind, links in sorted(kinds.items()):
            extra = {"simulated": tuple(emulated)} if kind == "serial" else {}
            parts.append(make_sensors(kind, grid=grid, clock=clock, links=tuple(links), on_frame=on_frame, hw=hw,
                                      **extra))
    except BaseException:
        for part in parts:
            part.close()
        raise
    return parts[0] if len(parts) == 1 else SensorGroup(parts)


# -- the rig -----------------------------------------------------------------------------------------

@dataclass
class RigOptions:
    drone: str | None = "sim"  # "sim", "tello"; for `localize live` also "kinematic" or None (no drone)
    tello_host: str | None = None
    tello_port: int | None = None  # command port of a Tello emulator on this host (port remap)
    seed: int = 0
    session: int = 0
    realtime: bool = False  # simulator: follow the wall clock instead of running as fast as possible
    emulator_speed: float = 1.0  # Tello emulator, emulated serial sensors: simulated seconds per wall second
    world: dict = field(default_factory=dict)  # WorldSettings overrides for the simulator
    faults: FaultPlan | None = None  # simulator fault injection (tests, soak)
    console_faults: dict[int, ConsoleFaults] | None = None  # per emulated serial sensor (`serial: emulated`)
    clock: Clock | None = None  # use this clock instead of the rig's choice
    autopilot: bool = False  # live: the simulated drone flies by itself round `path` (default a loop in the grid)
    path: Any = None  # (k, 3) waypoints for the autopilot
    path_speed: float = 0.5  # m/s, "kinematic" drone
    on_frame: FrameSink | None = None  # stream frames to this as they arrive, instead of captures


class Rig:
    """Clock, drone, sensors and (lazily) the pose estimator for one flight segment; `close` tears all down."""

    def __init__(self, grid: Grid, hw: Hardware, opts: RigOptions | None = None):
        opts = opts or RigOptions()
        self.grid, self._closers = grid, []
        self.drone: Drone | None = None
        self.sim_drone = None
        self.truth: TruePose | None = None
        self.swap_battery: Callable[[], None] | None = _ask_for_battery
        self.console_emulators: dict = {}  # sensor id -> ConsoleEmulator, for `serial: emulated` sensors
        self._prefetch = None  # the simulated camera one frame ahead (collector.sim.prefetch), if the mission flies it
        try:
            self._build(grid, hw, opts)
        except BaseException:
            self.close()
            raise

    def _build(self, grid: Grid, hw: Hardware, opts: RigOptions) -> None:
        host = opts.tello_host or hw.tello_host or "192.168.10.1"
        emulated = _emulated_serial(hw)
        # `--drone tello --tello-host 127.0.0.1` without real sensors: stock djitellopy flies the Tello
        # emulator (a simulated drone on the wire), with the port remap of docs/tello-emulator.md.
        self.emulated = opts.drone == "tello" and host == "127.0.0.1" and all(s.id in emulated for s in hw.sensors)
        simulated = opts.drone in ("sim", "kinematic") or self.emulated
        if opts.drone not in ("sim", "tello", "kinematic", None):
            raise ValueError(f"drone must be 'sim', 'tello' or 'kinematic', got {opts.drone!r}")
        if opts.clock is not None:
            self.clock = opts.clock
        elif simulated:  # djitellopy and serial lines keep wall time: then the simulated world must follow it
            speed = opts.emulator_speed if self.emulated else 1.0 if opts.realtime else None
            self.clock = SimClock(speed=opts.emulator_speed if speed is None and hw.serial_sensors else speed)
        else:
            self.clock = WallClock()
        if opts.drone == "kinematic" or opts.autopilot and opts.drone == "sim":
            self._autopilot(grid, opts)
        elif opts.drone == "sim" or self.emulated:
            self._sim_drone(grid, opts)
        if opts.drone == "sim" and not opts.autopilot:
            self.drone = self.sim_drone
        elif self.emulated:
            from collector.sim.tello_emulator import TelloEmulator

            self.emulator = TelloEmulator(self.sim_drone, self.clock).start()
            self._closers.append(self.emulator.stop)
            self.drone = make_drone("tello", host=host, clock=self.clock, command_port=self.emulator.address[1])
        elif opts.drone == "tello":
            self.drone = make_drone("tello", host=host, clock=self.clock, command_port=opts.tello_port)
        if self.drone is not None:
            self._closers.append(self.drone.disconnect)
        if emulated:
            hw = self._console_emulators(grid, hw, opts)
        if hw.sensors:
            self.sensors = hardware_sensors(grid, hw, self.clock, opts.on_frame, emulated)
        else:
            if self.truth is None:
                raise ValueError("simulated sensors need a simulated drone (they compute CSI from its true pose): "
                                 "fly --drone sim, or the emulator (--drone tello --tello-host 127.0.0.1), "
                                 "or give real sensors with --hardware FILE")
            self.sensors = make_sensors("sim", grid=grid, clock=self.clock, on_frame=opts.on_frame, truth=self.truth,
                                        world=_world(opts), faults=opts.faults)
        self._closers.append(self.sensors.close)
        self.sensors_meta = self.sensors.describe()

    def _console_emulators(self, grid: Grid, hw: Hardware, opts: RigOptions) -> Hardware:
        """Put the `serial: emulated` boards on ptys, fed by the simulated drone's true pose; the file with their
        paths. They close after the sensors (the closers run in reverse)."""
        if self.truth is None:
            raise ValueError(f"{hw.source}: `serial: emulated` sensors measure the simulated drone: fly --drone sim "
                             "or the emulator (--drone tello --tello-host 127.0.0.1)")
        from collector.sim.console_sensors import emulate_serial_sensors

        hw, closer = emulate_serial_sensors(hw, grid, self.truth, self.clock, _world(opts), opts.console_faults)
        self._closers.append(closer)
        self.console_emulators = closer.emulators
        return hw

    def _sim_drone(self, grid: Grid, opts: RigOptions) -> None:
        """The simulated Tello the mission flies (directly, or through the emulator), faults applied."""
        from collector.sim.camera import FloorCamera
        from collector.sim.drone import SimFaults
        from collector.sim.faults import FaultyCamera

        plan = opts.faults
        camera = FloorCamera(grid.aruco, TELLO.camera, opts.seed)
        if plan is None and opts.drone == "sim" and not opts.autopilot and getattr(self.clock, "lockstep", False):
            from collector.sim.prefetch import PrefetchingCamera

            camera = self._prefetch = PrefetchingCamera(camera)
            self._closers.append(camera.close)
        self.sim_drone = make_drone("sim", clock=self.clock, grid=grid, seed=opts.seed,
                                    camera=FaultyCamera(camera, plan, self.clock) if plan else camera,
                                    faults=(plan.drone if plan and plan.drone else None) or SimFaults())
        if self._prefetch is not None:
            self._prefetch.attach(self.sim_drone)
        if plan is not None:
            self.sim_drone = plan.wrap_drone(self.sim_drone, self.clock)
        self.truth = self.sim_drone.true_pose
        self.swap_battery = self.sim_drone.swap_battery

    def _autopilot(self, grid: Grid, opts: RigOptions) -> None:
        """A simulated drone that flies by itself (live): a SimTello on the position controller, or kinematic."""
        import numpy as np

        from collector.sim.pilot import PathMover, Pilot, default_path

        waypoints = np.asarray(opts.path if opts.path is not None else default_path(grid), float).reshape(-1, 3)
        self.swap_battery = None
        if opts.drone == "kinematic":
            self.truth = PathMover(waypoints, opts.path_speed, self.clock.now()).true_pose
            return
        from collector.sim.drone import SimTello, SimTelloSettings

        tello = SimTello(self.clock, grid, SimTelloSettings(pad=tuple(waypoints[0, :2])), seed=opts.seed)
        tello.connect()
        self._closers.append(tello.disconnect)
        tello.takeoff()
        pilot = Pilot(tello, waypoints, self.clock)
        pilot.start()
        self._closers += [pilot.join, pilot.stop.set]
        self.sim_drone, self.truth = tello, tello.true_pose

    @functools.cached_property
    def estimator(self) -> PoseEstimator:
        from collector.vision import SIM_THRESHOLD_WINDOWS, EstimatorConfig, MarkerDetector, PoseEstimator

        profile = self.drone.profile if self.drone is not None else TELLO
        # the simulated camera's evenly lit floor needs one threshold pass; real (and emulated) video keeps two
        windows = {"threshold_windows": SIM_THRESHOLD_WINDOWS} if self.drone is self.sim_drone is not None else {}
        detector = MarkerDetector(self.grid.aruco, profile.camera, camera_offset=profile.camera_offset, **windows)
        if self._prefetch is not None:  # the markers of the frames rendered ahead go to this detector
            self._prefetch.attach(self.sim_drone, detector)
        return PoseEstimator(detector, EstimatorConfig())

    def close(self) -> None:
        for close in reversed(self._closers):
            try:
                close()
            except Exception:
                log.exception("while closing the rig")
        self._closers = []


def _emulated_serial(hw: Hardware) -> frozenset[int]:
    if not hw.serial_sensors:
        return frozenset()
    from collector.sensors.console_port import EMULATED

    return frozenset(s.id for s in hw.serial_sensors if s.serial == EMULATED)


def _world(opts: RigOptions) -> Any:
    from collector.sim.world import WorldSettings

    return WorldSettings(seed=opts.seed, session=opts.session, **opts.world)


def _ask_for_battery() -> None:
    input("Land complete. Swap the Tello's battery, put it on the pad, then press Enter... ")


def simulated_world(grid: Grid, *, seed: int = 0, session: int = 0, agc: dict | None = None, **settings: Any) -> Any:
    """The simulated CSI world itself (`CsiWorld`: `frames(sensor_id, positions, times, rng)`), for experiments
    that need CSI at chosen drone positions; `settings` override `WorldSettings`, `agc` its `AgcSettings`."""
    from collector.sim.agc import AgcSettings
    from collector.sim.world import CsiWorld, WorldSettings

    if agc is not None:
        settings["agc"] = AgcSettings(**agc)
    return CsiWorld(grid, WorldSettings(seed=seed, session=session, **settings))


def simulate_session(grid: Grid, out: Path, **kwargs: Any) -> Path:
    """A complete run straight from the simulated world, without flying (`localize simulate`): see
    `collector.sim.direct.simulate_run` for the keyword arguments."""
    from collector.sim.direct import simulate_run

    return simulate_run(grid, out, **kwargs)
