"""Position controller: room-frame setpoints -> Tello rc commands, one simple-pid PID per axis.

Frames and angles are those of `collector.frames`: a room-frame velocity u becomes rc fb = u.f and
lr = u.r with f, r the body's forward and right axes in the room (lr + right, fb + forward, ud + up,
yaw + clockwise), which is `room_vector_to_body`.

The x and y PIDs run in the room frame (so the integral keeps fighting a steady wind from the
same side while the drone turns), then the horizontal command is limited *as a vector*, which
keeps legs straight (the planner's cost model relies on that). PIDs are created with
`sample_time=None` and given the clock's dt: with a sample time set, simple-pid would return a
cached output for calls closer together than that, even with an explicit dt. Anti-windup: simple-pid
clamps the integral to the output limits, every integral is cleared when the setpoint jumps, and an
axis integrates only within `integral_zone` of its setpoint (so the approach does not wind it up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from simple_pid import PID

from collector.frames import room_vector_to_body, wrap_deg

PoseLike = Any  # anything with x, y, z and yaw_deg (or yaw) attributes, or a 4-sequence (x, y, z, yaw_deg)
Setpoint = tuple[float, float, float, float]  # x, y, z (m), yaw (deg)


def pose_tuple(pose: PoseLike) -> tuple[float, float, float, float]:
    """(x, y, z, yaw_deg) of a pose object (e.g. `collector.vision.Pose`) or a 4-sequence."""
    if hasattr(pose, "x"):
        yaw = pose.yaw_deg if hasattr(pose, "yaw_deg") else pose.yaw
        return float(pose.x), float(pose.y), float(pose.z), float(yaw)
    x, y, z, yaw = pose
    return float(x), float(y), float(z), float(yaw)


@dataclass(frozen=True)
class RcCommand:
    """One Tello rc command; the controller and the guard always give plain ints in -100..100."""

    lr: int
    fb: int
    ud: int
    yaw: int

    @classmethod
    def hover(cls) -> RcCommand:
        return cls(0, 0, 0, 0)

    def as_tuple(self) -> tuple[int, int, int, int]:
        return (self.lr, self.fb, self.ud, self.yaw)


@dataclass(frozen=True)
class ControlGains:
    """(Kp, Ki, Kd) per axis in rc units: per metre (x, y share one set, z) and per degree (yaw)."""

    xy: tuple[float, float, float] = (80.0, 8.0, 30.0)
    z: tuple[float, float, float] = (120.0, 15.0, 10.0)
    yaw: tuple[float, float, float] = (1.2, 0.05, 0.0)

    @classmethod
    def for_profile(cls, profile: Any, xy_per_s: float = 1.5, z_per_s: float = 1.2,
                    yaw_per_s: float = 1.0) -> ControlGains:
        """Gains from closed-loop bandwidths (1/s) and the drone's speed at rc 100 (a `DroneProfile`).

        Kp = bandwidth * 100 / max speed: an error of e metres asks for about bandwidth * e m/s.
        xy: Ki = 0.4 Kp, Kd = 0.3 Kp, tuned in the full simulated mission (wind, 10 Hz state, command
        latency, camera at 15 Hz): it holds 5 cm through a 10 s capture where 0.8 / 0.1 / 0.375 drifted
        out and forced re-captures. z and yaw keep the proportions tuned on the lagged plant.
        """
        kxy = xy_per_s * 100.0 / profile.max_horizontal_speed
        kz = z_per_s * 100.0 / profile.max_vertical_speed
        kyaw = yaw_per_s * 100.0 / profile.max_yaw_rate
        return cls((kxy, kxy * 0.4, kxy * 0.3), (kz, kz * 0.125, kz / 12.0), (kyaw, kyaw * 0.04, 0.0))


@dataclass(frozen=True)
class ControlLimits:
    xy_rc: int = 40  # |(lr, fb)| as a vector
    z_rc: int = 50
    yaw_rc: int = 50
    reset_distance_m: float = 0.3  # a setpoint jump larger than this clears the integrals
    reset_yaw_deg: float = 30.0
    integral_zone_m: float = 0.25  # integrate only this close to the setpoint (no windup on the way there)
    integral_zone_deg: float = 15.0

    def __post_init__(self) -> None:
        for name in ("xy_rc", "z_rc", "yaw_rc"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 0 < v <= 100):
                raise ValueError(f"ControlLimits.{name} must be an int in 1..100, got {v!r}")


class PositionController:
    """Holds a setpoint (x, y, z, yaw) from pose estimates; `update` once per control period."""

    def __init__(self, gains: ControlGains | None = None, limits: ControlLimits | None = None):
        self.gains, self.limits = gains or ControlGains(), limits or ControlLimits()
        lim = self.limits

        def pid(k: tuple[float, float, float], out: float, **kw: Any) -> PID:
            # time_fn is never used for timing (dt is always given); a constant keeps it deterministic.
            return PID(*k, sample_time=None, output_limits=(-out, out), time_fn=lambda: 0.0, **kw)

        self.pids = {"x": pid(self.gains.xy, lim.xy_rc), "y": pid(self.gains.xy, lim.xy_rc),
                     "z": pid(self.gains.z, lim.z_rc), "yaw": pid(self.gains.yaw, lim.yaw_rc, error_map=wrap_deg)}
        self._last_setpoint: Setpoint | None = None
        self._yaw_last: float | None = None
        self._yaw_cont = 0.0  # unwrapped yaw: simple-pid's derivative uses raw input differences
        self.errors: dict[str, float] = {}

    @classmethod
    def for_profile(cls, profile: Any, limits: ControlLimits | None = None) -> PositionController:
        return cls(ControlGains.for_profile(profile), limits)

    def reset(self) -> None:
        for p in self.pids.values():
            p.reset()
        self._last_setpoint, self._yaw_last = None, None

    def update(self, setpoint: Setpoint, pose: PoseLike, dt: float) -> RcCommand:
        if not (isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0):
            raise ValueError(f"PositionController.update: dt must be a finite number > 0, got {dt!r}")
        sx, sy, sz, syaw = (float(v) for v in setpoint)
        x, y, z, yaw = pose_tuple(pose)
        if not all(math.isfinite(v) for v in (sx, sy, sz, syaw, x, y, z, yaw)):
            raise ValueError(f"PositionController.update: non-finite setpoint {setpoint!r} or pose {(x, y, z, yaw)}")
        last = self._last_setpoint
        if last is not None and (math.dist(last[:3], (sx, sy, sz)) > self.limits.reset_distance_m
                                 or abs(wrap_deg(syaw - last[3])) > self.limits.reset_yaw_deg):
            for p in self.pids.values():
                p.reset()  # a new target: old integral would only push the wrong way
        self._last_setpoint = (sx, sy, sz, syaw)
        if self._yaw_last is None:
            self._yaw_cont = yaw
        else:
            self._yaw_cont += wrap_deg(yaw - self._yaw_last)
        self._yaw_last = yaw

        px, py, pz, pyaw = (self.pids[k] for k in ("x", "y", "z", "yaw"))
        g, lim = self.gains, self.limits
        px.Ki = g.xy[1] if abs(sx - x) <= lim.integral_zone_m else 0.0
        py.Ki = g.xy[1] if abs(sy - y) <= lim.integral_zone_m else 0.0
        pz.Ki = g.z[1] if abs(sz - z) <= lim.integral_zone_m else 0.0
        pyaw.Ki = g.yaw[1] if abs(wrap_deg(syaw - yaw)) <= lim.integral_zone_deg else 0.0
        px.setpoint, py.setpoint, pz.setpoint, pyaw.setpoint = sx, sy, sz, syaw
        ux, uy, uz, uyaw = px(x, dt=dt), py(y, dt=dt), pz(z, dt=dt), pyaw(self._yaw_cont, dt=dt)
        norm = math.hypot(ux, uy)
        if norm > self.limits.xy_rc:
            ux, uy = ux * self.limits.xy_rc / norm, uy * self.limits.xy_rc / norm
        lr, fb = room_vector_to_body(ux, uy, yaw)
        # Round, then shrink toward zero if rounding pushed the vector past its limit.
        ilr, ifb = int(round(lr)), int(round(fb))
        while math.hypot(ilr, ifb) > self.limits.xy_rc:
            ilr, ifb = ilr - (ilr > 0) + (ilr < 0), ifb - (ifb > 0) + (ifb < 0)
        self.errors = {"x": sx - x, "y": sy - y, "z": sz - z, "yaw": wrap_deg(syaw - yaw)}
        return RcCommand(ilr, ifb, int(round(uz)), int(round(uyaw)))


def within_tolerance(pose: PoseLike, setpoint: Setpoint, tol_xy: float, tol_z: float, tol_yaw: float) -> bool:
    """Horizontal distance <= tol_xy, |dz| <= tol_z and |yaw error| <= tol_yaw (degrees, wrapped)."""
    x, y, z, yaw = pose_tuple(pose)
    sx, sy, sz, syaw = (float(v) for v in setpoint)
    return math.hypot(sx - x, sy - y) <= tol_xy and abs(sz - z) <= tol_z and abs(wrap_deg(syaw - yaw)) <= tol_yaw
