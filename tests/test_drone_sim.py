"""Simulated Tello: dynamics, limits, sensors, timing quirks, pose history, determinism."""

import math
from pathlib import Path

import numpy as np
import pytest

from collector.clock import SimClock
from collector.drone.base import AUTO_LAND_S, TOF_OUT_OF_RANGE, DroneError
from collector.grid_file import load_grid
from collector.ports import Drone
from collector.rig import make_drone
from collector.sim.drone import SimFaults, SimTello, SimTelloSettings

GRID = load_grid(Path(__file__).resolve().parents[1] / "grids" / "quick.yaml")
CALM = dict(wind_accel_std=0.0, latency_jitter_s=0.0)


def flying(seed=0, faults=None, **settings) -> tuple[SimTello, SimClock]:
    clock = SimClock()
    drone = SimTello(clock, GRID, SimTelloSettings(pad=(3.0, 3.0), **settings), seed=seed, faults=faults)
    drone.connect()
    drone.takeoff()
    return drone, clock


def fly(drone, clock, rc, seconds, dt=0.1):
    """Hold an rc command for `seconds` of sim time, re-sending it like a control loop."""
    for _ in range(int(round(seconds / dt))):
        drone.send_rc(*rc)
        clock.sleep(dt)


def test_registry_builds_a_sim_that_is_a_drone():
    drone = make_drone("sim", clock=SimClock(), grid=GRID)
    assert isinstance(drone, SimTello) and isinstance(drone, Drone)
    with pytest.raises(DroneError, match="unknown drone kind 'nope'"):
        make_drone("nope")


def test_takeoff_climbs_to_profile_height_and_land_comes_down():
    drone, clock = flying(**CALM)
    x, y, z, _ = drone.true_pose_now()
    assert drone.is_flying and drone.mode == "flying"
    assert z == pytest.approx(drone.profile.takeoff_height, abs=0.05)
    assert 2.0 < clock.now() < 6.0  # spin-up plus a climb, like a Tello
    st = drone.state()
    assert st.flying and st.tof_cm == pytest.approx(80, abs=6) and st.height_cm in (70, 80, 90)
    drone.land()
    assert not drone.is_flying and drone.true_pose_now()[2] == 0.0
    assert drone.state().tof_cm == 10  # a Tello on the floor prints 10


def test_commands_need_connect_and_rc_is_clamped():
    drone = SimTello(SimClock(), GRID)
    with pytest.raises(DroneError, match="not connected"):
        drone.send_rc(0, 0, 0, 0)
    drone.connect()
    with pytest.raises(DroneError, match="finite"):
        drone.send_rc(float("nan"), 0, 0, 0)


def test_step_response_has_lag_and_reaches_commanded_speed():
    drone, clock = flying(**CALM)
    t0 = clock.now()
    drone.send_rc(0, 50, 0, 0)
    clock.sleep(0.04)  # inside the command latency: nothing yet
    assert math.hypot(*drone.true_velocity_now()[:2]) < 0.01
    clock.sleep(t0 + 0.45 - clock.now())
    assert 0.15 < math.hypot(*drone.true_velocity_now()[:2]) < 0.45  # first-order lag, not an instant jump
    clock.sleep(t0 + 3.0 - clock.now())
    assert math.hypot(*drone.true_velocity_now()[:2]) == pytest.approx(0.5, abs=0.01)  # rc 50 = half the max
    # Yaw 0 means nose along +x: forward flight moves +x only.
    vx, vy, _ = drone.true_velocity_now()
    assert vx == pytest.approx(0.5, abs=0.01) and abs(vy) < 0.01
    st = drone.state()
    assert st.vgx == pytest.approx(50, abs=2) and abs(st.vgy) <= 1


