"""A Tello EDU on the wire: SDK 2.0 over real UDP, driven by a `SimTello`, for stock djitellopy.

djitellopy 2.5.0 (and `collector.drone.tello.TelloDrone` on top of it) flies this emulator exactly
as it flies a drone: commands to `address` (an ephemeral port on 127.0.0.1, because djitellopy
binds 8889 itself: set `tello.address = emulator.address`), replies from that port to the sender,
state at 10 Hz (clock time) to the sender's IP on port 8890 once in SDK mode, H.264 video to
port 11111 after `streamon`. See docs/tello-emulator.md for every command, reply and limitation.

Threads: a receiver (rc and emergency act at once; rc never gets a reply), one worker that runs
every command with a reply in order (takeoff/land/moves block it, as on the drone), a state
sender and a video sender. The clock must be real time (`WallClock` or `SimClock(speed=...)`):
djitellopy times out on the wall clock, and a lockstep `SimClock` would either freeze or race.
"""

from __future__ import annotations

import logging
import math
import queue
import socket
import threading
import time
from fractions import Fraction

import numpy as np

from collector.clock import Clock
from collector.drone.base import DroneError
from collector.frames import body_axes, wrap_deg
from collector.sim.drone import SimTello

log = logging.getLogger(__name__)

STATE_FORMAT = ("pitch:%d;roll:%d;yaw:%d;vgx:%d;vgy:%d;vgz:%d;templ:%d;temph:%d;tof:%d;h:%d;bat:%d;"
                "baro:%.2f;time:%d;agx:%.2f;agy:%.2f;agz:%.2f;\r\n")
UDP_CHUNK = 1460  # the Tello splits its H.264 stream into datagrams of at most this many bytes
MOTION = {"up": (0, 0, 1), "down": (0, 0, -1), "forward": (1, 0, 0), "back": (-1, 0, 0),
          "right": (0, 1, 0), "left": (0, -1, 0)}  # body (forward, right, up) unit steps
NOT_SIMULATED = {"flip", "go", "curve", "jump", "motoron", "motoroff", "throwfly", "mon", "moff", "mdirection",
                 "wifi", "ap", "port", "setfps", "setbitrate", "setresolution", "reboot", "EXT"}
FORWARD_CAMERA_SIZE = (960, 720)  # not simulated: streamed as flat grey at the real size
BARO_BASE_M = 50.0  # the pad's barometric altitude (arbitrary, like the real one)


def h264_available() -> bool:
    """Whether this PyAV build can encode H.264 (libx264)."""
    try:
        import av

        av.codec.Codec("libx264", "w")
        return True
    except Exception:  # noqa: BLE001 - ImportError, or PyAV's own "unknown codec" error
        return False


class H264Encoder:
    """Grey images -> H.264 Annex-B access units; SPS/PPS precede every IDR (each `gop` frames),
    so a decoder that joins late (djitellopy's PyAV reader) starts within one GOP."""

    def __init__(self, width: int, height: int, fps: int = 30, gop: int = 15):
        import av

        self.size = (width, height)
        self._ctx = av.CodecContext.create("libx264", "w")
        self._ctx.width, self._ctx.height, self._ctx.pix_fmt = width, height, "yuv420p"
        self._ctx.time_base, self._ctx.framerate = Fraction(1, fps), Fraction(fps, 1)
        self._ctx.gop_size, self._ctx.max_b_frames = gop, 0
        self._ctx.options = {"preset": "ultrafast", "tune": "zerolatency"}
        self._pts = 0

    def encode(self, grey: np.ndarray) -> bytes:
        import av

        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(grey, np.uint8), format="gray")
        frame = frame.reformat(format="yuv420p")  # swscale maps full-range grey to video-range Y
        frame.pts, self._pts = self._pts, self._pts + 1
        return b"".join(bytes(p) for p in self._ctx.encode(frame))


def udp_chunks(data: bytes, size: int = UDP_CHUNK) -> list[bytes]:
    """The stream cut into datagrams of at most `size` bytes, in order."""
    return [data[i:i + size] for i in range(0, len(data), size)]


