"""The ports the mission depends on: what a drone, a set of sensors, a recorder and a flight log must offer.

Every adapter (the simulator, the real Tello, UDP or serial sensors) implements these; `collector.rig`
builds them by name. The mission owns its loop: it polls the sensors between its own control steps
(`Mission._capture`), an adapter never calls back into the mission.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

    from collector.csi.frame import CsiFrame
    from collector.drone.base import CameraFrame, DroneProfile, DroneState
    from collector.grid import Grid, Target


@runtime_checkable
class Drone(Protocol):
    """What the mission needs from a drone. Every call may raise `DroneError`."""

    profile: DroneProfile

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def takeoff(self) -> None:
        """Blocks until the drone hovers at about `profile.takeoff_height`."""
        ...

    def land(self) -> None:
        """Blocks until the drone is on the floor."""
        ...

    def emergency(self) -> None:
        """Motors off at once, wherever the drone is."""
        ...

    def send_rc(self, lr: int, fb: int, ud: int, yaw: int) -> None: ...

    def state(self) -> DroneState: ...

    def frame(self) -> CameraFrame | None:
        """The latest downward camera image, or None when there is none (yet)."""
        ...

    def keepalive(self) -> None:
        """Call often (e.g. each control loop): sends something if nothing was sent lately."""
        ...

    @property
    def is_flying(self) -> bool: ...


@dataclass
class SensorStats:
    frames: int = 0  # unique frames received
    lost: int = 0  # sequence numbers never received (known once DONE says how many were sent)
    duplicates: int = 0
    reordered: int = 0  # arrived after a later sequence number
    bad: int = 0  # datagrams / lines from this sensor that did not parse
    sent: int | None = None  # as the sensor reported at the end (DONE), if it did
    start_resends: int = 0


@dataclass
class CaptureResult:
    capture_id: str
    frames: dict[int, list[CsiFrame]]  # per sensor id, sorted by seq
    stats: dict[int, SensorStats]
    complete: bool  # every sensor finished
    timed_out: list[int]  # sensors that did not finish
    not_started: list[int]  # sensors that never started (no acknowledgement)
    duration_s: float  # clock seconds from start_capture to stop_capture


@runtime_checkable
class Sensors(Protocol):
    """A set of CSI sensors the mission polls. The mission owns the loop; adapters never call back."""

    ids: tuple[int, ...]  # sensor ids, sorted

    def describe(self) -> list[dict]:
        """Per sensor, for meta.json: {"id", "position"?, "kind", "address", "simulated"}."""
        ...

    def check(self) -> dict[int, str | None]:
        """Preflight: None = healthy, else a one-line problem for that sensor."""
        ...

    def start_capture(self, capture_id: str, n: int, rate_hz: float) -> set[int]:
        """Start `n` frames at `rate_hz` on every sensor; returns the ids that started."""
        ...

    def poll(self) -> bool:
        """Take in what arrived; True once every started sensor finished. Never waits on the clock; an adapter
        may wait briefly in wall time once the last frame is due (the UDP client: up to 0.5 s for DONEs)."""
        ...

    def stop_capture(self) -> CaptureResult:
        """End the capture (stopping sensors still running) and return its frames and per-sensor stats."""
        ...

    def close(self) -> None: ...


class Recorder(Protocol):
    """Where the mission saves its captures and its status (`collector.recording.RunWriter`)."""

    def done_points(self) -> set[int]: ...

    def write_capture(self, target: Target, frames: list[CsiFrame], labels: dict[str, np.ndarray], *,
                      missing_sensors: list[int] = ..., attempt: int = ..., info: dict | None = ...) -> Any: ...

    def set_status(self, status: str, **fields: Any) -> None: ...

    def update(self, **fields: Any) -> None: ...


class FlightLogger(Protocol):
    """What the mission logs while it flies (`collector.flightlog.FlightLog`, Rerun)."""

    def log_setup(self, grid: Grid, targets: list[Target], done: set[int]) -> None: ...

    def log_event(self, t: float, text: str, level: str = ...) -> None: ...

    def log_pose(self, t: float, name: str, xyz: tuple[float, float, float], yaw_deg: float) -> None: ...

    def log_camera(self, t: float, image: np.ndarray) -> None: ...

    def log_series(self, t: float, series: dict[str, dict[str, float]]) -> None: ...

    def log_targets(self, t: float, targets: list[Target], done: set[int], current: int | None) -> None: ...

    def log_capture(self, t: float, point_id: int, amplitudes: dict[int, np.ndarray]) -> None: ...


class Estimator(Protocol):
    """The pose estimator the mission steers by (`collector.vision.PoseEstimator`)."""

    def update(self, t: float, image: np.ndarray | None, tof_cm: int | None, pitch: float = ...,
               roll: float = ...) -> Any: ...

    def tof_z(self, tof_cm: float | None, pitch_deg: float, roll_deg: float) -> float | None: ...
