"""A simulated Tello behind the `Drone` port: the SDK's quirks, its sensors and camera, on a shared clock.

Model (all numbers in `SimTelloSettings` / `DroneProfile`, chosen to look like a Tello EDU):
- The physics is `collector.sim.airframe`: velocity tracks the rc command through a first-order lag
  (0.4 s horizontal, 0.3 s vertical) with acceleration limits (2.0 / 1.5 m/s^2), horizontal speed capped at
  the profile's max (1 m/s), vertical at 0.7 m/s, yaw rate the same way (0.2 s); tilt from the commanded
  acceleration; wind a slowly varying random acceleration (Ornstein-Uhlenbeck, 0.05 m/s^2, 3 s).
- ToF: the distance along the tilted body axis, 1 cm noise, printed as int cm, at least 10;
  6553 beyond 4 m or on a random dropout. `h`: height since take-off with a slow baro drift, in
  10 cm steps. Battery: 13 min of hover from 100 %, up to 30 % more at full speed.
- Commands arrive 60-90 ms after they are sent; state is sampled at 10 Hz and `state()` returns
  the last sample; the camera renders at 15 Hz and each image reaches `frame()` 0.1 s late.
- `takeoff` spins up for 1 s and climbs to 0.8 m; `land` descends at 0.4 m/s; 15 s without a
  command lands it (as a real Tello does); below 5 % battery it lands.
- Physics runs lazily: every call first steps the model (fixed 10 ms steps) up to `clock.now()`.
  A pose history (`true_pose(t)`, interpolated, `collector.sim.pose_history`) lets simulated sensors ask
  where the drone was; `pose_rows_after` hands its rows to the sensors' own process.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np

from collector.clock import Clock
from collector.drone.base import TELLO, TOF_OUT_OF_RANGE, CameraFrame, DroneError, DroneProfile, DroneState, clamp_rc
from collector.frames import room_vector_to_body, wrap_deg
from collector.grid import Grid
from collector.sim.airframe import FALLING, FLYING, LANDED, MOTORS_ON, Airframe
from collector.sim.pose_history import PoseHistory


@dataclass
class SimTelloSettings:
    pad: tuple[float, float] | None = None  # take-off pad (x, y) on the floor; None: the grid's origin
    pad_yaw_deg: float = 0.0  # yaw on the pad (clockwise from room +x)
    physics_dt: float = 0.01
    state_rate_hz: float = 10.0
    camera_rate_hz: float = 15.0
    video_latency_s: float = 0.1
    latency_jitter_s: float = 0.03  # added uniformly on top of `SimFaults.command_latency_s`
    horizontal_tau_s: float = 0.4
    vertical_tau_s: float = 0.3
    yaw_tau_s: float = 0.2
    max_horizontal_accel: float = 2.0
    max_vertical_accel: float = 1.5
    wind_accel_std: float = 0.05  # m/s^2 horizontal (a quarter of it vertical)
    wind_tau_s: float = 3.0
    tof_noise_cm: float = 1.0
    tof_max_m: float = 4.0
    baro_drift_cm_per_sqrt_s: float = 0.5
    height_step_cm: int = 10
    min_height: float = 0.2  # rc cannot push the drone lower than this (m)
    max_height: float | None = None  # None: 0.1 m under the room's ceiling
    spinup_s: float = 1.0
    takeoff_climb_speed: float = 0.5
    land_speed: float = 0.4
    standby_drain_per_s: float = 0.005  # % per second, motors off
    move_drain_gain: float = 0.3  # extra drain at full horizontal speed (fraction of hover drain)
    low_battery_land: float = 5.0
    history_s: float = 120.0  # how far back `true_pose` can look


@dataclass
class SimFaults:
    """Switches for fault-injection tests; flip them at any time."""

    tof_dropout_rate: float = 0.01  # chance that a state sample prints tof 6553
    battery_drain_factor: float = 1.0
    command_latency_s: float = 0.06
    stale_state: bool = False  # state stops updating (djitellopy's dead state thread)
    wind_scale: float = 1.0


class SimTello:
    """A simulated Tello that implements the `collector.ports.Drone` port on a shared clock."""

    def __init__(self, clock: Clock, grid: Grid, settings: SimTelloSettings | None = None, seed: int = 0,
                 profile: DroneProfile = TELLO, camera: Any = None, faults: SimFaults | None = None):
        self.clock, self.grid, self.profile = clock, grid, profile
        self.settings = s = settings or SimTelloSettings()
        self.faults = faults or SimFaults()
        self.seed = seed
        self._camera = camera  # anything with render(position, yaw_deg, pitch_deg, roll_deg); lazy default
        rng_wind, self._rng_sensor, self._rng_cmd = (np.random.default_rng(q)
                                                     for q in np.random.SeedSequence(seed).spawn(3))
        self._yaw0 = float(s.pad_yaw_deg)  # the Tello's yaw is relative to its power-on heading
        self._lock = threading.RLock()
        self._t = clock.now()
        pad = s.pad if s.pad is not None else grid.origin
        self._air = Airframe(s, profile, self.faults, grid.room, pad, rng_wind, self._t)
        self._body = self._air.body
        self._queue: deque[tuple[float, tuple]] = deque()
        self._last_apply = -math.inf
        self._connected = False
        self._baro_drift = 0.0
        self._state: DroneState | None = None
        self._next_state_t = self._t
        self._frame: CameraFrame | None = None
        self._history = PoseHistory(s.history_s, s.physics_dt)
        self._record()
        self._sample_state()

    # -- the Drone interface --------------------------------------------------------------------

    def connect(self) -> None:
        with self._lock:
            self._advance()
            self._connected = True
            self._air.heard_from_host(self._t)

    def disconnect(self) -> None:
        with self._lock:
            self._advance()
            self._connected = False

    def takeoff(self) -> None:
        with self._lock:
            self._require_connected("takeoff")
            self._advance()
            if self._air.mode != LANDED:
                raise DroneError(f"takeoff refused: the drone is {self._air.mode}")
            if self.battery < self.profile.min_takeoff_battery:
                need = self.profile.min_takeoff_battery
                raise DroneError(f"takeoff refused: battery {self.battery:.0f} % < {need} %")
            self._enqueue(("takeoff",))
        self._wait_for(lambda: self._air.mode == FLYING, {LANDED, FALLING}, 20.0, "takeoff")

    def land(self) -> None:
        with self._lock:
            self._require_connected("land")
            self._advance()
            if self._air.mode == LANDED:
                return
            self._enqueue(("land",))
        self._wait_for(lambda: self._air.mode == LANDED, set(), 30.0, "land")

    def emergency(self) -> None:
        with self._lock:
            self._advance()
            self._enqueue(("emergency",))

    def send_rc(self, lr: int, fb: int, ud: int, yaw: int) -> None:
        rc = (clamp_rc(lr, "lr"), clamp_rc(fb, "fb"), clamp_rc(ud, "ud"), clamp_rc(yaw, "yaw"))
        with self._lock:
            self._require_connected("rc")
            self._advance()
            self._enqueue(("rc", rc))

    def keepalive(self) -> None:
        with self._lock:
            self._advance()
            if self._connected:
                self._enqueue(("keepalive",))

    def state(self) -> DroneState:
        with self._lock:
            self._advance()
            assert self._state is not None
            return self._state

    def frame(self) -> CameraFrame | None:
        """The latest camera image that has reached the host (rendered at `camera_rate_hz`)."""
        with self._lock:
            self._advance()
            if not self._connected:
                return None
            period = 1.0 / self.settings.camera_rate_hz
            t_cap = math.floor((self._t - self.settings.video_latency_s) / period + 1e-9) * period
            if t_cap < self._history.first_t:
                return None
            if self._frame is not None and abs(self._frame.time - t_cap) < 1e-9:
                return self._frame
            from collector.frames import camera_position

            x, y, z, yaw, pitch, roll = self.true_pose_full(t_cap)
            body = (x, y, max(z, 0.02))  # on the pad the lens still sits above the floor
            position = camera_position(body, yaw, pitch, roll, self.profile.camera_offset)
            image = self._get_camera().render(position, yaw, pitch, roll)
            self._frame = CameraFrame(image, t_cap)
            return self._frame

    @property
    def is_flying(self) -> bool:
        with self._lock:
            self._advance()
            return self._air.mode in MOTORS_ON

    # -- simulator-only ------------------------------------------------------------------------

    @property
    def mode(self) -> str:
        with self._lock:
            self._advance()
            return self._air.mode

    @property
    def battery(self) -> float:
        """The true charge (%), unrounded; set it to test a low battery."""
        return self._air.battery

    @battery.setter
    def battery(self, pct: float) -> None:
        self._air.battery = pct

    def swap_battery(self) -> None:
        with self._lock:
            self._advance()
            if self._air.mode != LANDED:
                raise DroneError(f"battery swap needs the drone landed; it is {self._air.mode}")
            self.battery = 100.0

    def true_pose_now(self) -> tuple[float, float, float, float]:
        with self._lock:
            self._advance()
            b = self._body
            return b.x, b.y, b.z, wrap_deg(b.yaw)

    def true_pose(self, t: float) -> tuple[float, float, float, float]:
        """(x, y, z, yaw_deg) at clock time t, interpolated; t past the newest sample gives the newest."""
        return self.true_pose_full(t)[:4]

    def true_pose_full(self, t: float) -> tuple[float, float, float, float, float, float]:
        """(x, y, z, yaw, pitch, roll) at time t; raises ValueError before the kept history."""
        with self._lock:
            self._advance()
            x, y, z, yaw, pitch, roll = (float(v) for v in self._history.at(t))
            return x, y, z, wrap_deg(yaw), pitch, roll

    def pose_rows_after(self, t: float) -> np.ndarray:
        """The true-pose rows (t, x, y, z, yaw, pitch, roll; `collector.sim.pose_history`) newer than t, the
        physics advanced to now: a copy, for the simulated sensors' own process."""
        with self._lock:
            self._advance()
            return self._history.rows_after(t)

    def true_velocity_now(self) -> tuple[float, float, float]:
        with self._lock:
            self._advance()
            return self._body.vx, self._body.vy, self._body.vz

    # -- internals ------------------------------------------------------------------------------

    def _require_connected(self, what: str) -> None:
        if not self._connected:
            raise DroneError(f"{what}: not connected (call connect() first)")

    def _enqueue(self, cmd: tuple) -> None:
        latency = self.faults.command_latency_s + self._rng_cmd.uniform(0.0, self.settings.latency_jitter_s)
        t_apply = max(self.clock.now() + latency, self._last_apply)  # UDP from one socket keeps order
        self._last_apply = t_apply
        self._queue.append((t_apply, cmd))

    def _wait_for(self, done, failed: set[str], timeout_s: float, what: str) -> None:
        """Block (on the clock) until `done()`, like djitellopy's blocking takeoff/land."""
        t_end = self.clock.now() + timeout_s
        while True:
            with self._lock:
                self._advance()
                if done():
                    return
                if self._air.mode in failed and not self._queue:
                    raise DroneError(f"{what} failed: the drone is {self._air.mode} (battery {self.battery:.0f} %)")
            if self.clock.now() > t_end:
                raise DroneError(f"{what} timed out after {timeout_s:.0f} s (drone is {self._air.mode})")
            self.clock.sleep(0.05)

    def _apply(self, cmd: tuple) -> None:
        if cmd[0] == "takeoff" and self._air.mode == LANDED:
            self._baro_drift = 0.0  # the Tello's height counts from take-off
        self._air.apply(cmd, self._t)

    def _advance(self) -> None:
        dt = self.settings.physics_dt
        now = self.clock.now()
        while self._t + dt <= now + 1e-12:
            self._t += dt
            while self._queue and self._queue[0][0] <= self._t:
                self._apply(self._queue.popleft()[1])
            self._air.step(self._t, dt)
            self._record()
            if self._t >= self._next_state_t - 1e-9:
                self._sample_state()

    def _record(self) -> None:
        b = self._body
        self._history.record((self._t, b.x, b.y, b.z, b.yaw, b.pitch, b.roll))

    def _sample_state(self) -> None:
        s, b, rng = self.settings, self._body, self._rng_sensor
        self._next_state_t = self._t + 1.0 / s.state_rate_hz
        tilt = math.cos(math.radians(b.pitch)) * math.cos(math.radians(b.roll))
        distance = b.z / max(tilt, 0.1)
        dropout = rng.random() < self.faults.tof_dropout_rate
        tof = max(10, int(round(distance * 100 + rng.normal(0.0, s.tof_noise_cm))))
        if dropout or distance > s.tof_max_m:
            tof = TOF_OUT_OF_RANGE
        flying = self._air.mode in MOTORS_ON
        if flying:
            self._baro_drift += rng.normal(0.0, s.baro_drift_cm_per_sqrt_s * math.sqrt(1.0 / s.state_rate_hz))
        step = s.height_step_cm
        height = int(round((b.z * 100 + self._baro_drift) / step) * step) if flying else 0
        right, fwd = room_vector_to_body(b.vx, b.vy, b.yaw)
        if self.faults.stale_state and self._state is not None:
            return
        self._state = DroneState(
            time=self._t, battery=int(round(self.battery)), tof_cm=tof, height_cm=height,
            pitch=float(round(b.pitch)), roll=float(round(b.roll)), yaw=float(round(wrap_deg(b.yaw - self._yaw0))),
            vgx=float(round(fwd * 100)), vgy=float(round(right * 100)), vgz=float(round(b.vz * 100)), flying=flying,
        )

    def _get_camera(self) -> Any:
        if self._camera is None:
            from collector.sim.camera import FloorCamera  # lazy: the camera needs OpenCV and a floor

            self._camera = FloorCamera(self.grid.aruco, self.profile.camera, self.seed)
        return self._camera

