"""The real Tello (EDU, for its downward camera) over djitellopy 2.5.0, behind `base.Drone`.

djitellopy quirks handled here (docs/tello.md):
- It binds ("", 8889) and ("", 8890) itself, once per process, and accepts replies only from the
  exact host IP. An emulator on this host listens elsewhere: pass `command_port` and we set
  `tello.address = (host, command_port)` after construction.
- `rc` gets no reply; anything that does expect one must wait for it (a stray reply shifts every
  later answer), so commands with replies are serialised by a lock and sent with djitellopy's
  waiting calls only.
- `send_rc_control` type-checks: plain ints only (we round, clamp and cast).
- Its state thread dies for good on one undecodable packet and the last state then stays put:
  we note when the state dict last *changed* (djitellopy builds a new dict per packet) and report
  that as the sample's time, so `state().age(now)` shows staleness.
- Timeouts come back as strings, failed commands as TelloException, bad reads as ValueError: all
  become `DroneError`.

The Tello's vgx/vgy/vgz are passed through as printed (the SDK calls them cm/s in its own frame;
firmware is reported to send dm/s): do not control on them.
"""

from __future__ import annotations

import threading
from typing import Any

import cv2
import numpy as np

from collector.clock import Clock, WallClock
from collector.drone.base import TELLO, CameraFrame, DroneError, DroneProfile, DroneState, clamp_rc

KEEPALIVE_AFTER_S = 5.0  # well inside the Tello's 15 s auto-land
KEEPALIVE_TIMEOUT_S = 2  # djitellopy's default 7 s would stall the control loop
DOWNWARD_CAMERA = 1


