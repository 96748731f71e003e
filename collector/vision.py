"""Ground truth from the downward camera: ArUco floor markers -> drone x, y, yaw (+ ToF z).

Frames and angles (room, body, camera, markers) are those of `collector.frames`.

OpenCV 5 API (docs/libraries.md#opencv-aruco): `ArucoDetector`, `Board.matchImagePoints`, `solvePnP`.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import cv2
import numpy as np

from collector.drone.base import TOF_OUT_OF_RANGE, CameraIntrinsics
from collector.frames import (
    CAMERA_TO_BODY,
    body_to_room_rotation,
    pitch_roll_of_rotation,
    yaw_of_rotation,
)
from collector.grid import ArucoFloor, Marker


def marker_axes(marker: Marker) -> tuple[np.ndarray, np.ndarray]:
    """Room-frame unit vectors (right, up) of a printed marker's image."""
    a = math.radians(marker.yaw_deg)
    return np.array([math.cos(a), -math.sin(a)]), np.array([math.sin(a), math.cos(a)])


def marker_corners(marker: Marker, size: float) -> np.ndarray:
    """(4, 3) room corners in ArUco order: top-left, top-right, bottom-right, bottom-left, z = 0."""
    right, up = marker_axes(marker)
    c, h = np.array([marker.x, marker.y]), size / 2.0
    xy = [c - h * right + h * up, c + h * right + h * up, c + h * right - h * up, c - h * right - h * up]
    return np.array([[p[0], p[1], 0.0] for p in xy], dtype=np.float32)


def normalize_ids(ids: np.ndarray | None) -> np.ndarray:
    """Marker ids as a flat int array: OpenCV 5 gives (N,), 4.x gives (N, 1) or None."""
    if ids is None:
        return np.zeros(0, dtype=np.int32)
    return np.asarray(ids, dtype=np.int32).reshape(-1)


@dataclass(frozen=True)
class VisionFix:
    """Body pose in the room frame from one image."""

    x: float
    y: float
    z: float
    yaw_deg: float
    pitch_deg: float
    roll_deg: float
    n_markers: int
    reproj_px: float  # RMS reprojection error over all used corners
    marker_ids: tuple[int, ...]


# One adaptive-threshold pass (window 7 px) for the simulated camera (collector/sim/camera.py): its floor is
# evenly lit, and on 300 random poses over the 5x5 heights it finds every fix with the same error as two
# passes (x-y median 0.19 cm, p95 0.67 cm) for a third less detector time (1.1 against 1.7 ms a frame).
SIM_THRESHOLD_WINDOWS = (7, 7, 10)


_LAST_FOUND: tuple[np.ndarray, list[np.ndarray], np.ndarray] | None = None  # the latest `detect`'s image, markers


def markers_found_in(image: np.ndarray) -> tuple[list[np.ndarray], np.ndarray] | None:
    """(corners, ids) if the latest `MarkerDetector.detect` in this process searched this very image object, else
    None: the flight log outlines the markers the estimator used without searching the image again."""
    last = _LAST_FOUND
    return (last[1], last[2]) if last is not None and last[0] is image else None


