"""Real-Tello adapter against a tiny fake Tello over UDP on 127.0.0.1 (no video).

djitellopy binds 8889 (replies) and 8890 (state) itself, so the fake listens for commands on a
free high port (the adapter's `command_port`) and sends state to 127.0.0.1:8890.
"""

import socket
import threading
import time

import numpy as np
import pytest

pytest.importorskip("djitellopy")

from collector.clock import SimClock  # noqa: E402
from collector.drone.base import DroneError  # noqa: E402
from collector.drone.tello import TelloDrone, to_grey_320x240  # noqa: E402
from collector.ports import Drone  # noqa: E402
from collector.rig import make_drone  # noqa: E402

HOST = "127.0.0.1"  # djitellopy matches replies by exact IP: not "localhost"


class FakeTello:
    """Replies "ok" (or a canned answer) to commands, nothing to rc, and streams state at 20 Hz."""

    def __init__(self):
        self.cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cmd.bind((HOST, 0))
        self.cmd.settimeout(0.05)
        self.port = self.cmd.getsockname()[1]
        self.state_out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.received: list[str] = []
        self.answers = {"battery?": "87"}
        self.tof = 85
        self.streaming = threading.Event()
        self.streaming.set()
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._serve, self._stream)]
        for t in self.threads:
            t.start()

    def _serve(self):
        while not self.stop.is_set():
            try:
                data, addr = self.cmd.recvfrom(1024)
            except TimeoutError:
                continue
            text = data.decode()
            self.received.append(text)
            if not text.startswith("rc "):  # a real Tello never answers rc
                self.cmd.sendto(self.answers.get(text, "ok").encode(), addr)

    def _stream(self):
        while not self.stop.is_set():
            if self.streaming.is_set():
                line = (f"pitch:1;roll:-2;yaw:30;vgx:0;vgy:0;vgz:0;templ:60;temph:62;tof:{self.tof};h:80;bat:87;"
                        "baro:100.52;time:3;agx:1.00;agy:-2.00;agz:-999.00;\r\n")
                self.state_out.sendto(line.encode(), (HOST, 8890))
            time.sleep(0.05)

    def close(self):
        self.stop.set()
        for t in self.threads:
            t.join(1.0)
        self.cmd.close()
        self.state_out.close()


def _ports_free() -> bool:
    import djitellopy.tello as dt

    if dt.threads_initialized:  # this process already holds them
        return True
    for port in (8889, 8890):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind(("", port))
        except OSError:
            return False
        finally:
            s.close()
    return True


@pytest.fixture(scope="module")
def rig():
    if not _ports_free():
        pytest.skip("UDP port 8889 or 8890 is busy (another Tello program?)")
    fake = FakeTello()
    clock = SimClock()  # time moves only when the test says so
    drone = make_drone("tello", host=HOST, clock=clock, command_port=fake.port, video=False, retry_count=1)
    drone.connect()
    yield drone, fake, clock
    fake.answers.pop("land", None)
    drone.disconnect()
    fake.close()


def wait_for(cond, timeout=2.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return False


def test_connect_enters_sdk_mode_and_reads_state(rig):
    drone, fake, clock = rig
    assert isinstance(drone, TelloDrone) and isinstance(drone, Drone)
    assert fake.received[0] == "command"
    st = drone.state()
    assert (st.battery, st.tof_cm, st.height_cm, st.pitch, st.roll, st.yaw) == (87, 85, 80, 1.0, -2.0, 30.0)
    assert st.age(clock.now()) == 0.0 and not st.flying


def test_rc_is_clamped_plain_ints_without_reply_and_replies_stay_in_step(rig):
    drone, fake, clock = rig
    n = len(fake.received)
    drone.send_rc(12.6, np.int64(-250), 0, np.float32(5.0))  # djitellopy itself would reject these types
    assert wait_for(lambda: len(fake.received) > n)
    assert fake.received[n] == "rc 13 -100 0 5"
    drone.takeoff()  # its "ok" must be the takeoff's own answer, not shifted by the rc
    assert fake.received[-1] == "takeoff" and drone.is_flying
    with pytest.raises(DroneError, match="finite"):
        drone.send_rc(float("inf"), 0, 0, 0)


def test_keepalive_only_after_5_s_of_silence(rig):
    drone, fake, clock = rig
    n = len(fake.received)
    drone.send_rc(0, 0, 0, 0)
    assert wait_for(lambda: len(fake.received) > n)  # the rc is on its way asynchronously: let it land
    n = len(fake.received)
    clock.jump(4.0)
    drone.keepalive()
    time.sleep(0.15)
    assert len(fake.received) == n
    clock.jump(1.5)
    drone.keepalive()
    assert fake.received[-1] == "battery?" and drone.keepalive_misses == 0
    drone.keepalive()  # just sent: nothing more
    assert fake.received[-1] == "battery?" and len(fake.received) == n + 1


def test_state_age_grows_when_packets_stop_and_recovers(rig):
    drone, fake, clock = rig
    fake.streaming.clear()
    time.sleep(0.15)
    drone.state()
    clock.jump(3.0)
    assert drone.state().age(clock.now()) >= 3.0
    fake.tof = 120
    fake.streaming.set()
    assert wait_for(lambda: drone.state().tof_cm == 120)
    assert drone.state().age(clock.now()) == 0.0


def test_failed_command_is_a_drone_error_then_land_works(rig):
    drone, fake, clock = rig
    fake.answers["land"] = "error Motor stop"
    with pytest.raises(DroneError, match="land"):
        drone.land()
    fake.answers.pop("land")
    drone.land()
    assert not drone.is_flying and fake.received[-1] == "land"


def test_frames_are_grey_320x240_and_the_placeholder_is_not_a_frame():
    class Reader:
        frame = np.zeros((300, 400, 3), np.uint8)

    drone = TelloDrone(host=HOST, clock=SimClock(start=2.0), video=False)
    assert drone.frame() is None
    reader = Reader()
    drone._frame_read, drone._placeholder = reader, reader.frame
    assert drone.frame() is None
    rgb = np.zeros((720, 960, 3), np.uint8)
    rgb[..., 1] = 200
    reader.frame = rgb
    f = drone.frame()
    assert f.image.shape == (240, 320) and f.image.dtype == np.uint8 and f.time == 2.0
    assert int(f.image[0, 0]) == pytest.approx(0.587 * 200, abs=1)
    assert drone.frame() is f
    assert to_grey_320x240(np.full((240, 320), 7, np.uint8)).max() == 7


def test_commands_before_connect_fail_clearly():
    drone = TelloDrone(host=HOST, clock=SimClock())
    with pytest.raises(DroneError, match="not connected"):
        drone.send_rc(0, 0, 0, 0)
    with pytest.raises(DroneError, match="not connected"):
        drone.state()