class TelloDrone:
    """A Tello EDU over djitellopy, implementing the `collector.ports.Drone` port."""

    def __init__(self, host: str = "192.168.10.1", clock: Clock | None = None, command_port: int | None = None,
                 video: bool = True, profile: DroneProfile = TELLO, retry_count: int = 3):
        self.host, self.command_port, self.video = host, command_port, video
        self.clock = clock or WallClock()
        self.profile = profile
        self.retry_count = retry_count
        self._tello: Any = None
        self._frame_read: Any = None
        self._placeholder: Any = None  # djitellopy's initial black frame: not an image from the drone
        self._lock = threading.Lock()  # one command with a reply in flight at a time
        self._last_sent = -float("inf")
        self._seen_state: dict | None = None
        self._state_time = 0.0
        self._seen_frame: Any = None
        self._frame: CameraFrame | None = None
        self.keepalive_misses = 0

    # -- connection -----------------------------------------------------------------------------

    def connect(self) -> None:
        try:
            from djitellopy import Tello
        except ImportError as e:
            raise DroneError("djitellopy is not installed: pip install --no-deps djitellopy==2.5.0 av pillow") from e
        if self._tello is None:
            try:
                self._tello = Tello(self.host, retry_count=self.retry_count)
            except OSError as e:
                raise DroneError(f"cannot open the Tello UDP ports 8889/8890 (in use by another program?): {e}") from e
            if self.command_port is not None:
                self._tello.address = (self.host, int(self.command_port))
        self._call("connect", self._tello.connect)
        if self.video:
            self._call("downvision 1", self._tello.set_video_direction, DOWNWARD_CAMERA)
            self._call("streamon", self._tello.streamon)
            self._frame_read = self._call("video stream", self._tello.get_frame_read)
            self._placeholder = self._frame_read.frame

    def disconnect(self) -> None:
        """Lands if flying, stops the stream and releases djitellopy's hold on this host."""
        if self._tello is None:
            return
        tello, self._tello, self._frame_read = self._tello, None, None
        with self._lock:
            try:
                tello.end()
            except Exception as e:  # noqa: BLE001 - djitellopy raises anything here; report it as ours
                raise DroneError(f"disconnect: {e}") from e

    # -- flight ---------------------------------------------------------------------------------

    def takeoff(self) -> None:
        self._call("takeoff", self._require().takeoff)

    def land(self) -> None:
        self._call("land", self._require().land)

    def emergency(self) -> None:
        self._call("emergency", self._require().emergency)

    def send_rc(self, lr: int, fb: int, ud: int, yaw: int) -> None:
        rc = (clamp_rc(lr, "lr"), clamp_rc(fb, "fb"), clamp_rc(ud, "ud"), clamp_rc(yaw, "yaw"))
        tello = self._require()
        try:
            tello.send_rc_control(*rc)  # no reply, so no lock: it cannot shift anyone's answer
        except OSError as e:
            raise DroneError(f"rc {rc}: {e}") from e
        self._last_sent = self.clock.now()

    def keepalive(self) -> None:
        """Sends `battery?` if nothing went out for 5 s: works on every firmware (SDK 2.0 lacks
        `keepalive`) and has a reply, so it is sent the waiting way and consumes its answer.
        A lost reply is counted in `keepalive_misses`, not raised: one lost UDP packet must not
        abort a flight (stale state is what tells a dead link)."""
        if self._tello is None or self.clock.now() - self._last_sent <= KEEPALIVE_AFTER_S:
            return
        try:
            self._call("keepalive", self._tello.send_command_with_return, "battery?", KEEPALIVE_TIMEOUT_S)
        except DroneError:
            self.keepalive_misses += 1

    @property
    def is_flying(self) -> bool:
        return bool(self._tello is not None and self._tello.is_flying)

    # -- sensing --------------------------------------------------------------------------------

    def state(self) -> DroneState:
        raw = self._require().get_current_state()
        if not raw:
            raise DroneError("no state packet received from the Tello yet (is port 8890 reachable?)")
        if raw is not self._seen_state:  # a new packet: djitellopy replaces the dict each time
            self._seen_state, self._state_time = raw, self.clock.now()
        try:
            return DroneState(
                time=self._state_time, battery=int(raw["bat"]), tof_cm=int(raw["tof"]), height_cm=int(raw["h"]),
                pitch=float(raw["pitch"]), roll=float(raw["roll"]), yaw=float(raw["yaw"]),
                vgx=float(raw["vgx"]), vgy=float(raw["vgy"]), vgz=float(raw["vgz"]), flying=self.is_flying,
            )
        except (KeyError, TypeError, ValueError) as e:
            raise DroneError(f"bad Tello state packet {raw!r}: missing or non-numeric {e}") from e

    def frame(self) -> CameraFrame | None:
        """The newest decoded image, grey 320 x 240, stamped with the clock time it was first seen."""
        if self._frame_read is None:
            return None
        rgb = self._frame_read.frame
        if rgb is None or rgb is self._placeholder:
            return None
        if rgb is not self._seen_frame:
            self._seen_frame = rgb
            self._frame = CameraFrame(to_grey_320x240(rgb, self.profile.image_size), self.clock.now())
        return self._frame

    # -- internals ------------------------------------------------------------------------------

    def _require(self) -> Any:
        if self._tello is None:
            raise DroneError("not connected (call connect() first)")
        return self._tello

    def _call(self, what: str, fn, *args: Any) -> Any:
        from djitellopy import TelloException

        with self._lock:
            try:
                result = fn(*args)
            except (TelloException, ValueError, OSError) as e:
                raise DroneError(f"Tello {what} failed: {e}") from e
            self._last_sent = self.clock.now()
        if isinstance(result, str) and result.startswith("Aborting command"):
            raise DroneError(f"Tello {what}: {result}")
        return result


def to_grey_320x240(rgb: np.ndarray, size: tuple[int, int] = (320, 240)) -> np.ndarray:
    """djitellopy hands out RGB; the downward camera is grey 320 x 240 (resized if the stream differs)."""
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    if (grey.shape[1], grey.shape[0]) != tuple(size):
        grey = cv2.resize(grey, tuple(size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(grey, dtype=np.uint8)