class MarkerDetector:
    """Finds the floor markers in a grey image and solves one camera pose from all of them."""

    def __init__(self, aruco: ArucoFloor, intrinsics: CameraIntrinsics | None = None,
                 camera_offset: np.ndarray | tuple = (0.0, 0.0, 0.0), dist_coeffs: np.ndarray | None = None,
                 max_reproj_px: float = 2.0, threshold_windows: tuple[int, int, int] = (7, 17, 10)):
        """`threshold_windows` = (min, max, step) of the adaptive-threshold window sizes: each size is
        one pass over the image. OpenCV's default (3, 23, 10) makes three passes; two are enough for
        a 320 x 240 floor camera and cost 40 % less, which matters at 10 Hz inside a fast simulation.
        Widen it for uneven real lighting."""
        self._args = (aruco, intrinsics, camera_offset, dist_coeffs, max_reproj_px, threshold_windows)
        self._ahead: tuple[np.ndarray, list[np.ndarray], np.ndarray] | None = None
        self.intrinsics = intrinsics or CameraIntrinsics()
        self.camera_offset = np.asarray(camera_offset, float).reshape(3)
        self.k = self.intrinsics.matrix
        self.dist = np.zeros(5) if dist_coeffs is None else np.asarray(dist_coeffs, float)
        self.max_reproj_px = max_reproj_px
        self.dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, aruco.dictionary))
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # corners to ~0.1 px, not 1 px
        (params.adaptiveThreshWinSizeMin, params.adaptiveThreshWinSizeMax,
         params.adaptiveThreshWinSizeStep) = threshold_windows
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, params)
        ids = np.array([m.id for m in aruco.markers], dtype=np.int32)
        self.board = cv2.aruco.Board([marker_corners(m, aruco.marker_size) for m in aruco.markers],
                                     self.dictionary, ids)
        self.known_ids = set(ids.tolist())

    def twin(self) -> MarkerDetector:
        """A detector with the same settings (OpenCV's detector object is not shared between threads)."""
        return MarkerDetector(*self._args)

    def found_ahead(self, image: np.ndarray, corners: list[np.ndarray], ids: np.ndarray) -> None:
        """What `detect_markers` of a twin found in this very image (collector.sim.prefetch): the next call
        on this image object takes it instead of searching again."""
        self._ahead = (image, corners, ids)

    def detect_markers(self, image: np.ndarray) -> tuple[list[np.ndarray], np.ndarray]:
        """Corners and ids of the markers that belong to this floor."""
        ahead, self._ahead = self._ahead, None
        if ahead is not None and ahead[0] is image:
            return list(ahead[1]), ahead[2].copy()
        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        corners, ids, _ = self.detector.detectMarkers(image)
        ids = normalize_ids(ids)
        keep = [i for i, mid in enumerate(ids) if int(mid) in self.known_ids]
        # OpenCV decodes candidates in parallel threads, so the order it lists markers in depends on thread
        # scheduling; the pose (and so a seeded simulated flight) must not: sort by id, then position.
        keep.sort(key=lambda i: (int(ids[i]), *np.asarray(corners[i], float).reshape(-1).tolist()))
        return [corners[i] for i in keep], ids[keep]

    def detect(self, image: np.ndarray, attitude_hint: tuple[float, float] | None = None) -> VisionFix | None:
        """Pose of the body from every visible marker, or None if none seen or the fit is poor.

        `attitude_hint` (pitch_deg, roll_deg) from the IMU helps a lone marker: its four corners pin
        the tilt down only to a few degrees (a few cm of x-y at 1 m), so with a hint the tilt is
        taken from the IMU and only yaw and position from the marker.
        """
        if image is None or image.size == 0:
            return None
        corners, ids = self.detect_markers(image)
        global _LAST_FOUND
        _LAST_FOUND = (image, corners, ids)
        if len(ids) == 0:
            return None
        obj, img = self.board.matchImagePoints(corners, ids)
        obj, img = obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)
        # IPPE: closed form for planar targets; of its two mirror poses keep the better one.
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, self.k, self.dist, flags=cv2.SOLVEPNP_IPPE)
        if n == 0:
            return None
        best = int(np.argmin(np.asarray(errs, float).reshape(-1)))
        rvec, tvec = rvecs[best], tvecs[best]
        if len(ids) > 1:  # refine on all corners, starting from the closed-form answer
            _, rvec, tvec = cv2.solvePnP(obj, img, self.k, self.dist, rvec.copy(), tvec.copy(),
                                         useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
        elif attitude_hint is not None:
            rvec, tvec = self._with_attitude(rvec, tvec, obj, img, attitude_hint)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self.k, self.dist)
        reproj = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))
        if not math.isfinite(reproj) or reproj > self.max_reproj_px:
            return None
        body, r_body = self._body_pose(rvec, tvec)
        pitch, roll = pitch_roll_of_rotation(r_body)
        return VisionFix(float(body[0]), float(body[1]), float(body[2]), yaw_of_rotation(r_body), pitch, roll,
                         len(ids), reproj, tuple(int(i) for i in ids))

    def _body_pose(self, rvec: np.ndarray, tvec: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Body position and body-to-room rotation from a room-to-camera solvePnP answer."""
        r_room_to_cam, _ = cv2.Rodrigues(rvec)
        cam = -r_room_to_cam.T @ tvec.reshape(3)
        r_body = r_room_to_cam.T @ CAMERA_TO_BODY.T
        return cam - r_body @ self.camera_offset, r_body

    def _with_attitude(self, rvec: np.ndarray, tvec: np.ndarray, obj: np.ndarray, img: np.ndarray,
                       attitude: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """Keep the solved yaw, take pitch/roll from the IMU, re-solve the camera position (linear)."""
        yaw = yaw_of_rotation(self._body_pose(rvec, tvec)[1])
        r_cam_to_room = body_to_room_rotation(yaw, *attitude) @ CAMERA_TO_BODY
        rays = cv2.undistortPoints(img.reshape(-1, 1, 2), self.k, self.dist).reshape(-1, 2)
        d = (r_cam_to_room @ np.column_stack([rays, np.ones(len(rays))]).T).T
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        # Camera centre c closest to every corner's viewing ray: (I - d d^T)(c - X) = 0 for each.
        a = np.concatenate([np.eye(3) - np.outer(di, di) for di in d])
        b = np.concatenate([(np.eye(3) - np.outer(di, di)) @ xi for di, xi in zip(d, obj, strict=True)])
        cam = np.linalg.lstsq(a, b, rcond=None)[0]
        r_room_to_cam = r_cam_to_room.T
        return cv2.Rodrigues(r_room_to_cam)[0], -r_room_to_cam @ cam

class Source(enum.Flag):
    """Where the numbers of a Pose came from, and what was refused on the way."""

    NONE = 0
    VISION = enum.auto()          # x, y, yaw updated from a vision fix in this update
    TOF = enum.auto()             # z from the (tilt-corrected) ToF
    VISION_Z = enum.auto()        # z from vision (no usable ToF, or ToF disagreed)
    NO_MARKERS = enum.auto()      # image given but no usable fix in it
    TOF_REJECTED = enum.auto()    # 6553 / out of range
    TOF_DISAGREES = enum.auto()   # ToF and vision z differ by more than the threshold
    JUMP_REJECTED = enum.auto()   # fix implies an impossible speed since the last accepted one
    STALE_REJECTED = enum.auto()  # measurement too old (or older than the last accepted)
    LOST = enum.auto()            # no accepted fix for `lost_after_s`


@dataclass(frozen=True)
class Pose:
    t: float
    x: float
    y: float
    z: float
    yaw_deg: float
    valid: bool
    age: float  # seconds since the last accepted vision fix (inf before the first)
    n_markers: int
    source: Source


@dataclass(frozen=True)
class EstimatorConfig:
    max_speed_mps: float = 2.0     # faster than a Tello flies indoors
    jump_slack_m: float = 0.10     # allowed on top of speed * dt (vision noise, frame jitter)
    max_age_s: float = 0.3
    lost_after_s: float = 1.0
    tof_min_cm: float = 5.0
    tof_max_cm: float = 500.0
    tof_offset_m: float = 0.0      # body origin height above the ToF sensor
    tof_vision_max_diff_m: float = 0.15


class PoseEstimator:
    """Fuses vision x, y, yaw with ToF z. No clock inside: every call says what time it is."""

    def __init__(self, detector: MarkerDetector | None = None, config: EstimatorConfig | None = None):
        self.detector = detector
        self.config = config or EstimatorConfig()
        self._xyz = np.full(3, np.nan)
        self._yaw = math.nan
        self._fix_t = -math.inf  # measurement time of the last accepted vision fix
        self._n = 0
        self._flags = Source.NONE

    def tof_z(self, tof_cm: float | None, pitch_deg: float, roll_deg: float) -> float | None:
        """Body height from a ToF range, or None for a missing / out-of-range reading."""
        c = self.config
        if tof_cm is None or not math.isfinite(tof_cm) or tof_cm >= TOF_OUT_OF_RANGE:
            return None
        if not c.tof_min_cm <= tof_cm <= c.tof_max_cm:
            return None
        tilt = math.cos(math.radians(pitch_deg)) * math.cos(math.radians(roll_deg))
        return tof_cm / 100.0 * tilt + c.tof_offset_m

    def update(self, t: float, image_or_fix: np.ndarray | VisionFix | None, tof_cm: float | None = None,
               pitch_deg: float = 0.0, roll_deg: float = 0.0, measured_at: float | None = None) -> Pose:
        """Take one camera image (or a ready fix, or None) and a ToF reading measured at `measured_at`."""
        c, flags = self.config, Source.NONE
        measured_at = t if measured_at is None else measured_at
        if t - measured_at > c.max_age_s or measured_at < self._fix_t:
            self._flags = Source.STALE_REJECTED
            return self.pose(t)
        fix = image_or_fix
        if isinstance(image_or_fix, np.ndarray):
            if self.detector is None:
                raise ValueError("PoseEstimator got an image but has no detector")
            fix = self.detector.detect(image_or_fix, attitude_hint=(pitch_deg, roll_deg))
        accepted = None
        if fix is None:
            flags |= Source.NO_MARKERS if image_or_fix is not None else Source.NONE
        elif self._plausible(fix, measured_at):
            accepted = fix
            self._xyz[:2] = fix.x, fix.y
            self._yaw, self._fix_t, self._n = fix.yaw_deg, measured_at, fix.n_markers
            flags |= Source.VISION
        else:
            flags |= Source.JUMP_REJECTED
        z_tof = self.tof_z(tof_cm, pitch_deg, roll_deg)
        if tof_cm is not None and z_tof is None:
            flags |= Source.TOF_REJECTED
        if z_tof is not None and accepted is not None and abs(z_tof - accepted.z) > c.tof_vision_max_diff_m:
            flags |= Source.TOF_DISAGREES
            z_tof = None
        if z_tof is not None:
            self._xyz[2], flags = z_tof, flags | Source.TOF
        elif accepted is not None:
            self._xyz[2], flags = accepted.z, flags | Source.VISION_Z
        self._flags = flags
        return self.pose(t)

    def _plausible(self, fix: VisionFix, t: float) -> bool:
        if t - self._fix_t > self.config.lost_after_s:  # nothing to compare with: (re)acquire
            return True
        dist = math.hypot(fix.x - self._xyz[0], fix.y - self._xyz[1])
        return dist <= self.config.max_speed_mps * (t - self._fix_t) + self.config.jump_slack_m

    def pose(self, t: float) -> Pose:
        """The current estimate; `valid` turns False once no fix was accepted for `lost_after_s`."""
        age = t - self._fix_t
        valid = age <= self.config.lost_after_s
        flags = self._flags if valid else self._flags | Source.LOST
        x, y, z = (float(v) for v in self._xyz)
        return Pose(t, x, y, z, self._yaw, valid, age, self._n if valid else 0, flags)