def format_state(st, templ: int, temph: int, baro_m: float, flight_time_s: int) -> str:
    """One state packet in the exact layout a Tello prints (and djitellopy parses).

    agx/agy/agz are gravity in the body frame in milli-g (level: 0, 0, -1000), as a still Tello shows."""
    p, r = math.radians(st.pitch), math.radians(st.roll)
    agx, agy, agz = 1000 * math.sin(p), -1000 * math.sin(r) * math.cos(p), -1000 * math.cos(r) * math.cos(p)
    return STATE_FORMAT % (st.pitch, st.roll, st.yaw, st.vgx, st.vgy, st.vgz, templ, temph, st.tof_cm,
                           st.height_cm, st.battery, baro_m, flight_time_s, agx, agy, agz)


class TelloEmulator:
    """Serves one simulated Tello over UDP until `stop()`. Use as a context manager or start/stop."""

    def __init__(self, drone: SimTello, clock: Clock, host: str = "127.0.0.1", command_port: int = 0,
                 state_port: int = 8890, video_port: int = 11111, video: bool = True, video_fps: int = 30,
                 reply_to_emergency: bool = True, serial: str = "0TQZEMULATOR01"):
        if not getattr(clock, "realtime", True):
            raise ValueError("TelloEmulator needs a real-time clock (WallClock or SimClock(speed=...)): with a "
                             "lockstep SimClock() time stands still between sleeps while djitellopy waits on wall time")
        self.drone, self.clock, self.host = drone, clock, host
        self.state_port, self.video_port, self.video_fps = state_port, video_port, video_fps
        self.reply_to_emergency, self.serial = reply_to_emergency, serial
        self.video = video and h264_available()
        if video and not self.video:
            log.warning("PyAV has no libx264 encoder: the Tello emulator streams no video")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, command_port))
        self._sock.settimeout(0.05)
        self._address: tuple[str, int] = self._sock.getsockname()[:2]
        self._video_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop = threading.Event()
        self._jobs: queue.Queue[tuple[str, tuple]] = queue.Queue()
        self._busy = threading.Event()  # a maneuver runs: rc from the client is ignored meanwhile
        self._threads: list[threading.Thread] = []
        self.sdk_mode, self.streaming = False, False
        self.client_ip: str | None = None
        self.downvision = 0  # power-on camera: the forward one
        self.speed_cm_s = 100.0
        self.received: list[str] = []  # every datagram's text, in order (for tests and debugging)
        self.last_command_time = -math.inf  # clock time the last datagram arrived
        self._flight_time = self._sdk_since = 0.0

    # -- lifecycle --------------------------------------------------------------------------------

    @property
    def address(self) -> tuple[str, int]:
        """Where to send commands: (host, command port)."""
        return self._address

    def start(self) -> TelloEmulator:
        workers = [self._receive_loop, self._work_loop, self._state_loop] + ([self._video_loop] if self.video else [])
        self._threads = [threading.Thread(target=w, name=f"tello-emu-{w.__name__}", daemon=True) for w in workers]
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self._sock.close()
        self._video_sock.close()

    def __enter__(self) -> TelloEmulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- commands ---------------------------------------------------------------------------------

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self._sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return  # closed by stop()
            try:
                text = data.decode("utf-8").strip()
            except UnicodeDecodeError:
                self._reply("error", addr)
                continue
            self.received.append(text)
            self.last_command_time = self.clock.now()
            words = text.split()
            if words and words[0] == "rc" and _rc_values(words) is not None:
                self._rc(_rc_values(words))  # valid rc: acted on at once, never answered
            elif text == "emergency":
                if self.sdk_mode:
                    self.drone.emergency()
                if self.reply_to_emergency:
                    self._reply("ok" if self.sdk_mode else "error", addr)
            else:
                self._jobs.put((text, addr))

    def _rc(self, rc: tuple[int, int, int, int]) -> None:
        if self.sdk_mode and not self._busy.is_set():
            self.drone.send_rc(*rc)

    def _work_loop(self) -> None:
        while not self._stop.is_set():
            try:
                text, addr = self._jobs.get(timeout=0.05)
            except queue.Empty:
                continue
            try:
                answer = self.execute(text, addr[0])
            except DroneError as e:
                log.debug("%r refused: %s", text, e)
                answer = "error"
            except Exception:  # noqa: BLE001 - a bug here must not kill the drone's command link
                log.exception("Tello emulator failed on %r", text)
                answer = "error"
            self._reply(answer, addr)

    def _reply(self, answer: str, addr: tuple) -> None:
        try:
            self._sock.sendto(answer.encode("utf-8"), addr)
        except OSError as e:
            log.debug("reply %r to %s lost: %s", answer, addr, e)

    def execute(self, text: str, client_ip: str = "127.0.0.1") -> str:
        """The reply to one command other than a valid rc (which has none); may block (takeoff, moves)."""
        words = text.split()
        if not words:
            return "error"
        name, args = words[0], words[1:]
        if name == "command" and not args:
            self.drone.connect()
            if not self.sdk_mode:
                self._sdk_since = self.clock.now()
            self.sdk_mode, self.client_ip = True, client_ip
            return "ok"
        if not self.sdk_mode:
            return "error"
        self.drone.keepalive()  # any command resets the 15 s auto-land timer
        if name.endswith("?") and not args:
            return self._query(name)
        if name == "rc":
            return "error"  # only malformed rc gets here
        if name in ("takeoff", "land", "streamon", "streamoff", "stop") and not args:
            return self._plain(name)
        if name in ("downvision", "speed") and len(args) == 1:
            return self._setting(name, args[0])
        if name in MOTION or name in ("cw", "ccw"):
            return self._maneuver(name, args)
        if name in NOT_SIMULATED:
            log.info("Tello emulator does not simulate %r", text)
        return "error"

    def _plain(self, name: str) -> str:
        if name == "takeoff":
            self.drone.takeoff()  # DroneError (low battery, already flying) -> "error"
        elif name == "land":
            if not self.drone.is_flying:
                return "error Motor stop"
            self.drone.land()
        elif name == "stop":
            if self.drone.is_flying:
                self.drone.send_rc(0, 0, 0, 0)
        else:
            self.streaming = name == "streamon"
        return "ok"

    def _setting(self, name: str, arg: str) -> str:
        try:
            value = float(arg) if name == "speed" else int(arg)
        except ValueError:
            return "error"
        if name == "speed" and 10 <= value <= 100:
            self.speed_cm_s = value
        elif name == "downvision" and value in (0, 1):
            self.downvision = int(value)
        else:
            return "error"
        return "ok"

    def _query(self, name: str) -> str:
        st = self.drone.state()
        templ, temph = self._temperatures()
        answers = {
            "battery?": str(st.battery), "speed?": f"{self.speed_cm_s:.1f}", "time?": f"{int(self._flight_time)}s",
            "height?": f"{st.height_cm // 10}dm", "temp?": f"{templ}~{temph}C",
            "attitude?": f"pitch:{st.pitch:.0f};roll:{st.roll:.0f};yaw:{st.yaw:.0f};",
            "baro?": f"{self._baro(st):.6f}", "tof?": f"{st.tof_cm * 10}mm", "wifi?": "90", "sdk?": "20",
            "sn?": self.serial,
        }
        return answers[name] + "\r\n" if name in answers else "error"

    # -- maneuvers (SDK distance commands, closed on the true pose like the Tello's flow sensor) --

    def _maneuver(self, name: str, args: list[str]) -> str:
        lo, hi = (1, 360) if name in ("cw", "ccw") else (20, 500)
        if len(args) != 1 or not args[0].lstrip("-").isdigit() or not lo <= int(args[0]) <= hi:
            return "error"
        if not self.drone.is_flying:
            return "error Motor stop"
        self._busy.set()
        try:
            ok = self._turn(int(args[0]) * (1 if name == "cw" else -1)) if name in ("cw", "ccw") \
                else self._fly(MOTION[name], int(args[0]) / 100.0)
        finally:
            self.drone.send_rc(0, 0, 0, 0)
            self._busy.clear()
        return "ok" if ok else "error Motor stop"

    def _fly(self, step: tuple[int, int, int], metres: float) -> bool:
        x, y, z, yaw = self.drone.true_pose_now()
        fwd, right = body_axes(yaw)
        target = np.array([x, y]) + metres * (step[0] * fwd + step[1] * right)
        target_z = z + metres * step[2]
        limit = min(100, int(self.speed_cm_s / (self.drone.profile.max_horizontal_speed * 100) * 100))
        t_end = self.clock.now() + metres / (self.speed_cm_s / 100) + 5.0
        while self.clock.now() < t_end and self.drone.is_flying and not self._stop.is_set():
            x, y, z, yaw = self.drone.true_pose_now()
            err = target - np.array([x, y])
            fwd, right = body_axes(yaw)
            e_fwd, e_right = err @ fwd, err @ right
            e_up = target_z - z
            speed = math.hypot(*self.drone.true_velocity_now())
            if math.hypot(e_fwd, e_right, e_up) < 0.04 and speed < 0.1:
                return True
            rc = [int(max(-limit, min(limit, 120 * e))) for e in (e_right, e_fwd, e_up)]
            self.drone.send_rc(rc[0], rc[1], rc[2], 0)
            self.clock.sleep(0.05)
        return False

    def _turn(self, degrees: float) -> bool:
        target = self.drone.true_pose_now()[3] + degrees
        t_end = self.clock.now() + abs(degrees) / self.drone.profile.max_yaw_rate + 5.0
        prev, prev_t = None, self.clock.now()
        while self.clock.now() < t_end and self.drone.is_flying and not self._stop.is_set():
            now = self.clock.now()
            err = wrap_deg(target - self.drone.true_pose_now()[3])
            rate = abs(err - prev) / max(now - prev_t, 1e-3) if prev is not None else math.inf
            if abs(err) < 2.0 and rate < 10.0:
                return True
            prev, prev_t = err, now
            self.drone.send_rc(0, 0, 0, int(max(-100, min(100, 2 * err))))
            self.clock.sleep(0.05)
        return False

    # -- state and video --------------------------------------------------------------------------

    def _temperatures(self) -> tuple[int, int]:
        """Warms up over minutes in SDK mode, like the real board (which lands itself near 90 C)."""
        rise = min(25.0, (self.clock.now() - self._sdk_since) / 20.0) if self.sdk_mode else 0.0
        return int(45 + rise), int(47 + rise)

    def _baro(self, st) -> float:
        return BARO_BASE_M + st.height_cm / 100.0

    def _state_loop(self) -> None:
        period = 1.0 / self.drone.settings.state_rate_hz
        last = self.clock.now()
        while not self._stop.is_set():
            self.clock.sleep(period)
            now = self.clock.now()
            if self.drone.is_flying:
                self._flight_time += now - last
            last = now
            if not self.sdk_mode or self.client_ip is None or self.drone.faults.stale_state:
                continue  # a stale SimTello looks, on the wire, like packets that stop
            st = self.drone.state()
            templ, temph = self._temperatures()
            line = format_state(st, templ, temph, self._baro(st), int(self._flight_time))
            try:
                self._sock.sendto(line.encode("ascii"), (self.client_ip, self.state_port))
            except OSError:
                if self._stop.is_set():
                    return

    def _video_loop(self) -> None:
        """Paced on the wall clock (a video link is), sampling the newest simulated camera image."""
        encoder: H264Encoder | None = None
        period = 1.0 / self.video_fps
        next_t = time.monotonic()
        while not self._stop.is_set():
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
            next_t = max(next_t, time.monotonic() - period)  # after a stall, do not burst
            if not (self.streaming and self.sdk_mode and self.client_ip):
                encoder = None  # a new stream starts with SPS/PPS + IDR
                continue
            image = self._camera_image()
            size = (image.shape[1], image.shape[0])
            if encoder is None or encoder.size != size:
                encoder = H264Encoder(*size, fps=self.video_fps)
            for chunk in udp_chunks(encoder.encode(image)):
                try:
                    self._video_sock.sendto(chunk, (self.client_ip, self.video_port))
                except OSError:
                    break

    def _camera_image(self) -> np.ndarray:
        if self.downvision == 0:
            w, h = FORWARD_CAMERA_SIZE
            return np.full((h, w), 128, np.uint8)
        frame = self.drone.frame()
        if frame is not None:
            return frame.image
        w, h = self.drone.profile.image_size
        return np.full((h, w), 128, np.uint8)


def _rc_values(words: list[str]) -> tuple[int, int, int, int] | None:
    """The four rc channels if `rc a b c d` is well formed (ints in -100..100), else None."""
    if len(words) != 5:
        return None
    try:
        values = tuple(int(w) for w in words[1:])
    except ValueError:
        return None
    return values if all(-100 <= v <= 100 for v in values) else None  # type: ignore[return-value]
