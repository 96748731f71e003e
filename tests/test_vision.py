"""Downward camera renderer + marker pose + ToF fusion, checked against known poses."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from collector.drone.base import TOF_OUT_OF_RANGE, CameraIntrinsics
from collector.frames import camera_position
from collector.grid import ArucoFloor, Marker
from collector.grid_file import load_grid
from collector.sim.camera import FloorCamera
from collector.vision import (
    EstimatorConfig,
    MarkerDetector,
    PoseEstimator,
    Source,
    VisionFix,
    normalize_ids,
)

GRID = load_grid(Path(__file__).resolve().parents[1] / "grids" / "5x5.yaml")
OFFSET = np.array([0.03, 0.0, -0.01])  # camera a little forward of and below the body centre
CONFIG = EstimatorConfig(tof_offset_m=0.02)


@pytest.fixture(scope="module")
def camera() -> FloorCamera:
    return FloorCamera(GRID.aruco, seed=3)


@pytest.fixture(scope="module")
def detector() -> MarkerDetector:
    return MarkerDetector(GRID.aruco, camera_offset=OFFSET)


def render_body(camera: FloorCamera, body: np.ndarray, yaw: float, pitch: float = 0.0, roll: float = 0.0):
    return camera.render(camera_position(body, yaw, pitch, roll, OFFSET), yaw, pitch, roll)


def fix_at(x: float, y: float, z: float = 1.0, yaw: float = 0.0) -> VisionFix:
    return VisionFix(x, y, z, yaw, 0.0, 0.0, 4, 0.2, (1, 2, 3, 4))


@pytest.mark.parametrize("height", GRID.heights)
def test_pose_error_at_every_grid_height(camera, detector, height):
    rng = np.random.default_rng(int(height * 100))
    xy_err, z_err, z_vision_err, yaw_err, misses = [], [], [], [], 0
    for _ in range(40):
        body = np.array([rng.uniform(1.0, 6.0), rng.uniform(1.0, 6.0), height])
        yaw = rng.uniform(-180.0, 180.0)
        pitch, roll = np.clip(rng.normal(0.0, 2.0, 2), -6.0, 6.0)
        tilt = math.cos(math.radians(pitch)) * math.cos(math.radians(roll))
        tof_cm = (height - CONFIG.tof_offset_m) / tilt * 100.0 + rng.normal(0.0, 0.5)
        est = PoseEstimator(detector, CONFIG)
        pose = est.update(10.0, render_body(camera, body, yaw, pitch, roll), tof_cm, pitch, roll)
        if not pose.valid:
            misses += 1
            continue
        assert Source.VISION in pose.source and Source.TOF in pose.source
        xy_err.append(math.hypot(pose.x - body[0], pose.y - body[1]))
        z_err.append(abs(pose.z - height))
        fix = detector.detect(render_body(camera, body, yaw, pitch, roll), (pitch, roll))
        z_vision_err.append(abs(fix.z - height))
        yaw_err.append(abs((pose.yaw_deg - yaw + 180.0) % 360.0 - 180.0))
    assert misses <= 4, f"{misses} of 40 frames gave no pose at {height} m"
    assert np.median(xy_err) < 0.03 and np.percentile(xy_err, 95) < 0.10, (np.median(xy_err), max(xy_err))
    assert np.median(z_err) < 0.03 and np.median(z_vision_err) < 0.03
    assert np.percentile(yaw_err, 95) < 1.0


def test_image_up_is_drone_forward(camera, detector):
    """A marker behind the drone shows below the image centre, whatever the heading."""
    centre = GRID.aruco.by_id()[65]
    for yaw, step in ((0.0, (0.1, 0.0)), (90.0, (0.0, -0.1)), (-90.0, (0.0, 0.1))):
        cam = np.array([centre.x + step[0], centre.y + step[1], 1.0])
        corners, ids = detector.detect_markers(camera.render(cam, yaw))
        u, v = corners[list(ids).index(65)].reshape(4, 2).mean(axis=0)
        assert abs(u - 159.5) < 2.0 and v - 119.5 > 15.0, (yaw, u, v)


def test_rotated_markers_give_the_right_yaw():
    floor = ArucoFloor("DICT_4X4_50", 0.2, (Marker(7, 2.0, 2.0, yaw_deg=37.0),))
    cam, det = FloorCamera(floor), MarkerDetector(floor)
    fix = det.detect(cam.render(np.array([2.05, 1.97, 0.8]), 10.0), attitude_hint=(0.0, 0.0))
    assert fix is not None and fix.marker_ids == (7,)
    assert abs(fix.yaw_deg - 10.0) < 1.0 and math.hypot(fix.x - 2.05, fix.y - 1.97) < 0.01


def test_render_is_grey_uint8_and_reproducible():
    intr = CameraIntrinsics(220.0, 220.0, 159.5, 119.5)
    a = FloorCamera(GRID.aruco, intr, seed=5).render(np.array([3.0, 3.0, 1.2]), 20.0, 1.0, -1.0)
    b = FloorCamera(GRID.aruco, intr, seed=5).render(np.array([3.0, 3.0, 1.2]), 20.0, 1.0, -1.0)
    assert a.shape == (240, 320) and a.dtype == np.uint8 and np.array_equal(a, b)
    assert a.min() < 60 and a.max() > 200  # black ink and white paper both in view


def test_jump_is_rejected_then_reacquired_when_lost():
    est = PoseEstimator(config=CONFIG)
    assert est.update(0.0, fix_at(2.0, 2.0)).source & Source.VISION
    jumped = est.update(0.1, fix_at(3.0, 2.0))
    assert Source.JUMP_REJECTED in jumped.source and jumped.x == 2.0 and jumped.valid
    assert est.update(0.2, fix_at(2.05, 2.0)).x == 2.05
    # After `lost_after_s` with nothing accepted there is nothing to compare with: take the new fix.
    assert est.update(1.5, fix_at(3.0, 2.0)).x == 3.0


def test_tof_out_of_range_and_disagreement_fall_back_to_vision():
    est = PoseEstimator(config=CONFIG)
    pose = est.update(0.0, fix_at(2.0, 2.0, z=1.0), tof_cm=TOF_OUT_OF_RANGE)
    assert Source.TOF_REJECTED in pose.source and Source.VISION_Z in pose.source and pose.z == 1.0
    pose = est.update(0.1, fix_at(2.0, 2.0, z=1.0), tof_cm=150.0)
    assert Source.TOF_DISAGREES in pose.source and pose.z == 1.0
    pose = est.update(0.2, fix_at(2.0, 2.0, z=1.0), tof_cm=100.0, pitch_deg=10.0, roll_deg=-5.0)
    expected = 1.0 * math.cos(math.radians(10.0)) * math.cos(math.radians(5.0)) + CONFIG.tof_offset_m
    assert Source.TOF in pose.source and pose.z == pytest.approx(expected)
    assert Source.TOF_REJECTED in est.update(0.3, None, tof_cm=1.0).source  # below the minimum


def test_lost_after_no_markers(camera, detector):
    est = PoseEstimator(detector, CONFIG)
    assert est.update(0.0, render_body(camera, np.array([3.0, 3.0, 1.0]), 0.0), 98.0).valid
    blank = render_body(camera, np.array([3.5, -1.5, 0.75]), 0.0)  # over the bare floor off the grid
    assert detector.detect(blank) is None and detector.detect(np.zeros((0, 0), np.uint8)) is None
    pose = est.update(0.5, blank, 98.0)
    assert pose.valid and Source.NO_MARKERS in pose.source and pose.age == pytest.approx(0.5)
    pose = est.update(1.2, np.full((240, 320), 128, np.uint8), 98.0)
    assert not pose.valid and Source.LOST in pose.source and pose.n_markers == 0
    assert not est.pose(5.0).valid


def test_stale_measurement_is_ignored():
    est = PoseEstimator(config=CONFIG)
    est.update(0.0, fix_at(2.0, 2.0))
    pose = est.update(1.0, fix_at(2.2, 2.0), measured_at=0.5)
    assert Source.STALE_REJECTED in pose.source and pose.x == 2.0


def test_ids_normalised_across_opencv_versions():
    assert normalize_ids(None).shape == (0,)
    assert normalize_ids(np.array([[3], [5]])).tolist() == [3, 5]
    assert normalize_ids(np.array([3, 5])).tolist() == [3, 5]
    assert normalize_ids(np.zeros((0, 1), np.int32)).shape == (0,)
