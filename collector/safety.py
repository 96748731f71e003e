"""Safety guard: the last check on EVERY rc command, below the planner and the controller.

"Never command what was not checked": a command goes out only if the pose estimate it was built
on is valid, fresh, finite and physically plausible (no teleport since the last accepted one);
otherwise the drone hovers (all zeros). A checked command is then

- clipped to the speed limits (horizontal as a vector, so the direction is kept; vertical; yaw),
- fenced: per room axis, the velocity that would carry the drone past the geofence (or above the
  altitude limit) within `horizon_s` is cut to what reaches the fence's inner buffer, i.e. zero
  once there; beyond the fence the outward component is reversed (a slow retreat inward).

The rounding back to int rc is itself checked (a rounded body command must not leak outward
speed in the room frame). Every intervention is counted and recorded with its reason.
rc units -> m/s use the drone profile (`DroneProfile.max_horizontal_speed` etc. at rc 100).
"""

from __future__ import annotations

import itertools
import math
from collections import Counter, deque
from dataclasses import dataclass
from typing import Any

from collector.control import RcCommand, pose_tuple
from collector.frames import body_vector_to_room, room_vector_to_body
from collector.grid import Box, Grid, GridError


@dataclass(frozen=True)
class Violation:
    t: float  # guard time (sum of dt) when it happened
    kind: str
    detail: str


