"""Bringing the drone down whatever happens: after an unhandled error, a Ctrl-C or the emergency key.

Ctrl-C lands and saves, and further Ctrl-C never break off the landing; only a landing that fails by itself
(the drone's own error) or the user's deliberate emergency key (Ctrl-\\, `collector.interrupts`) cuts the
motors. Bookkeeping on the way down never stands between the drone and the floor (`SafeLanding.quietly`).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

from collector.interrupts import EMERGENCY_KEY, EmergencyStopRequested, stop_hint
from collector.mission.report import MissionStats
from collector.ports import Drone

log = logging.getLogger("ciuav.mission")
USER_EMERGENCY = f"requested by the user ({EMERGENCY_KEY})"


class SafeLanding:
    """Lands `drone` (or cuts its motors) and records how in `stats` (landing, emergency_stops, interrupts)."""

    def __init__(self, drone: Drone, stats: MissionStats):
        self.drone, self.stats = drone, stats

    def quietly(self, call: Callable[..., Any], *args: Any, **kwargs: Any) -> None:
        """Bookkeeping on the way down (a log line, meta.json) must never stand between the drone and the
        floor: an interrupt or an error here is logged and skipped; the emergency key is obeyed at once."""
        try:
            call(*args, **kwargs)
        except EmergencyStopRequested:
            self.emergency(USER_EMERGENCY)
        except BaseException:  # noqa: BLE001 - including KeyboardInterrupt: the landing comes first
            log.exception("while stopping: %s failed (skipped)", getattr(call, "__name__", call))

    def land(self) -> None:
        """Land, whatever it takes. A Ctrl-C (KeyboardInterrupt) that reaches here re-issues the landing: it
        is never a landing failure. Only a landing that fails by itself (the drone's own error), or the user's
        deliberate emergency key, cuts the motors."""
        while True:
            try:
                if not self.drone.is_flying:  # on the floor already (or never took off): landing stays as it is
                    return
                self.drone.send_rc(0, 0, 0, 0)
                self.drone.land()
                self.stats.landing = "landed"
                return
            except EmergencyStopRequested:
                self.emergency(USER_EMERGENCY)
                return
            except KeyboardInterrupt:
                self.stats.interrupts_while_landing += 1
                log.warning("interrupt while landing: %s", stop_hint())
            except Exception as e:  # noqa: BLE001 - the drone's own failure to land
                log.exception("landing failed: emergency stop")
                self.emergency(f"landing failed ({type(e).__name__}: {e})")
                return

    def emergency(self, why: str) -> None:
        """Motors off at once (the drone falls): only for the emergency key or a landing that failed."""
        self.stats.emergency_stops.append(why)
        self.stats.landing = f"emergency stop: {why}"
        log.error("EMERGENCY STOP, motors cut: %s", why)
        for _ in range(3):  # an interrupt must not stop the stop itself
            try:
                self.drone.emergency()
                return
            except (KeyboardInterrupt, EmergencyStopRequested):
                continue
            except Exception:  # noqa: BLE001
                log.exception("emergency stop failed")
                return
