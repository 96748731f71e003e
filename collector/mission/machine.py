"""The collection state machine: fly every grid point, hold, capture CSI, save, go on.

States and the transitions between them are explicit (`State`), and every transition is logged
with its reason (terminal, Rerun text log, `meta.json` events). The mission sees hardware only
through the ports of `collector.ports` (drone, sensors, recorder, flight log, clock), so the simulator
and the real hardware run exactly this code. It owns its loop: during a capture it polls the sensors
between its own hold steps (`collector.mission.capture` decides retries and re-captures). Every rc command
passes the guard (`collector.mission.step`); any unhandled error or Ctrl-C lands the drone and saves
(`collector.mission.landing`).
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import time
from collections.abc import Callable
from typing import Any

from collector.clock import Clock
from collector.control import within_tolerance
from collector.grid import Grid, Target
from collector.interrupts import EmergencyStopRequested
from collector.labels import PoseTrack
from collector.mission.battery import BatteryBudget, point_need_s
from collector.mission.capture import Next, PointCapture
from collector.mission.landing import USER_EMERGENCY, SafeLanding
from collector.mission.report import LabelErrors, MissionStats, json_safe, summary
from collector.mission.settings import MissionAborted, MissionSettings
from collector.mission.step import ControlStep
from collector.mission.tour import SegmentTour
from collector.ports import CaptureResult, Drone, Estimator, FlightLogger, Recorder, Sensors
from collector.preflight import sensor_health

log = logging.getLogger("ciuav.mission")


class State(enum.Enum):
    PREFLIGHT = "preflight"
    TAKEOFF = "takeoff"
    NEXT = "next"
    GOTO = "goto"
    SETTLE = "settle"
    CAPTURE = "capture"
    RECOVER = "lost-marker recovery"
    RETURN_LAND = "return and land"
    BATTERY_SWAP = "battery swap"
    DONE = "done"
    ABORT = "abort"


class Mission:
    """Runs one flight segment over the targets not yet done in `writer`."""

    def __init__(self, grid: Grid, drone: Drone, sensors: Sensors, writer: Recorder, clock: Clock,
                 estimator: Estimator, *, flightlog: FlightLogger | None = None,
                 settings: MissionSettings | None = None,
                 truth: Callable[[float], tuple[float, float, float, float]] | None = None,
                 swap_battery: Callable[[], None] | None = None, progress: Callable[[int, int], None] | None = None,
                 seed: int = 0):
        self.grid, self.drone, self.sensors, self.writer, self.clock = grid, drone, sensors, writer, clock
        self.estimator, self.flightlog = estimator, flightlog
        self.s = settings or MissionSettings()
        self.truth = truth  # callable t -> (x, y, z, yaw) in the simulator, else None
        self.swap_battery = swap_battery  # callable that waits for a fresh battery
        self.progress = progress  # callable(done, total, eta_s)
        self.seed = seed
        self.stats = MissionStats()
        self.step = ControlStep(drone, estimator, clock, grid.geofence, self.s, self.stats, flightlog, truth)
        self.safe_landing = SafeLanding(drone, self.stats)
        self.tour = SegmentTour(grid, drone.profile, seed)
        self.battery = BatteryBudget(drone.profile, self.s.battery_reserve_pct)
        self.state = State.PREFLIGHT
        self.targets = grid.targets()
        self.pad: tuple[float, float] | None = None  # where it took off: it lands there to swap batteries
        self.remaining: list[Target] = []
        self.target: Target | None = None
        self.waypoints: list[tuple[float, float, float]] = []
        self._t_state = 0.0
        self._capture_id = 0
        self._resume_after_recover = State.NEXT
        self._label_errors = LabelErrors()

    @property
    def pose(self) -> Any:
        """The latest pose estimate (`collector.vision.Pose`), None before the first control step."""
        return self.step.pose

    # -- the loop --------------------------------------------------------------------------------

    def run(self) -> MissionStats:
        wall0 = time.perf_counter()
        handlers = {
            State.PREFLIGHT: self._preflight, State.TAKEOFF: self._takeoff, State.NEXT: self._next,
            State.GOTO: self._goto, State.SETTLE: self._settle, State.CAPTURE: self._capture,
            State.RECOVER: self._recover, State.RETURN_LAND: self._return_land,
            State.BATTERY_SWAP: self._battery_swap,
        }
        done = self.writer.done_points()
        self.remaining = [t for t in self.targets if t.point_id not in done]
        down = self.safe_landing
        try:
            if self.flightlog:
                self.flightlog.log_setup(self.grid, self.targets, done, profile=self.drone.profile,
                                         start=self.truth(self.clock.now()) if self.truth else None)
            self.writer.set_status("running")
            while self.state not in (State.DONE, State.ABORT):
                handlers[self.state]()
            status = "complete" if not self.remaining else "interrupted"
            self.writer.set_status(status, stats=json_safe(self.summary()))
        except EmergencyStopRequested as e:
            down.quietly(self._transition, State.ABORT, str(e))
            down.emergency(USER_EMERGENCY)
            down.quietly(self.writer.set_status, "aborted", error=str(e), stats=json_safe(self.summary()))
            raise
        except KeyboardInterrupt as e:
            down.quietly(self._transition, State.RETURN_LAND, f"{e or 'Ctrl-C'}: landing and saving")
            down.land()
            down.quietly(self.writer.set_status, "interrupted", stats=json_safe(self.summary()))
            raise
        except BaseException as e:
            down.quietly(self._transition, State.ABORT, f"unhandled error: {type(e).__name__}: {e}")
            down.land()
            try:
                self.writer.set_status("aborted", error=f"{type(e).__name__}: {e}", stats=json_safe(self.summary()))
            except Exception:  # the disk may be what failed; the captures already written are intact
                log.exception("could not record the abort in meta.json")
            raise
        finally:
            self.stats.wall_s = time.perf_counter() - wall0
        return self.stats

    def _transition(self, new: State, reason: str) -> None:
        t = self.clock.now()
        old = self.state
        self.stats.transitions.append((t, old.value, new.value, reason))
        text = f"{old.value} -> {new.value}: {reason}"
        warn = new in (State.ABORT, State.RECOVER)
        log.log(logging.WARNING if warn else logging.INFO, "t=%.1fs %s", t, text)
        if self.flightlog:
            self.flightlog.log_event(t, text, level="WARN" if warn else "INFO", state=new.value)
        self.state, self._t_state = new, t

    def _setpoint(self, xyz) -> tuple[float, float, float, float]:
        return (xyz[0], xyz[1], xyz[2], self.s.yaw_setpoint)

    def _lost(self) -> bool:
        return self.pose is not None and not self.pose.valid and self.drone.is_flying

    # -- states ----------------------------------------------------------------------------------

    def _preflight(self) -> None:
        st = self.drone.state()
        if st.battery < self.s.min_takeoff_battery:
            if self.swap_battery is None or self.stats.battery_swaps >= self.s.max_battery_swaps:
                raise MissionAborted(f"battery {st.battery} % below {self.s.min_takeoff_battery} % and no way to swap")
            self._transition(State.BATTERY_SWAP, f"battery {st.battery} % too low to take off")
            return
        health = sensor_health(self.sensors)  # asked up to three times
        problems = [p if p.startswith((f"sensor {sid} ", f"sensor {sid}:")) else f"sensor {sid}: {p}"
                    for sid, p in sorted(health.items()) if p is not None]
        if problems:  # before take-off, a sensor that does not work is the user's to fix: nothing flies
            raise MissionAborted("sensors not ready, the drone did not take off: " + "; ".join(problems))
        self._transition(State.TAKEOFF, f"battery {st.battery} %, sensors {sorted(health)} all answering")

    def _takeoff(self) -> None:
        self.battery.took_off(self.clock.now(), self.drone.state().battery)
        self.drone.takeoff()
        self.stats.landing = "in the air"
        for _ in range(int(3.0 / self.s.dt)):
            self.step(None)
            if self.pose.valid:
                break
        if not self.pose.valid:
            self._resume_after_recover = State.NEXT
            self._transition(State.RECOVER, "no markers in view after take-off")
            return
        if self.pad is None:
            self.pad = (self.pose.x, self.pose.y)
        self._plan()
        self._transition(State.NEXT, f"airborne at z={self.pose.z:.2f} m, {len(self.remaining)} points to go")

    def _plan(self) -> None:
        self.remaining = self.tour.plan(self.remaining, (self.pose.x, self.pose.y, self.pose.z))
        self.stats.tour_lower_bound_s = self.tour.lower_bound_s

    def _next(self) -> None:
        if not self.remaining:
            self._transition(State.RETURN_LAND, "all points captured")
            return
        nxt = self.remaining[0]
        if not self._battery_fits(nxt):
            self._transition(State.RETURN_LAND, f"battery {self.drone.state().battery} % does not cover point "
                                                f"{nxt.point_id} plus the way back and the reserve")
            return
        self.target = nxt
        self.waypoints = self.tour.way_to(nxt, (self.pose.x, self.pose.y, self.pose.z))
        if self.flightlog:
            self.flightlog.log_targets(self.clock.now(), self.targets, self.writer.done_points(), nxt.point_id)
        self._transition(State.GOTO, f"point {nxt.point_id} at {_xyz(nxt.xyz)}, {len(self.remaining)} to go")

    def _battery_fits(self, target: Target) -> bool:
        """Enough charge to fly there, settle, capture, fly back to the pad and land, above the reserve?"""
        here, pad = (self.pose.x, self.pose.y, self.pose.z), (*self.pad, target.z)
        need_s = point_need_s(here, target.xyz, pad, self.drone.profile, self.grid.capture, self.s.hold_s)
        return self.battery.covers(need_s, self.drone.state().battery, self.clock.now())

    def _goto(self) -> None:
        if self._lost():
            self._enter_recover(State.GOTO)
            return
        if not self.waypoints:
            self._transition(State.SETTLE, f"at point {self.target.point_id}")
            return
        wp = self.waypoints[0]
        final = len(self.waypoints) == 1
        self.step(self._setpoint(wp))
        dist = math.dist((self.pose.x, self.pose.y, self.pose.z), wp)
        if final and dist < 3 * self.s.tol_xy or not final and dist < self.s.waypoint_radius:
            self.waypoints.pop(0)
        elif self.clock.now() - self._t_state > self.s.goto_timeout_s:
            raise MissionAborted(f"could not reach point {self.target.point_id} in {self.s.goto_timeout_s} s")

    def _in_tolerance(self) -> bool:
        return self.pose.valid and within_tolerance(self.pose, self._setpoint(self.target.xyz),
                                                    self.s.tol_xy, self.s.tol_z, self.s.tol_yaw)

    def _settle(self) -> None:
        held_since = None
        while True:
            if self._lost():
                self._enter_recover(State.GOTO)
                return
            self.step(self._setpoint(self.target.xyz))
            now = self.clock.now()
            if self._in_tolerance():
                held_since = now if held_since is None else held_since
                if now - held_since >= self.s.hold_s:
                    self._transition(State.CAPTURE, f"within tolerance for {self.s.hold_s} s")
                    return
            else:
                held_since = None
            if now - self._t_state > self.s.settle_timeout_s:
                self._transition(State.CAPTURE, f"not settled after {self.s.settle_timeout_s} s: capturing, "
                                                "out-of-tolerance frames are flagged")
                return

    def _capture(self) -> None:
        """Capture all sensors while holding at the target; `PointCapture` says retry, re-capture or save."""
        target = self.target
        point = PointCapture(target.point_id, self.grid.capture, list(self.sensors.ids), self.s, self._event)
        unknown0 = getattr(self.sensors, "unknown_dropped", 0)
        while True:
            for sid, lost in point.take(self._capture_once(point)).items():
                self.stats.lost[sid] = self.stats.lost.get(sid, 0) + lost
            nxt = point.next()
            if nxt is Next.RETRY:
                continue
            if nxt is Next.RECAPTURE:
                self.stats.recaptures += 1
                if self._lost():
                    self._enter_recover(State.GOTO)
                    return
                continue
            break
        missing = point.missing()
        unknown = max(0, getattr(self.sensors, "unknown_dropped", 0) - unknown0)
        self.writer.write_capture(target, point.frames, point.labels, missing_sensors=missing,
                                  attempt=point.attempt + 1, info=point.info(unknown))
        self.stats.add_capture(point, missing, unknown)
        self._label_errors.add(point.labels)
        if self.flightlog:
            self.flightlog.log_capture(self.clock.now(), target.point_id, point.amplitudes())
        self.remaining.pop(0)
        self.stats.points_done += 1
        leg_s, leg_m = self.tour.leg(target.point_id)
        self.stats.tour_cost_s += leg_s
        self.stats.tour_length_m += leg_m
        if self.progress:
            self.progress(len(self.targets) - len(self.remaining), len(self.targets))
        self._transition(State.NEXT, f"point {target.point_id} saved ({point.outcome()})")

    def _capture_once(self, point: PointCapture) -> CaptureResult:
        """One attempt: start the sensors, poll them between hold steps until they are done (or time out)."""
        self._capture_id += 1
        t0 = self.clock.now()
        self.sensors.start_capture(f"{point.point_id}-{self._capture_id}", point.expected, point.rate_hz)
        point.started()
        try:
            while self.clock.now() - t0 < point.timeout:
                if self.sensors.poll() and point.done_counts(self.clock.now() - t0):
                    break
                self._hold(point.track)
        except BaseException:  # landing comes next: stop the sensors' streams first (best effort)
            with contextlib.suppress(Exception):
                self.sensors.stop_capture()
            raise
        result = self.sensors.stop_capture()
        self.stats.capture_time_s += self.clock.now() - t0
        return result

    def _hold(self, track: PoseTrack) -> None:
        """One control step holding at the target during a capture, its pose added to the capture's track."""
        self.step(self._setpoint(self.target.xyz), dt=self.s.capture_dt,
                  vision=self.clock.now() - self.step.last_vision_t >= self.s.capture_vision_period_s)
        now, p = self.clock.now(), self.pose
        truth = self.truth(now)[:3] if self.truth else None
        track.add(now, (p.x, p.y, p.z), p.yaw_deg, p.valid, self._in_tolerance(), truth)

    def _event(self, text: str) -> None:
        log.warning("t=%.1fs %s", self.clock.now(), text)
        if self.flightlog:
            self.flightlog.log_event(self.clock.now(), text, level="WARN")

    def _enter_recover(self, back_to: State) -> None:
        self._resume_after_recover = back_to
        self.stats.recoveries += 1
        self._transition(State.RECOVER, f"markers lost (no fix for {self.pose.age:.1f} s)")

    def _recover(self) -> None:
        climb = int(round(20 * 0.3 / self.drone.profile.max_vertical_speed))
        while not self.pose.valid:
            waited = self.clock.now() - self._t_state
            if waited > self.s.recover_timeout_s:
                raise MissionAborted(f"markers lost for {waited:.0f} s: landing where we are")
            self.step(None, climb=0 if waited < self.s.lost_hover_s else climb)
        back = getattr(self, "_resume_after_recover", State.NEXT)
        if back == State.GOTO and self.target is not None:
            here = (self.pose.x, self.pose.y, self.pose.z)
            self.waypoints = self.tour.route(here, self.target.xyz)
        elif back == State.NEXT and not self.remaining:
            back = State.RETURN_LAND
        if back == State.NEXT and not self.tour.planned:
            self._plan()
        self._transition(back, f"markers back in view ({self.pose.n_markers} markers)")

    def _return_land(self) -> None:
        if self.drone.is_flying and self.pose is not None and self.pose.valid:
            pad = (*self.pad, max(self.pose.z, 0.6))
            for wp in self.tour.route((self.pose.x, self.pose.y, self.pose.z), pad):
                t0 = self.clock.now()
                while self.pose.valid and math.dist((self.pose.x, self.pose.y, self.pose.z), wp) > 0.15:
                    self.step(self._setpoint(wp))
                    if self.clock.now() - t0 > self.s.goto_timeout_s:
                        break
        if self.drone.is_flying:
            self.drone.send_rc(0, 0, 0, 0)
            self.drone.land()
            self.stats.landing = "landed"
        if self.remaining:
            if self.stats.battery_swaps >= self.s.max_battery_swaps or self.swap_battery is None:
                self._transition(State.DONE, f"landed with {len(self.remaining)} points left (no battery swap)")
            else:
                self._transition(State.BATTERY_SWAP, f"landed to swap the battery, {len(self.remaining)} points left")
        else:
            self._transition(State.DONE, "landed: mission complete")

    def _battery_swap(self) -> None:
        if self.stats.battery_swaps >= self.s.max_battery_swaps:
            raise MissionAborted(f"{self.stats.battery_swaps} battery swaps and still points left")
        self.writer.update(note_battery_swap=self.stats.battery_swaps + 1)
        t_swap = self.clock.now()
        self.swap_battery()
        self.stats.battery_swaps += 1
        st = self.drone.state()
        while st.time <= t_swap and self.clock.now() - t_swap < 5.0:  # wait for a state sample after the swap
            self.clock.sleep(self.s.dt)
            st = self.drone.state()
        if st.battery < self.s.min_takeoff_battery:
            raise MissionAborted(f"battery reads {st.battery} % after the swap (need {self.s.min_takeoff_battery} %)")
        self._transition(State.PREFLIGHT, f"battery swapped ({st.battery} %)")

    def summary(self) -> dict:
        """The segment's figures so far (`collector.mission.report.summary`)."""
        return summary(self.stats, self._label_errors, len(self.targets), len(self.remaining))


def _xyz(v: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{c:.2f}" for c in v) + ")"