class SafetyGuard:
    """Checks and corrects rc commands against a geofence, speed and altitude limits."""

    def __init__(self, geofence: Box, max_speed_mps: float, max_alt_m: float, profile: Any, *,
                 max_yaw_rc: int = 60, horizon_s: float = 0.5, buffer_m: float = 0.10, retreat_mps: float = 0.15,
                 max_age_s: float = 0.5, jump_slack_m: float = 0.25, jump_speed_factor: float = 2.0,
                 jump_confirm: int = 5, max_records: int = 1000):
        for name, v in (("max_speed_mps", max_speed_mps), ("max_alt_m", max_alt_m), ("horizon_s", horizon_s),
                        ("max_age_s", max_age_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"SafetyGuard: {name} must be a finite number > 0, got {v!r}")
        if max_alt_m <= geofence.min[2]:
            raise ValueError(f"SafetyGuard: max_alt_m {max_alt_m} must lie above the geofence floor {geofence.min[2]}")
        self.geofence, self.profile = geofence, profile
        self.max_speed_mps, self.max_alt_m = float(max_speed_mps), float(max_alt_m)
        self.lo = tuple(float(v) for v in geofence.min)
        self.hi = (float(geofence.max[0]), float(geofence.max[1]), min(float(geofence.max[2]), self.max_alt_m))
        self.h_scale = profile.max_horizontal_speed / 100.0  # m/s per rc unit
        self.v_scale = profile.max_vertical_speed / 100.0
        self.max_h_rc = min(100.0, self.max_speed_mps / self.h_scale)
        self.max_v_rc = min(100.0, self.max_speed_mps / self.v_scale)
        self.max_yaw_rc = int(max_yaw_rc)
        self.horizon_s, self.buffer_m, self.retreat_mps = horizon_s, buffer_m, retreat_mps
        self.max_age_s, self.jump_slack_m, self.jump_confirm = max_age_s, jump_slack_m, jump_confirm
        self.jump_speed_factor = jump_speed_factor  # x the drone's top speed: what an estimate may move
        self.counts: Counter[str] = Counter()
        self.violations: deque[Violation] = deque(maxlen=max_records)
        self.t = 0.0
        self._ref: tuple[tuple[float, float, float], float] | None = None  # last accepted position, its time
        self._candidate: tuple[tuple[float, float, float], float, int] | None = None  # after a jump

    @classmethod
    def for_profile(cls, geofence: Box, profile: Any, max_speed_mps: float = 0.6, **kw: Any) -> SafetyGuard:
        """Defaults for a grid and a drone: altitude limit = the fence top."""
        return cls(geofence, max_speed_mps, geofence.max[2], profile, **kw)

    def inside(self, pos: Any) -> bool:
        return all(self.lo[k] <= float(pos[k]) <= self.hi[k] for k in range(3))

    def _record(self, kind: str, detail: str) -> None:
        self.counts[kind] += 1
        self.violations.append(Violation(self.t, kind, detail))

    def _hover(self, kind: str, detail: str) -> RcCommand:
        self._record(kind, detail)
        return RcCommand.hover()

    # -- the estimate --------------------------------------------------------------------------

    def _estimate_problem(self, est: Any) -> tuple[str, str] | None:
        """Why this estimate may not be used to command the drone, or None if it may."""
        if est is None:
            return "no_estimate", "no pose estimate"
        if not bool(getattr(est, "valid", True)):
            return "invalid_estimate", "estimate flagged invalid"
        try:
            x, y, z, yaw = pose_tuple(est)
        except (TypeError, ValueError, AttributeError) as e:
            return "invalid_estimate", f"unreadable estimate: {e}"
        if not all(math.isfinite(v) for v in (x, y, z, yaw)):
            return "invalid_estimate", f"non-finite estimate {(x, y, z, yaw)}"
        age = getattr(est, "age", 0.0)
        if age is None or not math.isfinite(age) or age > self.max_age_s:
            return "stale_estimate", f"estimate {age} s old (limit {self.max_age_s} s)"
        return self._plausible((x, y, z), float(getattr(est, "t", self.t)))

    def _plausible(self, p: tuple[float, float, float], t: float) -> tuple[str, str] | None:
        """Reject a jump faster than the drone can fly; accept a new place once it is confirmed."""
        if self._ref is None:
            self._ref = (p, t)
            return None
        ref, t_ref = self._ref
        elapsed = max(t - t_ref, 0.0)
        top = max(self.profile.max_horizontal_speed, self.profile.max_vertical_speed)
        reach = self.jump_speed_factor * top * elapsed
        if math.dist(ref, p) <= reach + self.jump_slack_m:
            self._ref, self._candidate = (p, t), None
            return None
        # A jump: maybe a glitch, maybe a correct re-fix after drift. Hold until it stays put.
        c = self._candidate
        if c is not None and math.dist(c[0], p) <= reach + self.jump_slack_m:
            n = c[2] + 1
            if n >= self.jump_confirm:
                self._ref, self._candidate = (p, t), None
                self._record("jump_accepted", f"estimate moved {math.dist(ref, p):.2f} m, confirmed {n} times")
                return None
            self._candidate = (p, t, n)
        else:
            self._candidate = (p, t, 1)
        return "jump", f"estimate jumped {math.dist(ref, p):.2f} m in {elapsed:.2f} s"

    # -- the command ---------------------------------------------------------------------------

    def check(self, rc: RcCommand, pose_estimate: Any, dt: float) -> RcCommand:
        """The command that may be sent: `rc` if it is safe, else a corrected one (or hover)."""
        self.t += dt if isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0 else 0.0
        problem = self._estimate_problem(pose_estimate)
        if problem:
            return self._hover(*problem)
        try:
            lr, fb, ud, yaw_rc = (float(v) for v in (rc.lr, rc.fb, rc.ud, rc.yaw))
        except (TypeError, ValueError, AttributeError) as e:
            return self._hover("bad_command", f"unreadable rc {rc!r}: {e}")
        if not all(math.isfinite(v) for v in (lr, fb, ud, yaw_rc)):
            return self._hover("bad_command", f"non-finite rc {rc!r}")
        x, y, z, yaw = pose_tuple(pose_estimate)
        pos = (x, y, z)

        # Speed limits (room frame for the horizontal part, so the fence below can work per axis).
        vx, vy = body_vector_to_room(lr * self.h_scale, fb * self.h_scale, yaw)
        vz = ud * self.v_scale
        h = math.hypot(vx, vy)
        h_max = self.max_h_rc * self.h_scale
        if h > h_max + 1e-9:
            vx, vy = vx * h_max / h, vy * h_max / h
            self._record("speed", f"horizontal {h:.2f} m/s clipped to {h_max:.2f}")
        v_max = self.max_v_rc * self.v_scale
        if abs(vz) > v_max + 1e-9:
            self._record("speed", f"vertical {vz:.2f} m/s clipped to {v_max:.2f}")
            vz = math.copysign(v_max, vz)
        if abs(yaw_rc) > self.max_yaw_rc:
            self._record("speed", f"yaw rc {yaw_rc:.0f} clipped to {self.max_yaw_rc}")
            yaw_rc = math.copysign(self.max_yaw_rc, yaw_rc)

        # Fence, per axis: allowed velocity interval [vmin, vmax] from the position and the horizon.
        v = [vx, vy, vz]
        bounds = [self._axis_bounds(k, pos[k]) for k in range(3)]
        for k, (vmin, vmax) in enumerate(bounds):
            if not vmin <= v[k] <= vmax:
                kind = "fence_breach" if not self.lo[k] <= pos[k] <= self.hi[k] else "fence_near"
                kind = "altitude" if k == 2 and v[k] > vmax else kind
                self._record(kind, f"{'xyz'[k]}={pos[k]:.2f} velocity {v[k]:+.2f} m/s limited to "
                                   f"[{vmin:+.2f}, {vmax:+.2f}]")
                v[k] = min(max(v[k], vmin), vmax)
        return self._to_ints(v, bounds, yaw, yaw_rc)

    def _axis_bounds(self, k: int, p: float) -> tuple[float, float]:
        """Velocity interval along room axis k that keeps p inside [lo+buffer, hi-buffer] over the horizon."""
        lo, hi = self.lo[k] + self.buffer_m, self.hi[k] - self.buffer_m
        vmax = (hi - p) / self.horizon_s
        vmin = (lo - p) / self.horizon_s
        vmax = -self.retreat_mps if p > self.hi[k] else max(vmax, 0.0)  # beyond: only inward
        vmin = self.retreat_mps if p < self.lo[k] else min(vmin, 0.0)
        if vmin > vmax:  # fence thinner than its buffers: stand still along this axis
            vmin = vmax = 0.0
        return vmin, vmax

    def _to_ints(self, v: list[float], bounds: list[tuple[float, float]], yaw: float, yaw_rc: float) -> RcCommand:
        """Round to int rc without leaking: pick the nearest floor/ceil combination that still obeys
        the horizontal speed limit and the fence bounds in the room frame (zero always does)."""
        lr, fb = room_vector_to_body(v[0] / self.h_scale, v[1] / self.h_scale, yaw)
        best: tuple[float, int, int] | None = None
        for ilr, ifb in itertools.product({math.floor(lr), math.ceil(lr)}, {math.floor(fb), math.ceil(fb)}):
            wx, wy = body_vector_to_room(ilr * self.h_scale, ifb * self.h_scale, yaw)
            ok = (math.hypot(ilr, ifb) <= self.max_h_rc + 1e-9 and bounds[0][0] - 1e-12 <= wx <= bounds[0][1] + 1e-12
                  and bounds[1][0] - 1e-12 <= wy <= bounds[1][1] + 1e-12)
            err = math.hypot(ilr - lr, ifb - fb)
            if ok and (best is None or err < best[0]):
                best = (err, ilr, ifb)
        _, ilr, ifb = best if best is not None else (0.0, 0, 0)
        ud = v[2] / self.v_scale
        iud = int(round(ud))
        lo_z, hi_z = bounds[2][0] / self.v_scale, bounds[2][1] / self.v_scale
        if iud > hi_z + 1e-9:
            iud = math.floor(hi_z)
        if iud < lo_z - 1e-9:
            iud = math.ceil(lo_z)
        iud = max(-int(self.max_v_rc), min(int(self.max_v_rc), iud))
        return RcCommand(int(ilr), int(ifb), int(iud), int(round(yaw_rc)))

    def check_climb(self, ud: int, z_m: float | None, dt: float) -> RcCommand:
        """A vertical-only command when x, y are unknown (e.g. climbing to find the markers again),
        checked against the altitude limit with a fresh height measurement (ToF); else hover."""
        self.t += dt if isinstance(dt, (int, float)) and math.isfinite(dt) and dt > 0 else 0.0
        if z_m is None or not math.isfinite(z_m):
            return self._hover("invalid_estimate", "climb without a height measurement")
        vmin, vmax = self._axis_bounds(2, float(z_m))
        vz = min(max(float(ud) * self.v_scale, vmin), vmax)
        vz = max(-self.max_v_rc * self.v_scale, min(self.max_v_rc * self.v_scale, vz))
        if abs(vz - float(ud) * self.v_scale) > 1e-9:
            self._record("altitude", f"climb rc {ud} at z={z_m:.2f} limited to {vz:+.2f} m/s")
        iud = math.floor(vz / self.v_scale + 1e-9) if vz >= 0 else math.ceil(vz / self.v_scale - 1e-9)
        return RcCommand(0, 0, int(iud), 0)


def check_capture_fits(grid: Grid, profile: Any, settings: Any) -> None:
    """Before take-off: one point (fly to the farthest target and back, settle, capture, land) must fit in a
    full battery above the reserve, or the mission would swap batteries forever capturing nothing.

    The same estimate as the mission's per-point battery check (`collector.mission.battery`), at the profile's
    drain rate; GridError naming the grid's capture settings otherwise."""
    box = grid.geofence
    span = math.dist(box.min, box.max)
    fly_s = 2 * span / (0.6 * profile.max_horizontal_speed)
    capture_s = grid.capture.frames / grid.capture.rate_hz + 2 * settings.hold_s
    need_s = fly_s + capture_s + max(grid.heights) / (0.5 * profile.max_vertical_speed) + 5.0
    usable_s = (100.0 - settings.battery_reserve_pct) / 100.0 * profile.hover_endurance_s
    if need_s > usable_s:
        raise GridError(grid.source, "capture", f"one capture takes {capture_s:.0f} s ({grid.capture.frames} frames "
                        f"at {grid.capture.rate_hz:g} Hz); with the flight there and back a point needs {need_s:.0f} s "
                        f"of battery, more than a full battery gives above the {settings.battery_reserve_pct:g} % "
                        f"reserve ({usable_s:.0f} s)")
