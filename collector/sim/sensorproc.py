"""The simulated sensors in their own process: the host's second core computes the CSI.

`SensorProcess` forks a child that runs `SimSensors` (the same UDP servers and world as in-process) on its
own lockstep `SimClock`, and is a relaxed *peer* of the host's clock (collector.clock.Peer): every few host
steps (and at every `sync`), the host ships those steps' times and the drone's new true-pose history rows
(t, x, y, z, yaw, pitch, roll at the physics rate) down a pipe, and the child moves its clock to each time in
turn, so its sensors send every frame due by then while the host flies on. The host's `sync` waits for the
child's answers: how many datagrams it has sent to the host (the barrier waits until the client handled them
all) and how many of the host's it has handled. The child interpolates the pose exactly as `SimTello.true_pose`
does, from the same rows, so a run is the same bit for bit in either layout (tests/test_determinism.py).

Only for a lockstep clock, a `SimTello` truth and no fault plan (fault counters live in the host); every
other case keeps the in-process sensors.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
from collections.abc import Callable
from typing import Any

import numpy as np

from collector.clock import SimClock
from collector.grid import Grid
from collector.sim.pose_history import pose_at, poses_at
from collector.sim.world import WorldSettings

log = logging.getLogger("ciuav.sim.sensorproc")
Address = tuple[str, int]
HISTORY_S = 130.0  # poses the child keeps (the drone keeps 120 s)
# Host steps per message to the child: fewer pipe round trips, while the child still starts on a capture's frames
# a few steps after the host (a `sync`, as at a capture's end, ships what is pending at once).
STEPS_PER_MESSAGE = 4
PHYSICS_SLACK_S = 1e-12  # SimTello steps its physics while t + dt <= clock + this


def history_of(truth: Any) -> Callable[[float], np.ndarray] | None:
    """`rows(after_t)`: the simulated drone's true-pose rows newer than after_t, physics advanced to now
    (`SimTello.pose_rows_after`); None when `truth` is not a SimTello's `true_pose` (a kinematic mover, a
    wrapped drone)."""
    drone = getattr(truth, "__self__", None)
    if drone is None or not hasattr(drone, "pose_rows_after") or getattr(truth, "__name__", "") != "true_pose":
        return None
    return drone.pose_rows_after


class _Truth:
    """The drone's pose at time t from shipped rows, the arithmetic of SimTello.true_pose_full."""

    def __init__(self) -> None:
        self.h = np.zeros((0, 7))

    def add(self, rows: np.ndarray) -> None:
        if len(rows):
            h = np.concatenate([self.h, rows])
            self.h = h[int(np.searchsorted(h[:, 0], h[-1, 0] - HISTORY_S)):]

    def __call__(self, t: float) -> tuple[float, float, float, float]:
        h = self.h
        if not len(h) or t < h[0, 0] - 1e-9:
            raise ValueError(f"true_pose: t={t:.3f} is before the shipped history")
        row = pose_at(h, t)
        return float(row[0]), float(row[1]), float(row[2]), float(row[3])

    def positions(self, times: list[float]) -> np.ndarray:
        """(N, 3) x, y, z at each time: `__call__`'s values, in one call."""
        h = self.h
        if not len(h) or (len(times) and min(times) < h[0, 0] - 1e-9):
            raise ValueError(f"true_pose: t={min(times, default=float('nan')):.3f} is before the shipped history")
        return poses_at(h, np.asarray(times, dtype=np.float64))[:, :3]


def _child(conn: Any, host_end: Any, grid: Grid, settings: WorldSettings, start: float) -> None:
    from collector.sim.sensors import SimSensors

    host_end.close()  # our copy of the host's end: without closing it, the host's death would not read as EOF

    clock = SimClock(start=start)
    truth = _Truth()
    sim = SimSensors(grid, truth, clock, settings)
    host: Address | None = None
    ahead = np.zeros((0, 7))  # shipped rows past the step being simulated
    conn.send(("addresses", sim.addresses))
    try:
        while True:
            try:
                msg = conn.recv()
            except EOFError:  # the host is gone
                break
            kind = msg[0]
            if kind == "host":
                host = tuple(msg[1])
                clock.attach(host, local=False)  # counted for the host; the host's barrier waits for it
                conn.send(("ok",))
            elif kind == "steps":
                _, steps, rows = msg
                ahead = np.concatenate([ahead, rows])
                for t, posted in steps:  # each host step in turn: frames are due, and stamped, as in lockstep
                    # the rows the host had at t (its physics never runs past its clock), as if shipped then
                    k = int(np.searchsorted(ahead[:, 0], t + PHYSICS_SLACK_S, side="right"))
                    truth.add(ahead[:k])
                    ahead = ahead[k:]
                    clock.advance_to(t)
                    for addr, n in posted.items():  # the host's datagrams up to t: the servers may handle them now
                        clock.set_ledger(addr, posted=n)
                    clock.sync()
                handled = {addr: clock.ledger(addr)[1] for addr in posted}
                conn.send(("at", t, clock.ledger(host)[0] if host else 0, handled, clock.stalls))
            elif kind == "close":
                break
    finally:
        sim.close()
        try:
            conn.send(("closed",))
            conn.close()
        except OSError:
            pass  # the host is gone


