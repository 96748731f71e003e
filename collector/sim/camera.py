"""Simulated Tello downward camera: what a pinhole camera sees of the ArUco floor.

Frames and angle conventions are those of `collector.vision` (its module docstring): yaw 0 = drone
forward along room +x, yaw positive clockwise seen from above, image "up" = drone forward.

Rendering warps each printed marker tile (black marker plus a one-cell white quiet border) into
its bounding box of the image with the floor-to-image homography; the rest of the floor is a
uniform mid-grey. Tiles come from a small mip pyramid so a far marker is drawn from a tile near
its on-screen size: `warpPerspective` samples and does not average, so a big tile would alias.
Then optics blur and sensor noise. About 1 ms per 320 x 240 frame with ~16 markers in view.
"""

from __future__ import annotations

import cv2
import numpy as np

from collector.drone.base import CameraIntrinsics
from collector.frames import CAMERA_TO_BODY, body_to_room_rotation
from collector.grid import ArucoFloor
from collector.vision import marker_axes

__all__ = ["CameraIntrinsics", "FloorCamera"]

MARKER_CELLS = 6   # a 4x4 dictionary marker is 4 data cells plus a 1-cell black border each side
QUIET_CELLS = 1    # white paper around the black square, in cells
MIP_PX_PER_CELL = (32, 16, 8, 4, 2)
NEAR_PLANE_M = 0.05


