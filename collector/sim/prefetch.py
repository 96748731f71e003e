"""The simulated camera one frame ahead: the next control step's image, and its markers, on a worker thread.

At 10 Hz control (flying, settling) the frame the next step will ask for was taken `video_latency_s` (0.1 s)
before that step, so its pose is known already while this step runs. `PrefetchingCamera` then renders it and
finds its markers on a worker thread while the control thread estimates, commands and logs the current step:
OpenCV releases the GIL, so the camera uses the second core. The next `render` call takes the prepared image
if its pose is exactly the one asked for (else it renders as before), and hands the markers to the estimator's
detector (`MarkerDetector.found_ahead`), which then skips its own search on that very image.

Determinism: every render, ahead or not, draws the camera's noise in one program order (a render waits for the
one in flight before anything else), and the markers found ahead are those the detector would find itself (a
twin with the same settings; the detector sorts what it finds). Only for a `SimTello` with a plain `FloorCamera`
and no fault plan (collector/rig.py).
"""

from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

from collector.frames import camera_position
from collector.sim.camera import FloorCamera
from collector.vision import MarkerDetector

Pose = tuple[float, float, float, float, float, float]  # camera x, y, z, yaw, pitch, roll as `render` gets them


class PrefetchingCamera:
    """A `FloorCamera` for a `SimTello` that renders the next step's frame ahead (see the module docstring)."""

    def __init__(self, camera: FloorCamera):
        self.camera = camera
        self.intrinsics = camera.intrinsics
        self._drone: Any = None
        self._owner: MarkerDetector | None = None  # the estimator's detector, which gets the markers found ahead
        self._twin: MarkerDetector | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._ahead: tuple[Pose, Future] | None = None
        self._last_call: float | None = None
        self.hits = self.misses = 0

    def attach(self, drone: Any, detector: MarkerDetector | None = None) -> None:
        """The SimTello whose frames this renders (its clock, settings and pose history), and the estimator's
        detector (None: render ahead only)."""
        self._drone, self._owner = drone, detector
        self._twin = detector.twin() if detector is not None else None
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="camera-ahead")

    def render(self, position: np.ndarray, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
        pose = (*(float(v) for v in np.asarray(position, float).reshape(3)), float(yaw_deg), float(pitch_deg),
                float(roll_deg))
        ahead, self._ahead = self._ahead, None
        image = None
        if ahead is not None:
            ready, markers = ahead[1].result()  # always: the noise draws stay in program order
            if ahead[0] == pose:
                image = ready
                if markers is not None and self._owner is not None:
                    self._owner.found_ahead(image, *markers)
                self.hits += 1
            else:
                self.misses += 1
        if image is None:
            image = self.camera.render(position, yaw_deg, pitch_deg, roll_deg)
        if self._drone is not None and self._pool is not None:
            self._render_next()
        return image

    def _render_next(self) -> None:
        """If the step after this one (as far from now as this one from the last) will want a frame whose pose
        is known now, start on it. SimTello.frame's arithmetic: the frame of time t is the camera's last tick
        `video_latency_s` before t."""
        d = self._drone
        now = getattr(d, "_t", None)  # SimTello.frame works from its physics time (a hair behind the clock)
        now = d.clock.now() if now is None else now
        last, self._last_call = self._last_call, now
        if last is None or not now > last:
            return
        period = 1.0 / d.settings.camera_rate_hz
        t_now = math.floor((now - d.settings.video_latency_s) / period + 1e-9) * period
        t_next = math.floor((now + (now - last) - d.settings.video_latency_s) / period + 1e-9) * period
        if not t_now < t_next <= now:
            return
        x, y, z, yaw, pitch, roll = d.true_pose_full(t_next)
        position = camera_position((x, y, max(z, 0.02)), yaw, pitch, roll, d.profile.camera_offset)
        pose = (*(float(v) for v in position), float(yaw), float(pitch), float(roll))
        self._ahead = (pose, self._pool.submit(self._work, position, yaw, pitch, roll))

    def _work(self, position: np.ndarray, yaw: float, pitch: float, roll: float) -> tuple[np.ndarray, tuple | None]:
        image = self.camera.render(position, yaw, pitch, roll)
        return image, (self._twin.detect_markers(image) if self._twin is not None else None)

    def close(self) -> None:
        if self._ahead is not None:
            self._ahead[1].result()
            self._ahead = None
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
