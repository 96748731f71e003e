"""The simulated camera one frame ahead (collector.sim.prefetch): what it hands out is what the camera would have
rendered for the pose asked for, and the markers found ahead are those the detector finds itself."""

from __future__ import annotations

import numpy as np
from _paths import ROOT

from collector.clock import SimClock
from collector.frames import camera_position
from collector.grid_file import load_grid
from collector.sim.camera import FloorCamera
from collector.sim.drone import SimTello, SimTelloSettings
from collector.sim.prefetch import PrefetchingCamera
from collector.vision import SIM_THRESHOLD_WINDOWS, MarkerDetector

GRID = load_grid(ROOT / "grids" / "quick.yaml")


def test_frames_rendered_ahead_are_the_frames_asked_for_and_their_markers_the_detectors() -> None:
    clock = SimClock()
    # No sensor noise: a render is then a function of the pose alone, whatever was drawn before it.
    camera = PrefetchingCamera(FloorCamera(GRID.aruco, noise_std=0.0))
    reference = FloorCamera(GRID.aruco, noise_std=0.0)
    drone = SimTello(clock, GRID, SimTelloSettings(pad=(3.0, 3.0)), camera=camera)
    detector = MarkerDetector(GRID.aruco, camera_offset=drone.profile.camera_offset,
                              threshold_windows=SIM_THRESHOLD_WINDOWS)
    fresh = detector.twin()
    camera.attach(drone, detector)
    try:
        drone.connect()
        drone.takeoff()
        for k in range(40):  # 10 Hz steps, as the mission flies between points, then 0.2 s steps
            drone.send_rc(30, 20, 0, 10 if k < 20 else 0)
            frame = drone.frame()
            x, y, z, yaw, pitch, roll = drone.true_pose_full(frame.time)
            lens = camera_position((x, y, max(z, 0.02)), yaw, pitch, roll, drone.profile.camera_offset)
            want = reference.render(lens, yaw, pitch, roll)
            assert np.array_equal(frame.image, want), f"step {k}: not the frame of t={frame.time:.3f}"
            assert detector.detect(frame.image, (pitch, roll)) == fresh.detect(frame.image.copy(), (pitch, roll))
            clock.sleep(0.1 if k < 30 else 0.2)
    finally:
        camera.close()
    # (a frame due a hair after the physics time is not known yet: rendered when asked for, as before)
    assert camera.hits >= 12 and camera.misses <= 3, (camera.hits, camera.misses)


def test_markers_found_ahead_apply_to_that_image_object_only() -> None:
    camera = FloorCamera(GRID.aruco, seed=1)
    detector = MarkerDetector(GRID.aruco, threshold_windows=SIM_THRESHOLD_WINDOWS)
    image = camera.render(np.array([3.2, 3.1, 1.2]), 10.0)
    other = camera.render(np.array([3.5, 3.4, 1.0]), -20.0)
    corners, ids = detector.twin().detect_markers(image)
    assert len(ids) > 3
    detector.found_ahead(image, corners, ids)
    got, want = detector.detect_markers(other), detector.twin().detect_markers(other)  # another image: searched
    assert np.array_equal(got[1], want[1]) and not np.array_equal(got[1], ids)
    detector.found_ahead(image, corners, ids)
    again = detector.detect_markers(image)
    assert np.array_equal(again[1], ids) and all(np.array_equal(a, b) for a, b in zip(again[0], corners, strict=True))


def test_the_flight_log_gets_the_markers_of_the_image_the_estimator_searched() -> None:
    from collector.vision import markers_found_in

    camera = FloorCamera(GRID.aruco, seed=2)
    detector = MarkerDetector(GRID.aruco, threshold_windows=SIM_THRESHOLD_WINDOWS)
    image = camera.render(np.array([3.2, 3.1, 1.2]), 10.0)
    fix = detector.detect(image)
    corners, ids = markers_found_in(image)
    assert fix is not None and tuple(int(i) for i in ids) == fix.marker_ids and len(corners) == len(ids)
    assert markers_found_in(image.copy()) is None  # another image object: the log searches it itself
