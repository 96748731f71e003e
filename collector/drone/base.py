"""The drone interface's data types (state, camera frame, profile) that every adapter shares.

The `Drone` port itself is in `collector.ports`; adapters are built by `collector.rig.make_drone`.

Frames and angles are those of `collector.frames` (its module docstring), so the simulator, the
camera renderer and the pose estimator agree:

- Room frame: metres, origin at a floor corner, x and y along the walls, z up.
- Body frame: x forward (the nose), y left, z up.
- yaw (true poses, camera, vision): degrees, 0 = nose along room +x, **positive clockwise seen
  from above** (like the Tello); pitch + nose up; roll + right side down.
- `send_rc(lr, fb, ud, yaw)`: Tello rc semantics, each -100..100 percent of the profile's maximum
  speed; lr + is right, fb + is forward, ud + is up, yaw + is clockwise (the yaw angle grows).
- `DroneState` carries what the Tello prints; its yaw is relative to the power-on heading (and
  drifts on a real Tello: use the camera for heading).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TOF_OUT_OF_RANGE = 6553  # what the Tello prints for `tof` when it sees no floor (docs/tello.md#state)
RC_LIMIT = 100
AUTO_LAND_S = 15.0  # a Tello in SDK mode lands after this long without a command


class DroneError(RuntimeError):
    """A drone command failed, or the drone refused it; the message says which and why."""


@dataclass(frozen=True)
class DroneState:
    """One state sample, as received (10 Hz on a Tello)."""

    time: float  # clock time when received (s)
    battery: int  # %
    tof_cm: int  # downward time-of-flight distance as printed; 6553 = out of range, ~10 on the ground
    height_cm: int  # barometric-ish height relative to take-off
    pitch: float  # deg, + nose up
    roll: float  # deg, + right side down
    yaw: float  # deg, + clockwise seen from above, relative to the power-on heading
    vgx: float  # cm/s (sim: body forward; real Tello: its own frame, see tello.py)
    vgy: float  # cm/s (sim: body right)
    vgz: float  # cm/s (sim: up)
    flying: bool

    def age(self, now: float) -> float:
        """Seconds since this sample was received: the staleness check every control loop needs."""
        return now - self.time

    @property
    def tof_valid(self) -> bool:
        return self.tof_cm != TOF_OUT_OF_RANGE


@dataclass(frozen=True)
class CameraFrame:
    image: np.ndarray  # grey uint8, (240, 320)
    time: float  # clock time at which the image was captured (s)


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole model without distortion. Default: Tello EDU downward camera, 320 x 240 grey.

    DJI publishes no calibration for it; fx = fy = 220 px gives a 72 x 57 degree field of view
    (about what the lens shows) so a 20 cm marker spans 59 px at 0.75 m and 23 px at 1.95 m.
    Calibrate the real camera and pass its numbers. cx, cy are in OpenCV's convention (pixel
    centres at integers), so the image centre is ((w - 1) / 2, (h - 1) / 2).
    """

    fx: float = 220.0
    fy: float = 220.0
    cx: float = 159.5
    cy: float = 119.5
    width: int = 320
    height: int = 240

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class DroneProfile:
    """What the planner and controller need to know about a drone. Defaults: Tello EDU, our choices.

    Speeds at rc 100 are those the simulator flies and a Tello in its normal (slow) speed mode
    roughly reaches; measure a real one before trusting them.
    """

    max_horizontal_speed: float = 1.0  # m/s at rc 100 (fb or lr)
    max_vertical_speed: float = 0.7  # m/s at rc 100 (ud)
    max_yaw_rate: float = 90.0  # deg/s at rc 100
    takeoff_height: float = 0.8  # m above the floor after `takeoff`
    hover_endurance_s: float = 780.0  # seconds of hover from 100 % (about 13 minutes)
    min_takeoff_battery: int = 10  # %; a Tello refuses to take off below this
    camera: CameraIntrinsics = CameraIntrinsics()  # the downward camera
    # Optical centre of the downward camera in the body frame (x forward, y left, z up), metres.
    camera_offset: tuple[float, float, float] = (0.03, 0.0, 0.0)

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the downward camera's images."""
        return self.camera.width, self.camera.height



TELLO = DroneProfile()


def clamp_rc(value: float, name: str) -> int:
    """One rc channel as the plain int djitellopy wants, clamped to -100..100; NaN is an error."""
    v = float(value)
    if not math.isfinite(v):
        raise DroneError(f"rc channel {name} must be a finite number, got {value!r}")
    return max(-RC_LIMIT, min(RC_LIMIT, int(round(v))))