def test_rc_directions_follow_tello_semantics():
    drone, clock = flying(**CALM, pad_yaw_deg=90.0)  # yaw 90 (clockwise): nose towards room -y
    x0, y0, z0, _ = drone.true_pose_now()
    fly(drone, clock, (0, 40, 0, 0), 1.5)
    fly(drone, clock, (0, 0, 0, 0), 1.0)
    x1, y1, _, _ = drone.true_pose_now()
    assert y1 < y0 - 0.3 and abs(x1 - x0) < 0.02
    fly(drone, clock, (40, 0, 0, 0), 1.5)  # right of a nose at -y is -x
    fly(drone, clock, (0, 0, 0, 0), 1.0)
    x2, _, _, _ = drone.true_pose_now()
    assert x2 < x1 - 0.3
    fly(drone, clock, (0, 0, 0, 50), 2.0)  # yaw + is clockwise: the yaw angle grows
    yaw = drone.true_pose_now()[3]
    assert 150 < yaw <= 180 or yaw < -170
    assert drone.state().yaw == pytest.approx(((yaw - 90 + 180) % 360) - 180, abs=1)  # relative to power-on


def test_velocity_and_altitude_limits():
    drone, clock = flying(**CALM)
    fly(drone, clock, (100, 100, 0, 0), 2.5)  # diagonal: the speed limit holds on the norm
    assert math.hypot(*drone.true_velocity_now()[:2]) == pytest.approx(drone.profile.max_horizontal_speed, abs=0.01)
    fly(drone, clock, (0, 0, 100, 0), 4.0)
    assert drone.true_velocity_now()[2] <= drone.profile.max_vertical_speed + 1e-9
    assert drone.true_pose_now()[2] == pytest.approx(GRID.room.ceiling - 0.1, abs=1e-6)  # under the ceiling
    fly(drone, clock, (0, 0, -100, 0), 6.0)
    assert drone.true_pose_now()[2] == pytest.approx(drone.settings.min_height, abs=1e-6)
    assert drone.is_flying  # rc alone never lands it


def test_tilt_while_accelerating():
    drone, clock = flying(**CALM)
    drone.send_rc(0, 100, 0, 0)
    clock.sleep(0.3)
    _, _, _, _, pitch, roll = drone.true_pose_full(clock.now() - 0.05)
    assert -15 < pitch < -5 and abs(roll) < 0.5  # nose down while speeding up forward
    fly(drone, clock, (0, 100, 0, 0), 3.0)
    assert abs(drone.true_pose_full(clock.now())[4]) < 0.5  # level at constant speed


def test_battery_drain_about_13_minutes_of_hover_and_swap():
    drone, clock = flying(**CALM)
    b0, t0 = drone.battery, clock.now()
    fly(drone, clock, (0, 0, 0, 0), 120.0, dt=1.0)
    hover_rate = (b0 - drone.battery) / (clock.now() - t0)
    assert 100 / hover_rate / 60 == pytest.approx(13, abs=0.5)
    b1, t1 = drone.battery, clock.now()
    fly(drone, clock, (0, 100, 0, 0), 4.0, dt=1.0)
    fly(drone, clock, (0, -100, 0, 0), 4.0, dt=1.0)
    assert (b1 - drone.battery) / (clock.now() - t1) > 1.15 * hover_rate  # moving costs more
    with pytest.raises(DroneError, match="landed"):
        drone.swap_battery()
    drone.land()
    drone.swap_battery()
    clock.sleep(0.1)  # the next 10 Hz state sample shows it
    assert drone.state().battery == 100 and drone.battery > 99.99 and not drone.state().flying


def test_low_battery_lands_and_refuses_takeoff():
    drone, clock = flying(faults=SimFaults(battery_drain_factor=40.0), **CALM)
    fly(drone, clock, (0, 0, 0, 0), 25.0, dt=1.0)
    assert not drone.is_flying and drone.battery < 10
    with pytest.raises(DroneError, match="battery"):
        drone.takeoff()


