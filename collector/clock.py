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
        self._cond = threading.Condition()
        self._waiting: dict[int, float] = {}  # participant token -> time it waits for
        self._participants: set[int] = set()
        self._next_token = 0
        self._in_flight: dict[Address, int] = {}  # attached endpoint -> datagrams posted to it, not yet handled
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
        with self._cond:
            self._barrier()
            self._t += dt
            self._cond.notify_all()

    def sync(self) -> None:
        """Block until the simulated world has caught up with now: every participant waits for a later
        time (or left), and every datagram posted between attached endpoints was handled. No-op in real time."""
        if self.speed is not None:
            return
        with self._cond:
            self._barrier()

    def _barrier(self) -> None:
        deadline = time.monotonic() + self.STALL_WALL_S
        while not (self._all_idle() and not any(self._in_flight.values())):
            left = deadline - time.monotonic()
            if left <= 0:
                self.stalls += 1
                log.error("SimClock: the simulated world did not catch up with t=%.3f in %.0f wall seconds "
                          "(participants waiting %s, datagrams in flight %s): moving on", self._t,
                          self.STALL_WALL_S, self._waiting, self._in_flight)
                return
            self._cond.wait(left)

    def jump(self, dt: float) -> None:
        """Move time by dt without waiting for anyone (fault injection: a clock jump)."""
        with self._cond:
            self._t += dt
            self._cond.notify_all()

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
            self._cond.notify_all()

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
                if token is not None:
                    self._waiting[token] = t
                self._cond.notify_all()
                self._cond.wait(0.05)
            self._waiting.pop(token, None)
            return True

    # -- endpoints (sockets whose datagrams the barrier waits for) -----------------------------------

    def attach(self, address: Address) -> None:
        """Count datagrams sent to this socket address (a simulated sensor's or the host client's)."""
        with self._cond:
            self._in_flight.setdefault(tuple(address), 0)

    def detach(self, address: Address) -> None:
        with self._cond:
            self._in_flight.pop(tuple(address), None)
            self._cond.notify_all()

    def attached(self, address: Address) -> bool:
        return tuple(address) in self._in_flight

    def post(self, to: Address, n: int = 1) -> bool:
        """n datagrams are about to be sent to `to`; True if they count (`to` is attached)."""
        with self._cond:
            key = tuple(to)
            if key not in self._in_flight:
                return False
            self._in_flight[key] += n
            return True

    def handled(self, at: Address, n: int = 1) -> None:
        """The receiver at `at` has handled n datagrams from an attached endpoint (or a post was not sent)."""
        with self._cond:
            key = tuple(at)
            if key in self._in_flight:
                self._in_flight[key] = max(0, self._in_flight[key] - n)
                self._cond.notify_all()

    def _all_idle(self) -> bool:
        return all(self._waiting.get(p, -1.0) > self._t for p in self._participants)
