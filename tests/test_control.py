import math

import numpy as np
import pytest

from collector.control import ControlLimits, PositionController, RcCommand, within_tolerance
from collector.drone.base import TELLO
from collector.frames import body_vector_to_room, room_vector_to_body, wrap_deg


class LaggedPlant:
    """Double integrator with a first-order velocity lag and a one-step command delay (like the Tello)."""

    def __init__(self, pose=(0.0, 0.0, 1.0, 0.0), wind=(0.0, 0.0), tau=0.4, delay=1):
        self.x, self.y, self.z, self.yaw = pose
        self.v = np.zeros(3)
        self.yaw_rate = 0.0
        self.wind, self.tau = np.array([*wind, 0.0]), tau
        self.queue = [(0, 0, 0, 0)] * delay

    def step(self, rc: RcCommand, dt: float) -> None:
        self.queue.append(rc.as_tuple())
        lr, fb, ud, yaw = self.queue.pop(0)
        scale = TELLO.max_horizontal_speed / 100
        cx, cy = body_vector_to_room(lr * scale, fb * scale, self.yaw)
        cmd = np.array([cx, cy, ud / 100 * TELLO.max_vertical_speed])
        self.v += ((cmd - self.v) / np.array([self.tau, self.tau, 0.3]) + self.wind) * dt
        self.yaw_rate += (yaw / 100 * TELLO.max_yaw_rate - self.yaw_rate) / 0.2 * dt
        self.yaw = wrap_deg(self.yaw + self.yaw_rate * dt)
        self.x, self.y, self.z = np.array([self.x, self.y, self.z]) + self.v * dt

    @property
    def pose(self):
        return (self.x, self.y, self.z, self.yaw)


def fly(ctrl, plant, setpoint, seconds=12.0, dt=0.1):
    trace, cmds = [], []
    for _ in range(int(seconds / dt)):
        rc = ctrl.update(setpoint, plant.pose, dt)
        cmds.append(rc)
        plant.step(rc, dt)
        trace.append(plant.pose)
    return np.array(trace), cmds


@pytest.mark.parametrize("make", [PositionController, lambda: PositionController.for_profile(TELLO)])
def test_step_converges_without_large_overshoot(make):
    trace, cmds = fly(make(), LaggedPlant(), (1.0, 0.0, 1.0, 0.0))
    assert trace[:, 0].max() - 1.0 < 0.05  # overshoot bound
    assert abs(trace[-1, 0] - 1.0) < 0.03 and abs(trace[-1, 1]) < 0.01
    assert within_tolerance(trace[-1], (1.0, 0.0, 1.0, 0.0), 0.05, 0.05, 5.0)
    assert all(type(v) is int for rc in cmds for v in rc.as_tuple())


def test_combined_move_with_yaw_across_the_wrap_and_altitude():
    plant = LaggedPlant(pose=(0.0, 0.0, 1.0, -170.0))
    trace, _ = fly(PositionController(), plant, (2.0, 1.0, 1.6, 170.0), seconds=15.0)
    assert abs(trace[-1, 0] - 2.0) < 0.03 and abs(trace[-1, 1] - 1.0) < 0.03 and abs(trace[-1, 2] - 1.6) < 0.03
    assert abs(wrap_deg(trace[-1, 3] - 170.0)) < 2.0
    # The short way round: from -170 to 170 through +-180, never through 0.
    assert np.all(np.abs(trace[:, 3]) > 150.0)


def test_integral_rejects_a_steady_wind():
    trace, _ = fly(PositionController(), LaggedPlant(wind=(0.05, -0.03)), (0.0, 0.0, 1.0, 0.0), seconds=20.0)
    assert math.hypot(trace[-1, 0], trace[-1, 1]) < 0.02


@pytest.mark.parametrize(("yaw", "expect"), [
    (0.0, (0, +1)),    # nose along +x: +x is straight ahead
    (90.0, (-1, 0)),   # nose along -y (clockwise): +x is on the left
    (180.0, (0, -1)),  # nose along -x: +x is behind
    (-90.0, (+1, 0)),  # nose along +y: +x is on the right
])
def test_room_error_is_rotated_into_body_rc(yaw, expect):
    ctrl = PositionController()
    rc = ctrl.update((1.2, 0.0, 1.0, yaw), (1.0, 0.0, 1.0, yaw), 0.1)
    assert np.sign(rc.lr) == expect[0] and np.sign(rc.fb) == expect[1]
    assert rc.ud == 0 and rc.yaw == 0
    assert ctrl.errors["x"] == pytest.approx(0.2)


def test_frames_round_trip_and_left_is_plus_y_at_yaw_zero():
    assert room_vector_to_body(0.0, 1.0, 0.0) == pytest.approx((-1.0, 0.0))
    for yaw in (-135.0, 0.0, 33.0, 90.0):
        assert body_vector_to_room(*room_vector_to_body(0.3, -0.7, yaw), yaw) == pytest.approx((0.3, -0.7))


def test_saturation_limits_the_horizontal_vector_and_each_axis():
    limits = ControlLimits(xy_rc=30, z_rc=20, yaw_rc=25)
    ctrl = PositionController(limits=limits)
    rc = ctrl.update((5.0, 5.0, 2.0, 90.0), (0.0, 0.0, 1.0, 0.0), 0.1)
    assert math.hypot(rc.lr, rc.fb) <= 30 and math.hypot(rc.lr, rc.fb) >= 28  # saturated, direction kept
    assert rc.ud == 20 and rc.yaw == 25
    room = body_vector_to_room(rc.lr, rc.fb, 0.0)
    assert room[0] == pytest.approx(room[1], abs=1.0)  # still heading diagonally to (5, 5)


def test_integrals_reset_on_a_new_setpoint():
    ctrl = PositionController()
    for _ in range(50):  # sit 0.1 m off for 5 s: the x integral grows
        ctrl.update((0.1, 0.0, 1.0, 0.0), (0.0, 0.0, 1.0, 0.0), 0.1)
    assert ctrl.pids["x"].components[1] > 2.0
    ctrl.update((-2.0, 0.0, 1.0, 0.0), (0.0, 0.0, 1.0, 0.0), 0.1)
    assert ctrl.pids["x"].components[1] == 0.0


def test_bad_input_is_an_error():
    ctrl = PositionController()
    with pytest.raises(ValueError, match="dt"):
        ctrl.update((0, 0, 1, 0), (0, 0, 1, 0), 0.0)
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.update((0, 0, 1, 0), (float("nan"), 0, 1, 0), 0.1)
    with pytest.raises(ValueError, match="xy_rc"):
        ControlLimits(xy_rc=150)


def test_within_tolerance_wraps_yaw_and_reads_pose_objects():
    class P:
        x, y, z, yaw_deg = 1.0, 1.0, 1.0, 179.0

    assert within_tolerance(P(), (1.03, 1.0, 1.04, -179.0), 0.05, 0.05, 5.0)
    assert not within_tolerance(P(), (1.06, 1.0, 1.0, 179.0), 0.05, 0.05, 5.0)
    assert not within_tolerance(P(), (1.0, 1.0, 1.0, 170.0), 0.05, 0.05, 5.0)