def test_tof_dropouts_print_6553_and_tilt_lengthens_the_reading():
    drone, clock = flying(faults=SimFaults(tof_dropout_rate=0.2), tof_noise_cm=0.0, **CALM)
    tofs = []
    for _ in range(300):
        drone.keepalive()
        clock.sleep(0.1)
        tofs.append(drone.state().tof_cm)
    tofs = np.array(tofs)
    dropped = np.mean(tofs == TOF_OUT_OF_RANGE)
    assert 0.12 < dropped < 0.28
    level = np.median(tofs[tofs != TOF_OUT_OF_RANGE])
    z = drone.true_pose_now()[2]
    assert level == pytest.approx(z * 100, abs=0.6)
    drone.faults.tof_dropout_rate = 0.0
    drone.send_rc(100, 0, 0, 0)  # full sideways acceleration (2 m/s^2): about 11 degrees of roll
    for _ in range(30):  # the first 10 Hz sample taken while the tilt is large
        clock.sleep(0.01)
        st = drone.state()
        if st.roll >= 10:
            break
    tilt = math.cos(math.radians(st.pitch)) * math.cos(math.radians(st.roll))
    z = drone.true_pose(st.time)[2]
    assert st.roll >= 10 and st.tof_cm >= z * 100 + 1
    assert st.tof_cm == pytest.approx(z * 100 / tilt, abs=1)


def test_state_is_a_10_hz_sample_and_can_go_stale():
    drone, clock = flying()
    a = drone.state()
    clock.sleep(0.03)
    b = drone.state()
    if b is not a:  # the 10 Hz tick fell inside the 30 ms: the next pair must match
        a = b
        clock.sleep(0.03)
        b = drone.state()
    assert b is a and b.age(clock.now()) < 0.1
    times = []
    for _ in range(50):
        clock.sleep(0.02)
        times.append(drone.state().time)
    assert np.diff(np.unique(times)) == pytest.approx(0.1, abs=1e-6)
    drone.faults.stale_state = True
    frozen = drone.state()
    fly(drone, clock, (0, 0, 0, 0), 2.0)
    assert drone.state() is frozen and frozen.age(clock.now()) >= 2.0


def test_command_latency_delays_the_response():
    drone, clock = flying(faults=SimFaults(command_latency_s=0.3), **CALM)
    fly(drone, clock, (0, 0, 0, 0), 1.0)  # settle after the climb
    drone.send_rc(0, 0, 100, 0)
    clock.sleep(0.28)
    assert abs(drone.true_velocity_now()[2]) < 0.01
    clock.sleep(0.12)
    assert drone.true_velocity_now()[2] > 0.1


def test_auto_land_after_15_s_without_commands_and_keepalive_prevents_it():
    drone, clock = flying(**CALM)
    for _ in range(40):  # 20 s of keepalives, no rc: still up
        drone.keepalive()
        clock.sleep(0.5)
    assert drone.mode == "flying"
    clock.sleep(AUTO_LAND_S - 0.5)
    assert drone.mode == "flying"
    clock.sleep(1.0)
    assert drone.mode == "landing"
    clock.sleep(5.0)
    assert drone.mode == "landed" and drone.true_pose_now()[2] == 0.0


def test_emergency_drops_the_drone():
    drone, clock = flying(**CALM)
    drone.emergency()
    clock.sleep(0.6)
    assert drone.mode == "landed" and drone.true_pose_now()[2] == 0.0


def test_true_pose_history_interpolates():
    drone, clock = flying(**CALM)
    drone.send_rc(0, 100, 0, 0)
    clock.sleep(2.0)
    t = clock.now() - 0.5
    a, b = drone.true_pose(t - 0.005), drone.true_pose(t + 0.005)
    mid = drone.true_pose(t)
    assert mid[0] == pytest.approx((a[0] + b[0]) / 2, abs=1e-5)  # linear, not a step (5 mm)
    assert b[0] - a[0] == pytest.approx(0.01 * drone.true_velocity_now()[0], rel=0.05)
    assert drone.true_pose(clock.now() + 5.0) == drone.true_pose_now()  # no look into the future
    with pytest.raises(ValueError, match="before the kept history"):
        drone.true_pose(-1000.0)