class SensorProcess:
    """The host side of the simulated sensors' process: a clock peer, and the sensors' addresses."""

    def __init__(self, grid: Grid, rows: Callable[[float], np.ndarray], clock: SimClock,
                 settings: WorldSettings | None = None):
        self.clock, self._rows = clock, rows
        # Not "fork": forking a process that already runs threads (a flight log writer, a test's leftovers) can
        # copy a lock some thread held and hang the child before it starts. The fork server is a fresh,
        # single-threaded process that has imported the simulator once; each child forks from it.
        ctx = mp.get_context("forkserver")
        ctx.set_forkserver_preload(["collector.sim.sensors", "collector.sim.sensorproc"])
        self._conn, child = ctx.Pipe()
        args = (child, self._conn, grid, settings or WorldSettings(), clock.now())
        self._proc = ctx.Process(target=_child, args=args, name="sim-sensors", daemon=True)
        self._proc.start()
        child.close()
        _, addresses = self._conn.recv()
        self.addresses: dict[int, Address] = {sid: tuple(a) for sid, a in addresses.items()}
        for addr in self.addresses.values():
            clock.attach(addr, local=False)  # the host posts to them; the child reports what they handled
        self._host: Address | None = None
        self._shipped_t = -np.inf
        self._sent_t: float | None = None
        self._sent_posted: dict[Address, int] = {}
        self._outstanding = 0
        self._pending: list[tuple[float, dict[Address, int]]] = []
        self.child_stalls = 0
        clock.add_peer(self)

    def set_host(self, host: Address) -> None:
        """The host client's address (an attached endpoint of the host's clock): the child counts what it
        sends there."""
        self._host = tuple(host)
        self._conn.send(("host", self._host))
        self._conn.recv()

    # -- collector.clock.Peer -------------------------------------------------------------------

    # Waited for by the host clock's `sync` only, not by every `sleep` (collector.clock.Peer): the child computes
    # a capture's frames while the host flies its steps, the host's client stamps them with the simulated time
    # of their batch, and every look the host takes at what the sensors did (ACK, DONE, STATUS) is a `sync`.
    relaxed = True

    def start(self, t: float) -> None:
        while self._outstanding and self._conn.poll():  # answers already here: read them, so neither pipe fills
            self._apply(self._conn.recv())
            self._outstanding -= 1
        self._sent_posted = {addr: self.clock.ledger(addr)[0] for addr in self.addresses.values()}
        self._pending.append((t, self._sent_posted))
        self._sent_t = t
        if len(self._pending) >= STEPS_PER_MESSAGE:
            self._flush()

    def _flush(self) -> None:
        """Ship the pending steps (each with the host's datagram counts at that step) and the pose rows so far."""
        if not self._pending:
            return
        rows = self._rows(self._shipped_t)
        if len(rows):
            self._shipped_t = float(rows[-1, 0])
        self._conn.send(("steps", self._pending, rows))
        self._pending = []
        self._outstanding += 1

    def catch_up(self, t: float) -> None:
        while True:
            self._flush()
            while self._outstanding:
                self._apply(self._conn.recv())
                self._outstanding -= 1
            posted = {addr: self.clock.ledger(addr)[0] for addr in self.addresses.values()}
            if self._sent_t is not None and self._sent_t >= t and posted == self._sent_posted:
                return
            self.start(t)  # time moved, or the host sent the sensors something since: one more round

    def _apply(self, reply: tuple) -> None:
        _, _t, to_host, handled, stalls = reply
        self.child_stalls = stalls
        if self._host is not None:
            self.clock.set_ledger(self._host, posted=to_host)
        for addr, n in handled.items():
            self.clock.set_ledger(addr, handled=n)

    def close(self) -> None:
        self.clock.remove_peer(self)
        try:
            while self._outstanding:
                self._conn.recv()
                self._outstanding -= 1
            self._conn.send(("close",))
            self._conn.recv()
        except (EOFError, OSError, BrokenPipeError):
            pass
        self._proc.join(timeout=5.0)
        if self._proc.is_alive():
            log.warning("simulated sensors' process did not stop: terminating it")
            self._proc.terminate()
            self._proc.join(timeout=2.0)
        for addr in self.addresses.values():
            self.clock.detach(addr)
        self._conn.close()
