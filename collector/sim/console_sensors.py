"""Emulated console_test sensors fed by the simulated world (the serial counterpart of collector/sim/sensors.py).

`start_console_emulators` puts one `ConsoleEmulator` per grid sensor on a pty, each printing the CSI the
simulated world gives for the drone's true pose at each ping reply. `emulate_serial_sensors` does it for the
serial sensors of a hardware file whose port is `emulated`, and returns the file with their pty paths: how a
simulated flight (`--drone sim`) gets real serial I/O, through pyserial, end to end.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from collector.clock import Clock
from collector.grid import Grid
from collector.hardware import Hardware
from collector.sensors.console_port import EMULATED
from collector.sim.console_emulator import ConsoleEmulator, ConsoleFaults
from collector.sim.world import DRONE_MAC, CsiWorld, WorldSettings

TruePose = Callable[[float], tuple]


class EmulatorSet:
    """The closer of a set of emulators (call it), with the emulators by sensor id."""

    def __init__(self, emulators: dict[int, ConsoleEmulator]):
        self.emulators = emulators

    def __call__(self) -> None:
        for e in self.emulators.values():
            e.close()


def start_console_emulators(grid: Grid, true_pose: TruePose, clock: Clock, world_settings: WorldSettings | None = None,
                            faults: dict[int, ConsoleFaults] | None = None, ssid: str = "TELLO-5A3CE1",
                            password: str | None = None, auto_ping: bool = True, sensor_ids: list[int] | None = None,
                            ) -> tuple[dict[int, str], EmulatorSet]:
    """One emulated board per grid sensor (or per `sensor_ids`), measuring the simulated drone (the access
    point of the direct topology). Returns ({sensor id: pty path}, closer); `closer.emulators` holds them."""
    settings = world_settings or WorldSettings()
    world = CsiWorld(grid, settings)
    lock = threading.Lock()  # CsiWorld keeps per-sensor AGC memory: one call at a time
    emulators = {}
    for s in grid.room.sensors:
        if sensor_ids is not None and s.id not in sensor_ids:
            continue
        rng = np.random.default_rng([settings.seed, settings.session, s.id, 77])
        seqs = iter(range(2**62))

        def source(times, sid=s.id, rng=rng, seqs=seqs):
            positions = np.array([true_pose(t)[:3] for t in times])
            with lock:
                return world.frame_list(sid, positions, times, [next(seqs) for _ in times], rng)

        emulators[s.id] = ConsoleEmulator(s.id, source, clock, ssid, password, DRONE_MAC,
                                          (faults or {}).get(s.id), seed=settings.seed, auto_ping=auto_ping,
                                          channel=grid.channel)
    return {sid: e.port for sid, e in emulators.items()}, EmulatorSet(emulators)


def emulate_serial_sensors(hw: Hardware, grid: Grid, true_pose: TruePose, clock: Clock,
                           world_settings: WorldSettings | None = None,
                           faults: dict[int, ConsoleFaults] | None = None) -> tuple[Hardware, EmulatorSet]:
    """Start a board for every serial sensor of `hw` on port `emulated` (joined to `hw.network`); returns `hw`
    with their pty paths in place, and the closer."""
    ids = [s.id for s in hw.serial_sensors if s.serial == EMULATED]
    if ids and (hw.network is None or hw.network.topology != "direct"):
        raise ValueError(f"{hw.source}: emulated serial sensors need network.topology: direct (the drone is the AP)")
    if not ids:
        return hw, EmulatorSet({})
    ports, closer = start_console_emulators(grid, true_pose, clock, world_settings, faults, hw.network.ssid,
                                            hw.network.password, sensor_ids=ids)
    sensors = tuple(replace(s, serial=ports[s.id]) if s.id in ports else s for s in hw.sensors)
    return replace(hw, sensors=sensors), closer