def test_poses_at_many_times_is_pose_at_bit_for_bit():
    """The sensors' process interpolates a step's frame times in one call: the same bits as one at a time
    (a seeded run must not depend on the process layout), before, between, on and after the samples."""
    from collector.sim.pose_history import pose_at, poses_at

    drone, clock = flying(**CALM)
    drone.send_rc(30, 100, -20, 40)
    clock.sleep(2.0)
    rows = drone.pose_rows_after(-1.0)
    rng = np.random.default_rng(2)
    times = np.concatenate([rng.uniform(rows[0, 0] - 1.0, rows[-1, 0] + 1.0, 500), rows[::37, 0]])
    many = poses_at(rows, times)
    one = np.array([pose_at(rows, float(t)) for t in times])
    assert many.shape == (len(times), 6) and np.array_equal(many.view(np.int64), one.view(np.int64))


def test_history_is_bounded():
    drone, clock = flying(history_s=5.0)
    fly(drone, clock, (0, 0, 0, 0), 20.0, dt=0.5)
    with pytest.raises(ValueError):
        drone.true_pose(clock.now() - 11.0)
    drone.true_pose(clock.now() - 4.5)


def test_same_seed_same_flight_different_seed_different_wind():
    def run(seed):
        drone, clock = flying(seed=seed)
        fly(drone, clock, (20, 30, 10, 15), 3.0)
        return drone.true_pose_now(), drone.state()

    assert run(7) == run(7)
    assert run(7)[0] != run(8)[0]


def test_wind_makes_a_hovering_drone_drift_a_little():
    drone, clock = flying(seed=3)
    x0, y0, *_ = drone.true_pose_now()
    fly(drone, clock, (0, 0, 0, 0), 10.0)
    x1, y1, *_ = drone.true_pose_now()
    assert 0.005 < math.hypot(x1 - x0, y1 - y0) < 1.0


class FakeCamera:
    def __init__(self):
        self.calls = []

    def render(self, position, yaw_deg, pitch_deg=0.0, roll_deg=0.0):
        self.calls.append((np.array(position), yaw_deg))
        return np.full((240, 320), len(self.calls) % 256, np.uint8)


def test_frames_come_at_camera_rate_late_and_from_the_camera_pose():
    cam = FakeCamera()
    clock = SimClock()
    drone = SimTello(clock, GRID, SimTelloSettings(pad=(3.0, 3.0), pad_yaw_deg=90.0, **CALM), camera=cam)
    assert drone.frame() is None  # not connected: no stream
    drone.connect()
    drone.takeoff()
    f1 = drone.frame()
    clock.sleep(0.01)
    assert drone.frame() is f1 and len(cam.calls) == 1  # cached until the next camera tick
    assert clock.now() - f1.time >= drone.settings.video_latency_s - 1e-9
    x, y, z, _ = drone.true_pose(f1.time)
    position, yaw = cam.calls[0]
    # 3 cm forward of the body with the nose towards -y.
    assert position == pytest.approx([x, y - drone.profile.camera_offset[0], z], abs=1e-6) and yaw == pytest.approx(90)
    times = set()
    for _ in range(60):
        clock.sleep(0.02)
        times.add(drone.frame().time)
    assert np.diff(sorted(times)) == pytest.approx(1 / drone.settings.camera_rate_hz, abs=1e-6)


def test_rendered_frame_gives_back_the_true_pose_through_vision():
    pytest.importorskip("collector.sim.camera")
    vision = pytest.importorskip("collector.vision")
    drone, clock = flying(**CALM)
    fly(drone, clock, (30, 40, 20, 25), 1.5)
    fly(drone, clock, (0, 0, 0, 0), 2.0)
    f = drone.frame()
    assert f.image.shape == (240, 320) and f.image.dtype == np.uint8
    det = vision.MarkerDetector(GRID.aruco, drone.profile.camera, camera_offset=drone.profile.camera_offset)
    fix = det.detect(f.image)
    assert fix is not None
    x, y, z, yaw = drone.true_pose(f.time)
    assert (fix.x, fix.y, fix.z) == pytest.approx((x, y, z), abs=0.05)
    assert ((fix.yaw_deg - yaw + 180) % 360) - 180 == pytest.approx(0, abs=2)
