"""Frames and angles, and the conversions between them: one module, so the controller, the safety guard,
the simulator, the camera renderer and the pose estimator cannot drift apart.

- Room frame: metres, origin at a floor corner, x and y along the walls, z up (right-handed).
- Body frame: x forward (the nose), y left, z up (FLU), origin at the drone's centre.
- Angles follow the Tello state: `yaw_deg` 0 = body x along room +x, **positive = clockwise seen from
  above** (so yaw 90 faces room -y); `pitch_deg` positive = nose up; `roll_deg` positive = right side
  down. Body-to-room rotation: Rz(-yaw) @ Ry(-pitch) @ Rx(roll).
- Horizontal body vectors as the Tello's rc channels use them: (right, forward), i.e. (lr, fb). Body
  forward in the room is f = (cos yaw, -sin yaw), body right is r = (-sin yaw, -cos yaw).
- Camera frame (OpenCV): x right in the image, y down, z along the optical axis. The downward camera
  looks along body -z with image "up" = drone forward, so image right = drone right. Its optical centre
  sits at `camera_offset` (body frame) from the body origin.
- Markers: a marker with `yaw_deg` 0 lies with its image's top edge towards room +y and its right edge
  towards room +x; marker yaw is clockwise seen from above, like the drone's.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np

Angle = TypeVar("Angle", float, np.ndarray)

# Columns: the camera's x, y, z axes written in the body frame (x_cam = body right, y_cam = body back).
CAMERA_TO_BODY = np.array([[0.0, -1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def wrap_deg(angle: Angle) -> Angle:
    """Degrees mapped to [-180, 180) (a float or, element-wise, an array)."""
    return (angle + 180.0) % 360.0 - 180.0


def body_axes(yaw_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Room-frame unit vectors (forward, right) of the body's horizontal axes at this yaw."""
    h = math.radians(yaw_deg)
    c, s = math.cos(h), math.sin(h)
    return np.array([c, -s]), np.array([-s, -c])


def room_vector_to_body(ux: float, uy: float, yaw_deg: float) -> tuple[float, float]:
    """A room-frame horizontal vector (x, y) as (right, forward) = (lr, fb) in the body frame at this yaw."""
    h = math.radians(yaw_deg)
    c, s = math.cos(h), math.sin(h)
    return -ux * s - uy * c, ux * c - uy * s


def body_vector_to_room(right: float, forward: float, yaw_deg: float) -> tuple[float, float]:
    """Inverse of `room_vector_to_body`: a body (right, forward) = (lr, fb) vector as room (x, y)."""
    h = math.radians(yaw_deg)
    c, s = math.cos(h), math.sin(h)
    return forward * c - right * s, -forward * s - right * c


def body_to_room_rotation(yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0) -> np.ndarray:
    """3 x 3 rotation taking body-frame vectors to the room frame."""
    y, p, r = (math.radians(a) for a in (-yaw_deg, -pitch_deg, roll_deg))
    rz = np.array([[math.cos(y), -math.sin(y), 0.0], [math.sin(y), math.cos(y), 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[math.cos(p), 0.0, math.sin(p)], [0.0, 1.0, 0.0], [-math.sin(p), 0.0, math.cos(p)]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(r), -math.sin(r)], [0.0, math.sin(r), math.cos(r)]])
    return rz @ ry @ rx


def yaw_of_rotation(r_body_to_room: np.ndarray) -> float:
    """Tello yaw (clockwise from room +x, degrees in (-180, 180]) of a body-to-room rotation."""
    fwd = r_body_to_room[:, 0]
    return math.degrees(math.atan2(-fwd[1], fwd[0]))


def pitch_roll_of_rotation(r_body_to_room: np.ndarray) -> tuple[float, float]:
    """(pitch_deg, roll_deg) of a body-to-room rotation."""
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, r_body_to_room[2, 0]))))
    return pitch, math.degrees(math.atan2(r_body_to_room[2, 1], r_body_to_room[2, 2]))


def camera_position(body_xyz: np.ndarray, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0,
                    camera_offset: np.ndarray | tuple = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Room position of the camera's optical centre for a body pose."""
    r = body_to_room_rotation(yaw_deg, pitch_deg, roll_deg)
    return np.asarray(body_xyz, float) + r @ np.asarray(camera_offset, float)