class FloorCamera:
    """Renders grey 8-bit frames of the marker floor from a camera pose in the room frame."""

    def __init__(self, aruco: ArucoFloor, intrinsics: CameraIntrinsics | None = None, seed: int = 0,
                 noise_std: float = 3.0, blur: float = 0.6, floor_grey: int = 120, paper_white: int = 230,
                 ink_black: int = 25):
        self.aruco = aruco
        self.intrinsics = intrinsics or CameraIntrinsics()
        self.k = self.intrinsics.matrix
        self.blur, self.floor_grey = blur, floor_grey
        self.rng = np.random.default_rng(seed)
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, aruco.dictionary))
        self._tiles: list[list[np.ndarray]] = []  # per marker, one tile per MIP_PX_PER_CELL level
        for m in aruco.markers:
            big = MIP_PX_PER_CELL[0]
            code = cv2.aruco.generateImageMarker(dictionary, m.id, MARKER_CELLS * big)
            tile = cv2.copyMakeBorder(code, *[QUIET_CELLS * big] * 4, cv2.BORDER_CONSTANT, value=255)
            tile = (ink_black + tile.astype(np.float32) * ((paper_white - ink_black) / 255.0)).astype(np.uint8)
            side = (MARKER_CELLS + 2 * QUIET_CELLS)
            self._tiles.append([cv2.resize(tile, (side * p, side * p), interpolation=cv2.INTER_AREA)
                                for p in MIP_PX_PER_CELL])
        self._tile_side_m = side_m = aruco.marker_size * (MARKER_CELLS + 2 * QUIET_CELLS) / MARKER_CELLS
        # Per marker: tile corners on the floor (N, 4, 3 homogeneous) and the map from unit tile
        # coordinates (0..1 along the printed image's right and down) to the floor.
        self._corners = np.empty((len(aruco.markers), 4, 3))
        self._unit_to_floor = np.empty((len(aruco.markers), 3, 3))
        for i, m in enumerate(aruco.markers):
            right, up = marker_axes(m)
            top_left = np.array([m.x, m.y]) + side_m / 2 * (up - right)
            self._unit_to_floor[i] = [[right[0] * side_m, -up[0] * side_m, top_left[0]],
                                      [right[1] * side_m, -up[1] * side_m, top_left[1]], [0.0, 0.0, 1.0]]
            self._corners[i] = (self._unit_to_floor[i] @ np.array([[0, 1, 1, 0], [0, 0, 1, 1], [1, 1, 1, 1]])).T
        # Per marker and tile level: tile pixels -> floor. Tile pixel (u, v) has its centre at unit coordinates
        # ((u, v) + 0.5) / n, n the tile's side in pixels.
        self._mip = np.array(MIP_PX_PER_CELL, float)
        side_px = [(MARKER_CELLS + 2 * QUIET_CELLS) * p for p in MIP_PX_PER_CELL]  # the tiles' sides
        pixel_to_unit = np.array([[[1.0 / n, 0.0, 0.5 / n], [0.0, 1.0 / n, 0.5 / n], [0.0, 0.0, 1.0]] for n in side_px])
        self._unit_to_pixel = self._unit_to_floor[:, None] @ pixel_to_unit[None]  # (markers, levels, 3, 3)
        h, w = self.intrinsics.height, self.intrinsics.width
        # A noise bank taller than one frame: each frame takes a random window (cheap, reproducible).
        self._noise = np.rint(self.rng.normal(0.0, noise_std, (4 * h, w))).astype(np.int16)

    def room_to_camera(self, position: np.ndarray, yaw_deg: float, pitch_deg: float = 0.0,
                       roll_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) with p_cam = R @ p_room + t, for a camera at `position` on a drone at this attitude."""
        r = (body_to_room_rotation(yaw_deg, pitch_deg, roll_deg) @ CAMERA_TO_BODY).T
        return r, -r @ np.asarray(position, float).reshape(3)

    def render(self, position: np.ndarray, yaw_deg: float, pitch_deg: float = 0.0,
               roll_deg: float = 0.0) -> np.ndarray:
        """One frame, uint8 (height, width), camera optical centre at `position` (room frame)."""
        intr = self.intrinsics
        w, h = intr.width, intr.height
        image = np.full((h, w), self.floor_grey, np.uint8)
        r, t = self.room_to_camera(position, yaw_deg, pitch_deg, roll_deg)
        floor_to_cam = np.column_stack([r[:, 0], r[:, 1], t])  # floor (x, y, 1) -> camera ray
        rays = self._corners @ floor_to_cam.T  # (N, 4, 3) camera-frame rays to tile corners
        in_front = np.all(rays[:, :, 2] > NEAR_PLANE_M, axis=1)
        px = (rays[:, :, :2] * self.k[[0, 1], [0, 1]]) / np.maximum(rays[:, :, 2:], NEAR_PLANE_M) + self.k[:2, 2]
        lo, hi = np.floor(px.min(axis=1)).astype(int), np.ceil(px.max(axis=1)).astype(int) + 1
        lo, hi = np.maximum(lo, 0), np.minimum(hi, [w, h])
        visible = np.flatnonzero(in_front & np.all(lo < hi, axis=1))
        cells = MARKER_CELLS + 2 * QUIET_CELLS
        screen_px_per_cell = np.linalg.norm(px[visible] - np.roll(px[visible], 1, axis=1), axis=2).max(axis=1) / cells
        # The smallest tile still at least as fine as the screen: less aliasing, less work.
        levels = np.maximum((self._mip[None, :] >= screen_px_per_cell[:, None]).sum(axis=1) - 1, 0)
        # Every visible tile's homography (tile pixel -> its box of the image) in one batch of 3 x 3 products.
        homographies = (self.k @ floor_to_cam) @ self._unit_to_pixel[visible, levels]
        homographies[:, :2] -= lo[visible][:, :, None] * homographies[:, 2:3]  # shift to the box's corner
        for i, level, homography in zip(visible.tolist(), levels.tolist(), homographies, strict=True):
            (x0, y0), (x1, y1) = lo[i], hi[i]
            cv2.warpPerspective(self._tiles[i][level], homography, (int(x1 - x0), int(y1 - y0)),
                                dst=image[y0:y1, x0:x1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
        if self.blur > 0:
            image = cv2.GaussianBlur(image, (0, 0), self.blur)
        row = int(self.rng.integers(0, self._noise.shape[0] - h))
        return cv2.add(image, self._noise[row:row + h], dtype=cv2.CV_8U)
