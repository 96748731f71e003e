"""Clocks: one time source for the whole system.

The mission, the drone and the sensors all ask a `Clock` for the time and sleep on it. With real
hardware that is the wall clock. In the simulator it is a `SimClock`:

- `SimClock()` (the default) runs as fast as the machine allows, in lockstep: `sleep(dt)` moves
  time forward at once, but only after every *participant* (a simulated sensor thread that
  produces frames on its own schedule) has done all the work due up to the current time. So a
  simulated 10 s capture takes a fraction of a second and no frame is ever late.
- `SimClock(speed=1.0)` follows the wall clock (scaled by `speed`): real time on request.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol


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

    # How long `sleep` waits (wall seconds) for a participant that neither works nor waits:
    # a stuck thread slows the simulation down but never deadlocks it.
    PARTICIPANT_TIMEOUT = 2.0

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

    @property
    def realtime(self) -> bool:
        return self.speed is not None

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
            deadline = time.monotonic() + self.PARTICIPANT_TIMEOUT
            while not self._all_idle():
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(left)
            self._t += dt
            self._cond.notify_all()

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

    def _all_idle(self) -> bool:
        return all(self._waiting.get(p, -1.0) > self._t for p in self._participants)
