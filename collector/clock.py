"""Clocks: one time source for the whole system.

The mission, the drone and the sensors all ask a `Clock` for the time and sleep on it. With real
hardware that is the wall clock. In the simulator it is a `SimClock`:

- `SimClock()` (the default) runs as fast as the machine allows, in lockstep: `sleep(dt)` moves
  time forward at once, but only after every *participant* (a simulated sensor thread that
  produces frames on its own schedule) has done all the work due up to the current time and every
  datagram between *endpoints* (the simulated sensors' and the host client's sockets) has been
  handled by its receiver. So a simulated 10 s capture takes a fraction of a second, no frame is
  ever late, and a seeded run is the same bit for bit whatever the machine's load: nothing waits on
  the wall clock (`sync` is that barrier; see docs/sensor-protocol.md, "Clock").
- `SimClock(speed=1.0)` follows the wall clock (scaled by `speed`): real time on request.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Protocol

log = logging.getLogger("ciuav.clock")
Address = tuple[str, int]


class Clock(Protocol):
    def now(self) -> float: ...

    def sleep(self, dt: float) -> None: ...


class Peer(Protocol):
    """A process that simulates part of the world on its own copy of the clock (collector.sim.sensorproc):
    `start(t)` asks it to catch up with t (without waiting), `catch_up(t)` waits until it has.

    A `relaxed` peer (a true attribute) is waited for only by `sync` (and `advance_to`), not by every `sleep`:
    it may run behind the host's clock, in parallel with it, because nothing it does is seen by the host
    before the host syncs (the simulated sensors' frames carry their own simulated time)."""

    def start(self, t: float) -> None: ...

    def catch_up(self, t: float) -> None: ...


class WallClock:
    """Monotonic wall time, in seconds since construction."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def now(self) -> float:
        return time.monotonic() - self._t0

    def sleep(self, dt: float) -> None:
        if dt > 0:
            time.sleep(dt)


class SimClock:
    """Simulated time shared by the simulated world, drone and sensors."""

    # A barrier that has not opened after this many wall seconds is a bug (a participant stuck, a
    # datagram gone): it is logged and counted in `stalls`, then time moves on. It is no timing: under
    # any load the barrier opens long before, so it never decides what a seeded run does.
    STALL_WALL_S = 60.0

    def __init__(self, speed: float | None = None, start: float = 0.0):
        if speed is not None and speed <= 0:
            raise ValueError(f"SimClock speed must be > 0 or None (as fast as possible), got {speed}")
        self.speed = speed
        self._t = float(start)
        self._wall0 = time.monotonic()
        # One lock, three conditions, so a change wakes only those it concerns: `_cond` the workers waiting for a
        # time (time moved), `_idle` the barrier (a worker waits, left, or a datagram was handled), `_posted` a
        # receiver waiting for a datagram to be posted (a peer's report).
        lock = threading.RLock()
        self._cond = threading.Condition(lock)
        self._idle = threading.Condition(lock)
        self._posted = threading.Condition(lock)
        self._waiting: dict[int, float] = {}  # participant token -> time it waits for
        self._participants: set[int] = set()
        self._next_token = 0
        # attached endpoint -> [datagrams posted to it, datagrams it handled], both cumulative; the barrier
        # waits for the local ones to balance (a remote one is balanced by the peer process that owns it)
        self._ledger: dict[Address, list[int]] = {}
        self._local: set[Address] = set()
        self._peers: list[Peer] = []
        self.stalls = 0

    @property
    def realtime(self) -> bool:
        return self.speed is not None

    @property
    def lockstep(self) -> bool:
        """Time moves only in `sleep`, behind the `sync` barrier (not for `SimClock(speed=...)`)."""
        return self.speed is None

    def now(self) -> float:
        if self.speed is not None:
            return self._t + (time.monotonic() - self._wall0) * self.speed
        return self._t

    def sleep(self, dt: float) -> None:
        if dt <= 0:
            return
        if self.speed is not None:
            time.sleep(dt / self.speed)
            return
        self._barrier(all_peers=False)
        with self._cond:
            self._t += dt
            self._cond.notify_all()
        for peer in self._peers:  # a peer process works on the step while this one does its own
            peer.start(self._t)

    def sync(self) -> None:
        """Block until the simulated world has caught up with now: every participant waits for a later
        time (or left), every peer process caught up, and every datagram posted to a local endpoint was
        handled. No-op in real time."""
        if self.speed is not None:
            return
        self._barrier()

    def advance_to(self, t: float) -> None:
        """A peer process's clock: catch up, then move to t (never back)."""
        self._barrier()
        with self._cond:
            self._t = max(self._t, float(t))
            self._cond.notify_all()

    def add_peer(self, peer: Peer) -> None:
        self._peers.append(peer)

    def remove_peer(self, peer: Peer) -> None:
        if peer in self._peers:
            self._peers.remove(peer)

    def _barrier(self, all_peers: bool = True) -> None:
        """`all_peers=False` (a `sleep`): relaxed peers are not waited for."""
        self._wait_local()
        peers = [p for p in self._peers if all_peers or not getattr(p, "relaxed", False)]
        if peers:
            for peer in peers:
                peer.catch_up(self._t)
            self._wait_local()

    def _wait_local(self) -> None:
        with self._cond:
            deadline = time.monotonic() + self.STALL_WALL_S
            while not (self._all_idle() and self._balanced()):
                left = deadline - time.monotonic()
                if left <= 0:
                    self.stalls += 1
                    log.error("SimClock: the simulated world did not catch up with t=%.3f in %.0f wall seconds "
                              "(participants waiting %s, ledger %s): moving on", self._t, self.STALL_WALL_S,
                              self._waiting, self._ledger)
                    return
                self._idle.wait(left)

    def _balanced(self) -> bool:
        return all(self._ledger[a][0] <= self._ledger[a][1] for a in self._local)

    def jump(self, dt: float) -> None:
        """Move time by dt without waiting for anyone (fault injection: a clock jump)."""
        with self._cond:
            self._t += dt
            self._cond.notify_all()
            self._idle.notify_all()

    # -- participants (threads that must keep up with simulated time) --------------------------

    def join(self) -> int:
        """Register the calling worker; returns a token for `wait_until` and `leave`."""
        with self._cond:
            token = self._next_token
            self._next_token += 1
            self._participants.add(token)
            return token

    def leave(self, token: int) -> None:
        with self._cond:
            self._participants.discard(token)
            self._waiting.pop(token, None)
            self._idle.notify_all()

    def wait_until(self, t: float, token: int | None = None, stop: threading.Event | None = None) -> bool:
        """Block until simulated time reaches t. Returns False if `stop` was set first."""
        if self.speed is not None:
            while True:
                if stop is not None and stop.is_set():
                    return False
                left = (t - self.now()) / self.speed
                if left <= 0:
                    return True
                time.sleep(min(left, 0.05))
        with self._cond:
            while self._t < t:
                if stop is not None and stop.is_set():
                    self._waiting.pop(token, None)
                    return False
                # Notify only when this worker's state changes (it starts waiting for t) and it was the last busy
                # one: only the barrier cares, and it can open only then (an unbalanced ledger notifies when a
                # datagram is handled). Notifying on every wake-up made two waiting workers wake each other
                # without end, a spin that took a core from the rest of the simulation between steps.
                if token is not None and self._waiting.get(token) != t:
                    self._waiting[token] = t
                    if self._all_idle():
                        self._idle.notify_all()
                self._cond.wait(0.05)
            self._waiting.pop(token, None)
            return True

    # -- endpoints (sockets whose datagrams the barrier waits for) -----------------------------------

    def attach(self, address: Address, local: bool = True) -> None:
        """Count datagrams sent to this socket address (a simulated sensor's or the host client's). The
        barrier waits for a local endpoint's datagrams; a remote one (a socket of a peer process) is
        only counted, for the peer."""
        with self._cond:
            key = tuple(address)
            self._ledger.setdefault(key, [0, 0])
            if local:
                self._local.add(key)

    def detach(self, address: Address) -> None:
        with self._cond:
            key = tuple(address)
            self._ledger.pop(key, None)
            self._local.discard(key)
            self._idle.notify_all()
            self._posted.notify_all()

    def attached(self, address: Address) -> bool:
        return tuple(address) in self._ledger

    def post(self, to: Address, n: int = 1) -> bool:
        """n datagrams are about to be sent to `to`; True if they count (`to` is attached)."""
        with self._cond:
            entry = self._ledger.get(tuple(to))
            if entry is None:
                return False
            entry[0] += n
            return True

    def handled(self, at: Address, n: int = 1) -> None:
        """The receiver at `at` has handled n datagrams from an attached endpoint (or a post was not sent)."""
        with self._cond:
            entry = self._ledger.get(tuple(at))
            if entry is not None:
                entry[1] += n
                if entry[0] <= entry[1]:  # only the barrier waits for handled datagrams, and only for balance
                    self._idle.notify_all()

    def wait_posted(self, address: Address) -> None:
        """A receiver about to handle a datagram from an attached endpoint: wait until the datagram is known to
        have been posted. In one process it always is; a peer process learns of the host's datagrams with the
        host's time, so a command is handled at the simulated time it was sent, never before."""
        with self._cond:
            entry = self._ledger.get(tuple(address))
            deadline = time.monotonic() + self.STALL_WALL_S
            while entry is not None and entry[0] <= entry[1] and time.monotonic() < deadline:
                self._posted.wait(deadline - time.monotonic())
                entry = self._ledger.get(tuple(address))

    def ledger(self, address: Address) -> tuple[int, int]:
        """(posted, handled) so far for an attached endpoint."""
        with self._cond:
            posted, handled = self._ledger.get(tuple(address), (0, 0))
            return posted, handled

    def set_ledger(self, address: Address, posted: int | None = None, handled: int | None = None) -> None:
        """A peer's totals for an endpoint: what it posted to ours, or what its endpoint handled of ours."""
        with self._cond:
            entry = self._ledger.get(tuple(address))
            if entry is None:
                return
            before = tuple(entry)
            if posted is not None:
                entry[0] = max(entry[0], posted)
            if handled is not None:
                entry[1] = max(entry[1], handled)
            if entry[0] != before[0]:  # a peer reports every endpoint at every step, mostly unchanged
                self._posted.notify_all()
            if entry[1] != before[1]:
                self._idle.notify_all()

    def _all_idle(self) -> bool:
        return all(self._waiting.get(p, -1.0) > self._t for p in self._participants)
