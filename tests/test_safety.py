import math
from dataclasses import dataclass

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from collector.control import RcCommand
from collector.drone.base import TELLO
from collector.frames import body_vector_to_room
from collector.grid import Box
from collector.safety import SafetyGuard

FENCE = Box((0.5, 0.5, 0.3), (6.5, 6.5, 2.2))
MAX_SPEED = 0.6
MAX_ALT = 2.0


@dataclass(frozen=True)
class Est:
    t: float
    x: float
    y: float
    z: float
    yaw_deg: float
    valid: bool = True
    age: float = 0.05


def guard(**kw) -> SafetyGuard:
    return SafetyGuard(FENCE, MAX_SPEED, MAX_ALT, TELLO, **kw)


def room_velocity(rc: RcCommand, yaw: float) -> tuple[float, float, float]:
    s = TELLO.max_horizontal_speed / 100
    vx, vy = body_vector_to_room(rc.lr * s, rc.fb * s, yaw)
    return vx, vy, rc.ud * TELLO.max_vertical_speed / 100


rc_values = st.integers(-100, 100)
positions = st.tuples(st.floats(0.0, 7.0), st.floats(0.0, 7.0), st.floats(0.0, 2.7))


@settings(max_examples=400, deadline=None)
@given(pos=positions, yaw=st.floats(-180, 180), lr=rc_values, fb=rc_values, ud=rc_values, yr=rc_values)
def test_guarded_command_never_pushes_out_and_respects_speed(pos, yaw, lr, fb, ud, yr):
    g = guard()
    out = g.check(RcCommand(lr, fb, ud, yr), Est(0.0, *pos, yaw), 0.1)
    assert all(type(v) is int for v in out.as_tuple())
    v = room_velocity(out, yaw)
    assert math.hypot(v[0], v[1]) <= MAX_SPEED + 1e-9
    assert abs(v[2]) <= MAX_SPEED + 1e-9 and abs(out.yaw) <= g.max_yaw_rc
    for k in range(3):
        if pos[k] >= g.hi[k] - g.buffer_m:   # at or over the fence (its buffer) on the high side
            assert v[k] <= 1e-9, (k, pos, v)
        if pos[k] <= g.lo[k] + g.buffer_m:
            assert v[k] >= -1e-9, (k, pos, v)
        # Inside: the predicted position after the horizon stays inside the fence less its buffer.
        if g.lo[k] + g.buffer_m < pos[k] < g.hi[k] - g.buffer_m:
            pred = pos[k] + v[k] * g.horizon_s
            assert g.lo[k] + g.buffer_m - 1e-9 <= pred <= g.hi[k] - g.buffer_m + 1e-9


def test_safe_command_passes_unchanged_and_unchecked_ones_are_counted():
    g = guard()
    rc = RcCommand(10, -20, 15, 30)
    assert g.check(rc, Est(0.0, 3.0, 3.0, 1.2, 45.0), 0.1) == rc
    assert sum(g.counts.values()) == 0
    assert g.check(RcCommand(100, 0, 0, 0), Est(0.1, 3.0, 3.0, 1.2, 45.0), 0.1) != RcCommand(100, 0, 0, 0)
    assert g.counts["speed"] == 1 and g.violations[-1].kind == "speed"


def test_beyond_the_fence_it_retreats_inward():
    g = guard()
    out = g.check(RcCommand(0, 50, 0, 0), Est(0.0, 6.7, 3.0, 1.0, 0.0), 0.1)  # nose +x, past x max
    assert out.fb < 0 and out.lr == 0
    assert g.counts["fence_breach"] == 1
    g = guard()
    out = g.check(RcCommand(0, 0, 80, 0), Est(0.1, 6.0, 3.0, 2.1, 0.0), 0.1)  # above max_alt 2.0
    assert out.ud < 0 and g.counts["altitude"] == 1
    assert not g.inside((3.0, 3.0, 2.1)) and g.inside((3.0, 3.0, 1.9))


@pytest.mark.parametrize("est", [
    None,
    Est(0.0, 3.0, 3.0, 1.0, 0.0, valid=False),
    Est(0.0, 3.0, float("nan"), 1.0, 0.0),
    Est(0.0, 3.0, 3.0, 1.0, 0.0, age=2.0),
    Est(0.0, 3.0, 3.0, 1.0, 0.0, age=math.inf),
])
def test_bad_or_stale_estimate_means_hover(est):
    g = guard()
    assert g.check(RcCommand(20, 20, 20, 20), est, 0.1) == RcCommand.hover()
    assert sum(g.counts.values()) == 1


def test_jumping_estimate_holds_until_the_new_place_is_confirmed():
    g = guard(jump_confirm=3)
    rc = RcCommand(10, 10, 0, 0)
    t = 0.0
    for i in range(5):  # steady flight
        t += 0.1
        assert g.check(rc, Est(t, 3.0 + 0.03 * i, 3.0, 1.0, 0.0), 0.1) == rc
    t += 0.1
    assert g.check(rc, Est(t, 5.5, 1.0, 1.0, 0.0), 0.1) == RcCommand.hover()  # a 3 m teleport in 0.1 s
    t += 0.1
    assert g.check(rc, Est(t, 3.15, 3.0, 1.0, 0.0), 0.1) == rc  # back where it was: fine
    for _ in range(2):  # a new place that stays put: held, then accepted on the third sighting
        t += 0.1
        assert g.check(rc, Est(t, 4.0, 4.0, 1.0, 0.0), 0.1) == RcCommand.hover()
    t += 0.1
    assert g.check(rc, Est(t, 4.0, 4.0, 1.0, 0.0), 0.1) == rc
    assert g.counts["jump"] == 3 and g.counts["jump_accepted"] == 1


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.floats(-math.pi, math.pi), st.floats(0.05, 3.0)), min_size=2, max_size=30))
def test_random_glitches_are_never_acted_on(steps):
    g = guard(jump_confirm=1000)
    x, y, t, t_good = 3.0, 3.0, 0.0, 0.0
    rc = RcCommand(5, 5, 0, 0)
    assert g.check(rc, Est(t, x, y, 1.0, 0.0), 0.1) == rc  # the first estimate is the reference
    for glitch, angle, extra in steps:
        t += 0.1
        if glitch:  # farther than the drone could have flown since the last good estimate
            reach = g.jump_speed_factor * TELLO.max_horizontal_speed * (t - t_good) + g.jump_slack_m + extra
            est = Est(t, x + reach * math.cos(angle), y + reach * math.sin(angle), 1.0, 0.0)
            assert g.check(rc, est, 0.1) == RcCommand.hover()
        else:
            x, y, t_good = x + 0.02, y + 0.01, t
            assert g.check(rc, Est(t, x, y, 1.0, 0.0), 0.1) == rc


def test_climb_without_position_is_checked_against_the_ceiling():
    g = guard()
    assert g.check_climb(30, 1.0, 0.1) == RcCommand(0, 0, 30, 0)
    assert g.check_climb(30, 1.95, 0.1).ud == 0
    assert g.check_climb(30, None, 0.1) == RcCommand.hover()


def test_bad_construction_is_named():
    with pytest.raises(ValueError, match="max_speed_mps"):
        SafetyGuard(FENCE, 0.0, MAX_ALT, TELLO)
    with pytest.raises(ValueError, match="max_alt_m"):
        SafetyGuard(FENCE, MAX_SPEED, 0.2, TELLO)
    g = SafetyGuard.for_profile(FENCE, TELLO)
    assert g.hi[2] == FENCE.max[2]
