"""The simulated Tello's body: flight modes, velocity tracking the rc command, wind, tilt, walls, battery.

Velocity tracks the rc command (percent of the profile's max speed, body frame) through a first-order lag
with acceleration limits and the profile's speed caps; yaw rate tracks the rc yaw the same way. The drone
tilts with the acceleration it commands (pitch = -atan(a_fwd / g), roll = atan(a_right / g)). Wind is a slowly
varying random acceleration (Ornstein-Uhlenbeck). 15 s without a command lands it (as a real Tello does);
below `low_battery_land` % it lands; an emergency stop drops it. Numbers in `SimTelloSettings`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from collector.drone.base import AUTO_LAND_S, DroneProfile
from collector.grid import Room

if TYPE_CHECKING:
    from collector.sim.drone import SimFaults, SimTelloSettings

G = 9.81
LANDED, SPINUP, TAKEOFF, FLYING, LANDING, FALLING = "landed", "spinup", "takeoff", "flying", "landing", "falling"
MOTORS_ON = (SPINUP, TAKEOFF, FLYING, LANDING)


@dataclass
class Body:
    x: float
    y: float
    z: float = 0.0
    yaw: float = 0.0  # deg, clockwise from room +x (vision's convention), unwrapped
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    yaw_rate: float = 0.0  # deg/s, clockwise
    pitch: float = 0.0
    roll: float = 0.0
    wind: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])


class Airframe:
    """The physics, stepped at `physics_dt` by the simulated drone; commands reach it through `apply`."""

    def __init__(self, settings: SimTelloSettings, profile: DroneProfile, faults: SimFaults, room: Room,
                 pad: tuple[float, float], rng_wind: np.random.Generator, t: float):
        self.settings, self.profile, self.faults, self.room = settings, profile, faults, room
        self.body = Body(float(pad[0]), float(pad[1]), yaw=float(settings.pad_yaw_deg))
        self.max_height = settings.max_height if settings.max_height is not None else room.ceiling - 0.1
        self.mode = LANDED
        self.battery = 100.0
        self._mode_until = 0.0
        self._rc = (0, 0, 0, 0)
        self._last_cmd_t = t
        self._rng_wind = rng_wind
        self._noise: list[list[float]] = []
        self._noise_i = 0
        self._wind_key: tuple[float, float] | None = None
        self._wind_k = (1.0, 0.0)

    def heard_from_host(self, t: float) -> None:
        """Anything from the host (a command, a keepalive, connecting) resets the auto-land timer."""
        self._last_cmd_t = t

    def apply(self, cmd: tuple, t: float) -> None:
        kind = cmd[0]
        self._last_cmd_t = t
        if kind == "rc":
            self._rc = cmd[1]
        elif kind == "takeoff" and self.mode == LANDED:
            self.mode, self._mode_until, self._rc = SPINUP, t + self.settings.spinup_s, (0, 0, 0, 0)
        elif kind == "land" and self.mode in (SPINUP, TAKEOFF, FLYING):
            self.mode = LANDING
        elif kind == "emergency" and self.mode in MOTORS_ON:
            self.mode = FALLING if self.body.z > 0 else LANDED

    def step(self, t: float, dt: float) -> None:
        """Move the body over `dt`, ending at time t."""
        s, p, b = self.settings, self.profile, self.body
        wind = self._wind(dt)  # drawn every step so the wind does not depend on the flight
        self._drain(dt)
        if self.mode == LANDED:
            b.vx = b.vy = b.vz = b.yaw_rate = b.pitch = b.roll = 0.0
            return
        if self.mode == FALLING:
            b.vx = b.vy = b.yaw_rate = 0.0
            b.vz -= G * dt
            b.z += b.vz * dt
            if b.z <= 0.0:
                b.z, b.vz, self.mode = 0.0, 0.0, LANDED
            return
        if t - self._last_cmd_t > AUTO_LAND_S and self.mode == FLYING:
            self.mode = LANDING
        if self.battery <= s.low_battery_land and self.mode in (TAKEOFF, FLYING):
            self.mode = LANDING
        if self.mode == SPINUP:
            if t >= self._mode_until:
                self.mode = TAKEOFF
            return

        cvx = cvy = cvz = 0.0
        yaw_cmd = 0.0
        # collector.frames' body_vector_to_room / room_vector_to_body inlined, one cos and sin for both: the same
        # arithmetic, at 100 Hz over a whole mission
        h = math.radians(b.yaw)
        c, sn = math.cos(h), math.sin(h)
        if self.mode == FLYING:
            lr, fb, ud, yaw = self._rc
            vf, vr = fb / 100 * p.max_horizontal_speed, lr / 100 * p.max_horizontal_speed
            cvx, cvy = vf * c - vr * sn, -vf * sn - vr * c
            cvz = ud / 100 * p.max_vertical_speed
            yaw_cmd = yaw / 100 * p.max_yaw_rate
        elif self.mode == TAKEOFF:
            cvz = max(-s.takeoff_climb_speed, min(s.takeoff_climb_speed, 2.0 * (p.takeoff_height - b.z)))
            if abs(p.takeoff_height - b.z) < 0.02 and abs(b.vz) < 0.05:
                self.mode = FLYING
        elif self.mode == LANDING:
            cvz = -s.land_speed

        ax, ay = (cvx - b.vx) / s.horizontal_tau_s, (cvy - b.vy) / s.horizontal_tau_s
        an = math.hypot(ax, ay)
        if an > s.max_horizontal_accel:
            ax, ay = ax * s.max_horizontal_accel / an, ay * s.max_horizontal_accel / an
        az = max(-s.max_vertical_accel, min(s.max_vertical_accel, (cvz - b.vz) / s.vertical_tau_s))
        # The tilt shows the acceleration the drone itself produces, not the wind's.
        a_right, a_fwd = -ax * sn - ay * c, ax * c - ay * sn
        b.pitch = -math.degrees(math.atan2(a_fwd, G))
        b.roll = math.degrees(math.atan2(a_right, G))
        b.vx += (ax + wind[0]) * dt
        b.vy += (ay + wind[1]) * dt
        b.vz += (az + wind[2]) * dt
        vn = math.hypot(b.vx, b.vy)
        if vn > p.max_horizontal_speed:
            b.vx, b.vy = b.vx * p.max_horizontal_speed / vn, b.vy * p.max_horizontal_speed / vn
        b.vz = max(-p.max_vertical_speed, min(p.max_vertical_speed, b.vz))
        b.yaw_rate += (yaw_cmd - b.yaw_rate) / s.yaw_tau_s * dt
        b.yaw += b.yaw_rate * dt
        b.x += b.vx * dt
        b.y += b.vy * dt
        b.z += b.vz * dt
        self._limit_position()

    def _wind(self, dt: float) -> list[float]:
        s, w = self.settings, self.body.wind
        if self._noise_i >= len(self._noise):
            self._noise, self._noise_i = self._rng_wind.standard_normal((1024, 3)).tolist(), 0
        n = self._noise[self._noise_i]
        self._noise_i += 1
        key = (dt, s.wind_tau_s)
        if self._wind_key != key:  # the same two numbers every step
            k = math.exp(-dt / s.wind_tau_s)
            self._wind_key, self._wind_k = key, (k, math.sqrt(1.0 - k * k))
        k, spread = self._wind_k
        std = s.wind_accel_std
        w[0] = k * w[0] + spread * std * n[0]
        w[1] = k * w[1] + spread * std * n[1]
        w[2] = k * w[2] + spread * (std / 4) * n[2]
        f = self.faults.wind_scale
        return [f * w[0], f * w[1], f * w[2]]

    def _limit_position(self) -> None:
        b, room = self.body, self.room
        if self.mode == FLYING and b.z < self.settings.min_height:
            b.z, b.vz = self.settings.min_height, max(b.vz, 0.0)
        if b.z > self.max_height:
            b.z, b.vz = self.max_height, min(b.vz, 0.0)
        if b.z <= 0.0:
            b.z = 0.0
            if self.mode == LANDING:
                self.mode = LANDED
        lx, ly = room.size[0], room.size[1]  # a wall stops it
        if not 0.05 <= b.x <= lx - 0.05:
            b.x, b.vx = min(max(b.x, 0.05), lx - 0.05), 0.0
        if not 0.05 <= b.y <= ly - 0.05:
            b.y, b.vy = min(max(b.y, 0.05), ly - 0.05), 0.0

    def _drain(self, dt: float) -> None:
        s, p, b = self.settings, self.profile, self.body
        if self.mode in MOTORS_ON:
            moving = math.hypot(b.vx, b.vy) / p.max_horizontal_speed
            climbing = max(b.vz, 0.0) / p.max_vertical_speed
            rate = 100.0 / p.hover_endurance_s * (1.0 + s.move_drain_gain * moving + 0.2 * climbing)
        else:
            rate = s.standby_drain_per_s
        self.battery = max(0.0, self.battery - rate * self.faults.battery_drain_factor * dt)
