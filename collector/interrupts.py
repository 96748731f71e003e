"""Ctrl-C, SIGTERM and the deliberate emergency stop while a drone may be in the air.

The first Ctrl-C (SIGINT) or SIGTERM raises `KeyboardInterrupt`: the mission lands and saves. Every later
one is only counted and answered with a warning: raising again would break off the landing itself (a
second Ctrl-C used to reach the "landing failed" branch and cut the motors: a fall from 1-2 m). Cutting
the motors is a separate, deliberate key: Ctrl-\\ (SIGQUIT) raises `EmergencyStopRequested`, and the
mission then calls `drone.emergency()`.

Signal handlers can only be installed from the main thread; elsewhere `SignalGuard` does nothing and
Python's default Ctrl-C behaviour applies (the mission then treats a `KeyboardInterrupt` that reaches
its landing as "keep landing", never as a landing failure).
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator

EMERGENCY_KEY = "Ctrl-\\"
_EMERGENCY_SIGNAL = getattr(signal, "SIGQUIT", None)  # Ctrl-\ in a terminal (no SIGQUIT on Windows)


class EmergencyStopRequested(BaseException):  # noqa: N818 - not an error: the user's deliberate request
    """The user asked to cut the motors now (Ctrl-\\): not a failure, and never caught as one."""


def stop_hint() -> str:
    return (f"landing continues (more Ctrl-C do not stop it); to cut the motors instead press {EMERGENCY_KEY} "
            "(EMERGENCY STOP: the drone falls)")


class SignalGuard:
    """Installs the handlers for one `collect` call and counts what arrived.

    `signals`: how many SIGINT/SIGTERM arrived; `emergency_requested`: Ctrl-\\ was pressed. `warn` prints
    the warning (stderr by default; tests pass their own)."""

    def __init__(self, warn: Callable[[str], None] | None = None):
        self.signals = 0
        self.names: list[str] = []
        self.emergency_requested = False
        self._warn = warn or (lambda text: print(f"collect: {text}", file=sys.stderr, flush=True))
        self._previous: dict[int, object] = {}

    def _on_stop(self, signum: int, _frame: object) -> None:
        name = signal.Signals(signum).name
        self.signals += 1
        self.names.append(name)
        if self.signals == 1:
            raise KeyboardInterrupt(name)
        self._warn(f"{name} again ({self.signals}): {stop_hint()}")

    def _on_emergency(self, signum: int, _frame: object) -> None:
        if self.emergency_requested:
            return  # already cutting the motors
        self.emergency_requested = True
        raise EmergencyStopRequested(f"{EMERGENCY_KEY} ({signal.Signals(signum).name}): emergency stop requested")

    @contextlib.contextmanager
    def installed(self) -> Iterator[SignalGuard]:
        if threading.current_thread() is not threading.main_thread():
            yield self
            return
        wanted = {signal.SIGINT: self._on_stop, signal.SIGTERM: self._on_stop}
        if _EMERGENCY_SIGNAL is not None:
            wanted[_EMERGENCY_SIGNAL] = self._on_emergency
        for signum, handler in wanted.items():
            self._previous[signum] = signal.signal(signum, handler)
        try:
            yield self
        finally:
            for signum, handler in self._previous.items():
                signal.signal(signum, handler)
            self._previous.clear()
