"""The collection state machine: fly every grid point, hold, capture CSI, save, go on.

States and the transitions between them are explicit (`State`), and every transition is logged
with its reason (terminal, Rerun text log, `meta.json` events). The mission sees hardware only
through the ports of `collector.ports` (drone, sensors, recorder, flight log, clock), so the simulator
and the real hardware run exactly this code. It owns its loop: during a capture it polls the sensors
between its own hold steps. Safety: every rc command passes the `SafetyGuard` (geofence, speed, altitude,
valid estimate); any unhandled error lands the drone (emergency only if landing itself fails for a reason
other than the user's interrupt); Ctrl-C lands and saves, and further Ctrl-C never break off the landing:
cutting the motors is a separate key (Ctrl-\\, `collector.interrupts`).
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from collector.clock import Clock
from collector.control import PositionController, RcCommand, within_tolerance
from collector.grid import Grid, Target
from collector.interrupts import EMERGENCY_KEY, EmergencyStopRequested, stop_hint
from collector.labels import PoseTrack, label_frames
from collector.planner import plan_tour, route_leg
from collector.ports import Drone, Estimator, FlightLogger, Recorder, Sensors
from collector.preflight import sensor_health
from collector.recording.capture import frame_problem
from collector.safety import SafetyGuard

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


class MissionAborted(RuntimeError):
    pass


@dataclass
class MissionSettings:
    dt: float = 0.1  # control period (s); the Tello's state comes at 10 Hz
    tol_xy: float = 0.05  # settle tolerance (m)
    tol_z: float = 0.05
    tol_yaw: float = 5.0  # deg
    hold_s: float = 1.0  # in tolerance this long before capturing
    settle_timeout_s: float = 20.0
    waypoint_radius: float = 0.15  # intermediate waypoints count as reached within this
    goto_timeout_s: float = 60.0
    yaw_setpoint: float = 0.0
    capture_vision_period_s: float = 0.3  # camera period while holding for a capture (labels interpolate)
    capture_dt: float = 0.2  # control period while holding for a capture: the drone barely moves
    max_out_of_tolerance: float = 0.2  # re-capture a point when more of its frames were out of tolerance
    max_recaptures: int = 2
    min_sensor_share: float = 0.8  # a sensor delivering fewer frames (of those asked for) is retried...
    missing_below_share: float = 0.2  # ...and, still under this share after the retries, recorded missing
    sensor_retries: int = 2
    capture_timeout_factor: float = 2.0  # capture timeout = factor * frames / rate + 2 s
    battery_reserve_pct: float = 15.0
    min_takeoff_battery: int = 25
    lost_hover_s: float = 1.0  # on losing the markers: hover this long, then climb to look wider
    recover_timeout_s: float = 20.0
    stale_state_s: float = 0.5  # state older than this: hover and count
    stale_abort_s: float = 5.0
    max_battery_swaps: int = 20
    early_done_hold_s: float = 0.5  # after an early (forged) DONE: hold this long past the last frame's due time


# Per sensor, summed over a point's capture attempts into meta.json (the client's SensorStats, then the frames
# the recorder could not store: a header value that does not fit its column, from a spoofed or broken line).
CLIENT_COUNTS = ("bad", "duplicates", "reordered", "lost", "start_resends", "out_of_range")


@dataclass
class MissionStats:
    points_done: int = 0
    frames: dict[int, int] = field(default_factory=dict)
    lost: dict[int, int] = field(default_factory=dict)
    recaptures: int = 0
    missing: list[tuple[int, int]] = field(default_factory=list)  # (point_id, sensor_id)
    battery_swaps: int = 0
    recoveries: int = 0
    flight_time_s: float = 0.0
    capture_time_s: float = 0.0
    tour_length_m: float = 0.0
    tour_cost_s: float = 0.0
    tour_lower_bound_s: float = 0.0
    guard_interventions: int = 0
    stale_states: int = 0
    frozen_frames: int = 0  # camera frames identical to the previous one (stalled video), ignored
    transitions: list[tuple[float, str, str, str]] = field(default_factory=list)
    wall_s: float = 0.0
    landing: str = "not flown"  # how the segment ended for the drone: "landed", "emergency stop: <why>", ...
    emergency_stops: list[str] = field(default_factory=list)  # why, each time drone.emergency() was called
    interrupts_while_landing: int = 0  # Ctrl-C that reached the landing (kept landing)
    short: list[tuple[int, int]] = field(default_factory=list)  # (point_id, sensor_id) under min_sensor_share
    early_done: int = 0  # captures whose sensors all said DONE before the last frame could be due
    client: dict[int, dict[str, int]] = field(default_factory=dict)  # sensor id -> summed capture counters
    unknown_dropped: int = 0  # datagrams from addresses that are no sensor's, during this segment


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
        profile = drone.profile
        self.controller = PositionController.for_profile(profile)
        self.guard = SafetyGuard.for_profile(grid.geofence, profile)
        self.stats = MissionStats()
        self.state = State.PREFLIGHT
        self.targets = grid.targets()
        self.pad: tuple[float, float] | None = None  # where it took off: it lands there to swap batteries
        self.pose = None
        self.remaining: list[Target] = []
        self.target: Target | None = None
        self.waypoints: list[tuple[float, float, float]] = []
        self._t_state = 0.0
        self._last_frame_t = -math.inf
        self._last_image: np.ndarray | None = None
        self._stale_since: float | None = None
        self._capture_id = 0
        self._resume_after_recover = State.NEXT
        self._last_vision_t = -math.inf
        self._battery_at_takeoff = (0.0, 100)
        self._planned = False
        self._legs: dict[int, tuple[float, float]] = {}  # point_id -> (planned seconds, metres) of its leg
        self._ways: dict[int, list[tuple[float, float, float]]] = {}  # point_id -> the tour's waypoints there
        self._label_err_xy: list[np.ndarray] = []
        self._label_err_z: list[np.ndarray] = []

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
        try:
            if self.flightlog:
                self.flightlog.log_setup(self.grid, self.targets, done, profile=self.drone.profile,
                                         start=self.truth(self.clock.now()) if self.truth else None)
            self.writer.set_status("running")
            while self.state not in (State.DONE, State.ABORT):
                handlers[self.state]()
            status = "complete" if not self.remaining else "interrupted"
            self.writer.set_status(status, stats=_json_safe(self.summary()))
        except EmergencyStopRequested as e:
            self._quietly(self._transition, State.ABORT, str(e))
            self._emergency(f"requested by the user ({EMERGENCY_KEY})")
            self._quietly(self.writer.set_status, "aborted", error=str(e), stats=_json_safe(self.summary()))
            raise
        except KeyboardInterrupt as e:
            self._quietly(self._transition, State.RETURN_LAND, f"{e or 'Ctrl-C'}: landing and saving")
            self._land_safely()
            self._quietly(self.writer.set_status, "interrupted", stats=_json_safe(self.summary()))
            raise
        except BaseException as e:
            self._quietly(self._transition, State.ABORT, f"unhandled error: {type(e).__name__}: {e}")
            self._land_safely()
            try:
                self.writer.set_status("aborted", error=f"{type(e).__name__}: {e}", stats=_json_safe(self.summary()))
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

    def _quietly(self, call: Callable, *args, **kwargs) -> None:
        """Bookkeeping on the way down (a log line, meta.json) must never stand between the drone and the
        floor: an interrupt or an error here is logged and skipped; the emergency key is obeyed at once."""
        try:
            call(*args, **kwargs)
        except EmergencyStopRequested:
            self._emergency(f"requested by the user ({EMERGENCY_KEY})")
        except BaseException:  # noqa: BLE001 - including KeyboardInterrupt: the landing comes first
            log.exception("while stopping: %s failed (skipped)", getattr(call, "__name__", call))

    def _land_safely(self) -> None:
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
                self._emergency(f"requested by the user ({EMERGENCY_KEY})")
                return
            except KeyboardInterrupt:
                self.stats.interrupts_while_landing += 1
                log.warning("interrupt while landing: %s", stop_hint())
            except Exception as e:  # noqa: BLE001 - the drone's own failure to land
                log.exception("landing failed: emergency stop")
                self._emergency(f"landing failed ({type(e).__name__}: {e})")
                return

    def _emergency(self, why: str) -> None:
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

    # -- one control step ------------------------------------------------------------------------

    def step(self, setpoint: tuple[float, float, float, float] | None, climb: int = 0, vision: bool = True,
             dt: float | None = None) -> None:
        """Observe, estimate, command (through the guard), log, then let one period pass.

        `vision=False` skips the camera this step (ToF still updates z): while holding for a capture
        the drone barely moves, and the detector is the most expensive thing in the loop."""
        dt, t = dt or self.s.dt, self.clock.now()
        st = self.drone.state()
        frame = self.drone.frame() if vision else None
        image = None
        if frame is not None and frame.time > self._last_frame_t:
            self._last_frame_t = frame.time
            # A stalled video stream can hand out the same picture as a new frame; a real camera never
            # repeats a frame pixel for pixel (sensor noise), so treat it as no image: a frozen fix would
            # overrule the ToF height and fly the drone into the ceiling or the floor.
            if self._last_image is not None and np.array_equal(frame.image, self._last_image):
                self.stats.frozen_frames += 1
            else:
                image = self._last_image = frame.image
                self._last_vision_t = t
        stale = st.age(t) > self.s.stale_state_s
        if stale:
            self.stats.stale_states += 1
            self._stale_since = t if self._stale_since is None else self._stale_since
            if t - self._stale_since > self.s.stale_abort_s:
                raise MissionAborted(f"drone state stale for {t - self._stale_since:.1f} s")
            self.pose = self.estimator.update(t, image, None)
        else:
            self._stale_since = None
            self.pose = self.estimator.update(t, image, st.tof_cm, st.pitch, st.roll)
        if stale:  # the drone's own state is old: the link may be gone, command nothing but a hover
            rc = RcCommand.hover()
            guarded = rc
        elif climb:  # x, y unknown: a vertical-only command, checked against the ToF height
            rc = RcCommand(0, 0, climb, 0)
            guarded = self.guard.check_climb(climb, self.estimator.tof_z(st.tof_cm, st.pitch, st.roll), dt)
        else:
            rc = RcCommand.hover() if setpoint is None else self.controller.update(setpoint, self.pose, dt)
            guarded = self.guard.check(rc, self.pose, dt)
        if guarded != rc:
            self.stats.guard_interventions += 1
        self.drone.send_rc(guarded.lr, guarded.fb, guarded.ud, guarded.yaw)
        self.drone.keepalive()
        if st.flying:
            self.stats.flight_time_s += dt
        self._log_step(t, st, image, setpoint, guarded)
        self.clock.sleep(dt)

    def _log_step(self, t, st, image, setpoint, rc) -> None:
        fl = self.flightlog
        if not fl:
            return
        p, nan3 = self.pose, (math.nan,) * 3
        err = self.controller.errors if setpoint is not None else {}
        terms = {k: self.controller.pids[k].components for k in ("x", "y")} if setpoint is not None else {}
        fl.log_step(t, estimate=(p.x, p.y, p.z, p.yaw_deg) if p.valid else None,
                    truth=self.truth(t) if self.truth else None, setpoint=setpoint, image=image,
                    attitude=(st.pitch, st.roll),
                    series={"height": [st.tof_cm / 100 if st.tof_valid else math.nan, st.height_cm / 100],
                            "pid_error": [err.get(k, math.nan) for k in ("x", "y", "z")],
                            "pid_terms": [*terms.get("x", nan3), *terms.get("y", nan3)],
                            "rc": [rc.lr, rc.fb, rc.ud, rc.yaw], "battery": [st.battery]})

    def _setpoint(self, xyz) -> tuple[float, float, float, float]:
        return (xyz[0], xyz[1], xyz[2], self.s.yaw_setpoint)

    def _route(self, a, b) -> list:
        return list(route_leg(a, b, self.grid.keep_out, self.drone.profile, bounds=self.grid.geofence))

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
        self._battery_at_takeoff = (self.clock.now(), self.drone.state().battery)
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
        start = (self.pose.x, self.pose.y, self.pose.z)
        tour = plan_tour(self.remaining, start, self.drone.profile, keep_out=self.grid.keep_out, seed=self.seed,
                         bounds=self.grid.geofence)
        self.remaining = list(tour.order)
        # A replan (after a battery swap or a resume) covers only what is left: count each leg when it is
        # flown, and hold it against the bound of the first plan of this segment (the whole problem).
        self._legs = {leg.target.point_id: (leg.time_s, leg.length_m) for leg in tour.legs}
        self._ways = {leg.target.point_id: list(leg.waypoints) for leg in tour.legs}
        if not self._planned:
            self.stats.tour_lower_bound_s = tour.lower_bound_s
        self._planned = True
        head, *detail = tour.report().splitlines()
        log.info("%s", head)
        for line in detail:  # how it was planned, seed by seed: collect.log only
            log.debug("%s", line)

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
        # The tour routed every leg already (from the previous point, where the drone now holds).
        way = self._ways.pop(nxt.point_id, None)
        self.waypoints = list(way) if way else self._route((self.pose.x, self.pose.y, self.pose.z), nxt.xyz)
        if self.flightlog:
            self.flightlog.log_targets(self.clock.now(), self.targets, self.writer.done_points(), nxt.point_id)
        self._transition(State.GOTO, f"point {nxt.point_id} at {_xyz(nxt.xyz)}, {len(self.remaining)} to go")

    def _battery_fits(self, target: Target) -> bool:
        """Enough charge to fly there, settle, capture, fly back to the pad and land, above the reserve?

        The drain rate is the larger of the profile's (hover endurance) and the one measured since
        take-off, so an old battery or a cold room shortens the legs by itself."""
        p = self.drone.profile
        here = np.array([self.pose.x, self.pose.y, self.pose.z])
        there = np.array(target.xyz)
        pad = np.array([*self.pad, target.z])
        fly_s = (np.linalg.norm(there - here) + np.linalg.norm(pad - there)) / (0.6 * p.max_horizontal_speed)
        capture_s = self.grid.capture.frames / self.grid.capture.rate_hz + 2 * self.s.hold_s
        need_s = fly_s + capture_s + target.z / (0.5 * p.max_vertical_speed) + 5.0
        battery, now = self.drone.state().battery, self.clock.now()
        rate = 100.0 / p.hover_endurance_s
        t0, b0 = self._battery_at_takeoff
        if now - t0 > 5.0 and b0 > battery:
            rate = max(rate, (b0 - battery) / (now - t0))
        return battery - need_s * rate >= self.s.battery_reserve_pct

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
        """Capture all sensors while holding; retry short sensors, re-capture if too many frames were off."""
        target, cap, expected = self.target, self.grid.capture, self.grid.capture.frames
        sensor_ids = list(self.sensors.ids)
        attempt = retries = 0
        best: dict[int, list] = {}
        track = PoseTrack()
        timeout = self.s.capture_timeout_factor * expected / cap.rate_hz + 2.0
        # No sensor can have sent every frame before the last one is due: a DONE from all of them earlier
        # is forged or stray (a datagram from a sensor's own address), and must not cut the capture short.
        earliest = 0.9 * (expected - 1) / cap.rate_hz  # (10 %: a sensor's clock may run a little fast)
        counts: dict[int, dict[str, int]] = {}
        early = 0
        unknown0 = getattr(self.sensors, "unknown_dropped", 0)

        while True:
            self._capture_id += 1
            t0 = self.clock.now()
            self.sensors.start_capture(f"{target.point_id}-{self._capture_id}", expected, cap.rate_hz)
            try:
                noted = False
                while self.clock.now() - t0 < timeout:
                    if self.sensors.poll():
                        if self.clock.now() - t0 >= earliest + (self.s.early_done_hold_s if noted else 0.0):
                            break
                        if not noted:
                            noted, early = True, early + 1
                            self._event(f"point {target.point_id}: every sensor said DONE "
                                        f"{self.clock.now() - t0:.1f} s into a {earliest:.1f} s capture; "
                                        "ignored, holding on")
                    self._hold(target, track)
            except BaseException:  # landing comes next: stop the sensors' streams first (best effort)
                with contextlib.suppress(Exception):
                    self.sensors.stop_capture()
                raise
            result = self.sensors.stop_capture()
            self.stats.capture_time_s += self.clock.now() - t0
            for sid, frames in result.frames.items():
                good = [f for f in frames if frame_problem(f) is None]
                c = counts.setdefault(sid, dict.fromkeys(CLIENT_COUNTS, 0))
                c["out_of_range"] += len(frames) - len(good)
                for k in CLIENT_COUNTS[:-1]:
                    c[k] += getattr(result.stats.get(sid), k, 0) or 0
                if len(good) > len(best.get(sid, [])):
                    best[sid] = good  # keep each sensor's best attempt
                self.stats.lost[sid] = self.stats.lost.get(sid, 0) + (getattr(result.stats.get(sid), "lost", 0) or 0)
            short = [sid for sid in sensor_ids if len(best.get(sid, [])) < self.s.min_sensor_share * expected]
            if short and retries < self.s.sensor_retries:
                retries += 1
                self._event(f"point {target.point_id}: sensors {short} delivered too few frames; retry {retries}")
                continue
            frames = [f for sid in sorted(best) for f in best[sid]]
            labels = label_frames(np.array([f.host_time for f in frames]), track)
            out_share = 1.0 - float(np.mean(labels["in_tolerance"])) if frames else 1.0
            if out_share > self.s.max_out_of_tolerance and attempt < self.s.max_recaptures:
                attempt += 1
                self.stats.recaptures += 1
                self._event(f"point {target.point_id}: {out_share:.0%} of frames out of tolerance; re-capture")
                best, retries = {}, 0
                track = PoseTrack()
                if self._lost():
                    self._enter_recover(State.GOTO)
                    return
                continue
            break
        missing = [sid for sid in sensor_ids if len(best.get(sid, [])) < self.s.missing_below_share * expected]
        unknown = max(0, getattr(self.sensors, "unknown_dropped", 0) - unknown0)
        info = {"expected_frames": expected, "frames": {str(sid): len(best.get(sid, [])) for sid in sensor_ids},
                "short_sensors": short, "early_done": early, "unknown_dropped": unknown,
                "sensors": {str(sid): counts.get(sid, dict.fromkeys(CLIENT_COUNTS, 0)) for sid in sensor_ids}}
        self.writer.write_capture(target, frames, labels, missing_sensors=missing, attempt=attempt + 1, info=info)
        for sid in sensor_ids:
            self.stats.frames[sid] = self.stats.frames.get(sid, 0) + len(best.get(sid, []))
            total = self.stats.client.setdefault(sid, dict.fromkeys(CLIENT_COUNTS, 0))
            for k, v in counts.get(sid, {}).items():
                total[k] += v
        self.stats.missing += [(target.point_id, sid) for sid in missing]
        self.stats.short += [(target.point_id, sid) for sid in short]
        self.stats.early_done += early
        self.stats.unknown_dropped += unknown
        self._record_label_error(labels)
        if self.flightlog:
            self.flightlog.log_capture(self.clock.now(), target.point_id,
                                       {sid: np.abs(np.array([f.csi for f in fr])) for sid, fr in best.items() if fr})
        self.remaining.pop(0)
        self.stats.points_done += 1
        leg_s, leg_m = self._legs.get(target.point_id, (0.0, 0.0))
        self.stats.tour_cost_s += leg_s
        self.stats.tour_length_m += leg_m
        if self.progress:
            self.progress(len(self.targets) - len(self.remaining), len(self.targets))
        note = f"; sensors {missing} recorded missing" if missing else f"; sensors {short} short" if short else ""
        got = ", ".join(f"{sid}: {len(best.get(sid, []))}" for sid in sensor_ids)
        self._transition(State.NEXT, f"point {target.point_id} saved (frames per sensor, of {expected}: {got}{note})")

    def _hold(self, target: Target, track: PoseTrack) -> None:
        """One control step holding at `target` during a capture, its pose added to the capture's track."""
        self.step(self._setpoint(target.xyz), dt=self.s.capture_dt,
                  vision=self.clock.now() - self._last_vision_t >= self.s.capture_vision_period_s)
        now, p = self.clock.now(), self.pose
        truth = self.truth(now)[:3] if self.truth else None
        track.add(now, (p.x, p.y, p.z), p.yaw_deg, p.valid, self._in_tolerance(), truth)

    def _record_label_error(self, labels: dict) -> None:
        ok = labels["pose_valid"] & np.isfinite(labels["true_x"])
        if ok.any():
            self._label_err_xy.append(np.hypot(labels["pose_x"][ok] - labels["true_x"][ok],
                                               labels["pose_y"][ok] - labels["true_y"][ok]))
            self._label_err_z.append(np.abs(labels["pose_z"][ok] - labels["true_z"][ok]))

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
            self.waypoints = list(self._route(here, self.target.xyz))
        elif back == State.NEXT and not self.remaining:
            back = State.RETURN_LAND
        if back == State.NEXT and not self._planned:
            self._plan()
        self._transition(back, f"markers back in view ({self.pose.n_markers} markers)")

    def _return_land(self) -> None:
        if self.drone.is_flying and self.pose is not None and self.pose.valid:
            pad = (*self.pad, max(self.pose.z, 0.6))
            for wp in self._route((self.pose.x, self.pose.y, self.pose.z), pad):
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

    # -- reporting -------------------------------------------------------------------------------

    def summary(self) -> dict:
        s = self.stats
        exy = np.concatenate(self._label_err_xy) if self._label_err_xy else np.zeros(0)
        ez = np.concatenate(self._label_err_z) if self._label_err_z else np.zeros(0)

        def q(e: np.ndarray, p: float) -> float:
            return float(np.percentile(e, p)) if e.size else float("nan")  # nan: no truth (real drone)

        return {
            "points_done": s.points_done, "points_total": len(self.targets), "points_left": len(self.remaining),
            "frames_per_sensor": {str(k): v for k, v in sorted(s.frames.items())},
            "lost_per_sensor": {str(k): v for k, v in sorted(s.lost.items())},
            "recaptures": s.recaptures, "missing_sensor_points": len(s.missing), "battery_swaps": s.battery_swaps,
            "recoveries": s.recoveries, "flight_time_s": round(s.flight_time_s, 1),
            "capture_time_s": round(s.capture_time_s, 1), "tour_length_m": round(s.tour_length_m, 1),
            "tour_cost_s": round(s.tour_cost_s, 1), "tour_lower_bound_s": round(s.tour_lower_bound_s, 1),
            "guard_interventions": s.guard_interventions, "stale_states": s.stale_states,
            "frozen_frames": s.frozen_frames, "short_sensor_points": len(s.short), "early_done": s.early_done,
            "unknown_dropped": s.unknown_dropped,
            "client_per_sensor": {str(k): v for k, v in sorted(s.client.items())},
            "landing": s.landing, "emergency_stops": list(s.emergency_stops),
            "interrupts_while_landing": s.interrupts_while_landing,
            "label_error_xy_median_m": q(exy, 50), "label_error_xy_p95_m": q(exy, 95),
            "label_error_z_median_m": q(ez, 50), "label_error_z_p95_m": q(ez, 95),
        }


def _xyz(v: tuple[float, ...]) -> str:
    return "(" + ", ".join(f"{c:.2f}" for c in v) + ")"


def _json_safe(summary: dict) -> dict:
    """meta.json is strict JSON: a segment without a labelled capture (a real flight has no truth, a resumed
    complete run captures nothing) has NaN label errors, which must be written as null, not fail the write."""
    return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in summary.items()}
