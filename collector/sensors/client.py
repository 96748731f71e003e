"""The host side of the sensor protocol (docs/sensor-protocol.md): one UDP socket for all sensors.

`SensorClient` implements the `Sensors` port (collector.ports) for real UDP sensors and for the
simulated ones (which are real UDP servers on 127.0.0.1). Datagrams are accepted only from the
configured sensor addresses (others are dropped and counted); the sender's address gives the frame
its sensor_id. A receiver thread parses each CSI datagram with the one-line parser and stamps
`host_time = clock.now()`. The caller owns the loop: with a lockstep SimClock, simulated time moves
only while the caller sleeps (or holds the drone) between `poll`s.

On a lockstep SimClock the client's socket is an attached endpoint of the clock (collector.clock): every
datagram from an attached sensor is reported handled once it is in the capture, and every wait (ACKs, DONEs,
STATUS) is the clock's `sync` barrier instead of a wall-clock timeout, so what a seeded simulated run records
does not depend on thread scheduling. Real sensors (any other clock, or sensors that are not attached
endpoints) keep the wall-clock ACK timeout and the DONE grace.

A streaming consumer (`localize live`) passes `on_frame`: every parsed frame goes to it as it
arrives, instead of into the capture's bookkeeping.
"""

from __future__ import annotations

import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

from collector.clock import Clock
from collector.csi.frame import CsiFrame
from collector.csi.parse import parse_line
from collector.ports import CaptureResult, SensorStats
from collector.sensors import protocol as p

FrameSink = Callable[[CsiFrame], None]


@dataclass
class _Capture:
    capture_id: str
    frames: dict[int, list[CsiFrame]]
    stats: dict[int, SensorStats]
    seen: dict[int, set[int]] = field(default_factory=dict)
    last_seq: dict[int, int] = field(default_factory=dict)
    done: dict[int, int] = field(default_factory=dict)
    acked: set[int] = field(default_factory=set)
    t_start: float = 0.0
    t_last: float = 0.0  # clock time the last frame is due
    graced: bool = False


class SensorClient:
    """UDP sensors behind the `Sensors` port. `info` adds per-sensor fields to `describe` (position, ...);
    `on_close` runs after the socket is closed (the simulated servers behind it)."""

    def __init__(self, sensors: dict[int, tuple[str, int]], clock: Clock, bind: tuple[str, int] = ("127.0.0.1", 0),
                 ack_timeout: float = 0.2, retries: int = 5, grace_wall_s: float = 0.5, *, kind: str = "udp",
                 simulated: bool = False, info: dict[int, dict] | None = None, on_frame: FrameSink | None = None,
                 on_close: Callable[[], None] | None = None):
        if not sensors:
            raise ValueError("SensorClient needs at least one sensor address")
        self.clock = clock
        self.ack_timeout = ack_timeout  # wall seconds: network round trips happen in real time
        self.retries = retries
        self.grace_wall_s = grace_wall_s
        self.kind, self.simulated, self._info = kind, simulated, info or {}
        self._batch = simulated  # CSIB datagrams (docs/sensor-protocol.md): our simulated sensors only
        self._on_frame_sink, self._on_close = on_frame, on_close
        self._addresses = {sid: (socket.gethostbyname(host), int(port)) for sid, (host, port) in sensors.items()}
        self.ids = tuple(sorted(self._addresses))
        self._by_addr = {addr: sid for sid, addr in self._addresses.items()}
        self.bad = self.duplicates = 0  # streaming: frames that did not parse / came twice
        self._recent_seq: dict[int, deque[int]] = {}
        self.unknown_dropped = 0
        self.stray_frames = 0  # CSI frames while no capture is active
        self.errors: list[tuple[int, str]] = []
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(bind)
        self._sock.settimeout(0.05)
        # lockstep: handshakes through the clock's barrier, not wall-clock waits
        self._lockstep = bool(getattr(clock, "lockstep", False))
        if self._lockstep:
            self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)  # a burst never overflows
            clock.attach(self.address)
        # every sensor an attached endpoint (the simulated ones): the barrier replaces the DONE grace
        self._handshake = self._lockstep and all(clock.attached(a) for a in self._addresses.values())
        self._lock = threading.Lock()
        self._acks: set[tuple[int, str, str]] = set()
        self._status: dict[int, p.Status] = {}
        self._event = threading.Condition(self._lock)
        self._capture: _Capture | None = None
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._receive, name="sensor-client", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    # -- receiving ---------------------------------------------------------------------------------

    def _receive(self) -> None:
        while not self._closed.is_set():
            try:
                data, addr = self._sock.recvfrom(p.MAX_DATAGRAM)
            except TimeoutError:
                continue
            except OSError:
                break
            sid = self._by_addr.get(addr[:2])
            if sid is None:
                with self._lock:
                    self.unknown_dropped += 1
                continue
            try:
                self._take(sid, data)
            finally:
                if self._lockstep and self.clock.attached(addr):
                    self.clock.handled(self.address)

    def _take(self, sid: int, data: bytes) -> None:
        if p.is_csi(data):
            self._on_frame(sid, data)
            return
        if self._batch and p.is_batch(data):
            try:
                lines, sent_at = p.decode_stamped_batch(data)
            except p.ProtocolError as exc:
                with self._lock:
                    self.errors.append((sid, str(exc)))
                return
            # A simulated sensor on the lockstep clock stamps the batch with the simulated time it sent it at,
            # which is when it reaches us in lockstep: the stamp holds even when the batch is read later.
            host_time = sent_at if sent_at is not None and self._lockstep else self.clock.now()
            for line in lines:
                self._on_frame(sid, line, host_time)
            return
        try:
            msg = p.decode(data)
        except p.ProtocolError as exc:
            with self._lock:
                self.errors.append((sid, str(exc)))
            return
        with self._event:
            if isinstance(msg, p.Ack):
                self._acks.add((sid, msg.command, msg.capture_id))
            elif isinstance(msg, p.Done) and self._capture and msg.capture_id == self._capture.capture_id:
                self._capture.done[sid] = msg.sent
            elif isinstance(msg, p.Status):
                self._status[sid] = msg
            elif isinstance(msg, p.Error):
                self.errors.append((sid, msg.reason))
            self._event.notify_all()

    def _on_frame(self, sid: int, data: bytes, host_time: float | None = None) -> None:
        try:
            frame = parse_line(data, sensor_id=sid, host_time=self.clock.now() if host_time is None else host_time)
        except Exception:  # noqa: BLE001 - a spoofed line must cost one frame (counted bad), never this thread
            frame = None
        if self._on_frame_sink is not None:
            self._stream(sid, frame)
            return
        with self._lock:
            cap = self._capture
            if cap is None:
                self.stray_frames += 1
                return
            st = cap.stats[sid]
            if frame is None:
                st.bad += 1
                return
            seq = frame.seq
            seen = cap.seen.get(sid)
            if seen is None:
                seen = cap.seen[sid] = set()
            elif seq in seen:
                st.duplicates += 1
                return
            last = cap.last_seq.get(sid)
            if last is None or seq > last:
                cap.last_seq[sid] = seq
            elif seq < last:
                st.reordered += 1
            seen.add(seq)
            st.frames += 1
            cap.frames[sid].append(frame)

    # -- commands ------------------------------------------------------------------------------------

    def _stream(self, sid: int, frame: CsiFrame | None) -> None:
        if frame is None:
            self.bad += 1
            return
        seen = self._recent_seq.setdefault(sid, deque(maxlen=256))
        if frame.seq in seen:
            self.duplicates += 1
            return
        seen.append(frame.seq)
        self._on_frame_sink(frame)

    # -- commands ------------------------------------------------------------------------------------

    def _send(self, sid: int, msg: p.Message) -> None:
        addr = self._addresses[sid]
        counted = self._lockstep and self.clock.post(addr)
        try:
            self._sock.sendto(p.encode(msg), addr)
        except OSError:  # unreachable sensor: shows up as a missing ACK
            if counted:
                self.clock.handled(addr)

    def _await_acks(self, msg: p.Start | p.Stop, sids: list[int]) -> tuple[set[int], dict[int, int]]:
        """Send msg to sids, re-sending to the silent ones; returns (acked, resends per sensor)."""
        command = "START" if isinstance(msg, p.Start) else "STOP"
        resends = dict.fromkeys(sids, 0)
        pending = set(sids)
        for attempt in range(self.retries + 1):
            for sid in pending:
                if attempt:
                    resends[sid] += 1
                self._send(sid, msg)
            self._sync()  # lockstep: the attached sensors have answered; the wall wait is for the others
            deadline = time.monotonic() + self.ack_timeout
            with self._event:
                while True:
                    pending = {s for s in pending if (s, command, msg.capture_id) not in self._acks}
                    left = deadline - time.monotonic()
                    if not pending or left <= 0:
                        break
                    self._event.wait(left)
            if not pending:
                break
        return set(sids) - pending, resends

    # -- the Sensors port ------------------------------------------------------------------------------

    def describe(self) -> list[dict]:
        return [{"id": sid, **self._info.get(sid, {}), "kind": self.kind, "simulated": self.simulated,
                 "address": "{}:{}".format(*self._addresses[sid])} for sid in self.ids]

    def check(self) -> dict[int, str | None]:
        return {sid: None if st is not None else "no answer to STATUS" for sid, st in self.status().items()}

    def start_capture(self, capture_id: str, n: int, rate_hz: float) -> set[int]:
        """START on every sensor; returns the sensors that acknowledged. Frames are collected from now on."""
        msg = p.Start(p.check_capture_id(capture_id), n, rate_hz, self._batch)
        p.encode(msg)  # validate before touching any state
        sids = list(self.ids)
        t_start = self.clock.now()
        with self._lock:
            self._capture = _Capture(capture_id, {s: [] for s in sids}, {s: SensorStats() for s in sids},
                                     t_start=t_start)
        acked, resends = self._await_acks(msg, sids)
        with self._lock:
            cap = self._capture
            for sid, k in resends.items():
                cap.stats[sid].start_resends = k
            cap.acked = acked
            cap.t_last = self.clock.now() + (n - 1) / rate_hz
        return acked

    def poll(self) -> bool:
        """True once every acknowledged sensor sent DONE. When the last frame is due, the DONEs are on the
        wire: the first such poll gives them up to `grace_wall_s` wall seconds (once per capture)."""
        cap = self._active()
        if self._handshake:  # the barrier: every DONE sent up to now has been handled
            if self.clock.now() < cap.t_last and cap.acked:
                return False  # a DONE follows the last frame: no barrier before that is due
            self._sync()
            return self._all_done(cap.acked)
        self._sync()
        if self._all_done(cap.acked):
            return True
        if not cap.graced and self.clock.now() >= cap.t_last:
            cap.graced = True
            self._wait_done(cap.acked, self.grace_wall_s)
            return self._all_done(cap.acked)
        return False

    def stop_capture(self) -> CaptureResult:
        cap = self._active()
        self._sync()
        # (stopped early, DONEs cannot come: no wait)
        if not self._handshake and not cap.graced and self.clock.now() >= cap.t_last:
            self._wait_done(cap.acked, self.grace_wall_s)
        with self._lock:
            self._capture = None
        if len(cap.done) < len(cap.acked):
            self._await_acks(p.Stop(cap.capture_id), list(self.ids))  # a sensor still running: stop it (best effort)
        for sid, st in cap.stats.items():
            st.sent = cap.done.get(sid)
            if st.sent is not None:
                st.lost = max(0, st.sent - st.frames)
            elif cap.seen.get(sid):
                st.lost = max(cap.seen[sid]) - min(cap.seen[sid]) + 1 - st.frames
        for frames in cap.frames.values():
            frames.sort(key=lambda f: f.seq)
        timed_out = [s for s in self.ids if s not in cap.done]
        return CaptureResult(cap.capture_id, cap.frames, cap.stats, not timed_out, timed_out,
                             [s for s in self.ids if s not in cap.acked], self.clock.now() - cap.t_start)

    def _active(self) -> _Capture:
        cap = self._capture
        if cap is None:
            raise RuntimeError("SensorClient: no capture running (call start_capture first)")
        return cap

    def _wait_done(self, sids: set[int], wall_s: float) -> None:
        deadline = time.monotonic() + wall_s
        with self._event:
            while not self._all_done(sids, locked=True) and time.monotonic() < deadline:
                self._event.wait(max(0.0, deadline - time.monotonic()))

    def _all_done(self, sids: set[int], locked: bool = False) -> bool:
        if not locked:
            with self._lock:
                return self._all_done(sids, locked=True)
        return self._capture is not None and bool(sids) and all(s in self._capture.done for s in sids)

    def status(self, timeout: float | None = None) -> dict[int, p.Status | None]:
        """Ask every sensor for its state; None for those that did not answer in time (wall seconds)."""
        with self._lock:
            self._status.clear()
        for sid in self.ids:
            self._send(sid, p.StatusRequest())
        self._sync()
        deadline = time.monotonic() + (self.ack_timeout if timeout is None else timeout)
        with self._event:
            while len(self._status) < len(self.ids) and time.monotonic() < deadline:
                self._event.wait(max(0.0, deadline - time.monotonic()))
            return {sid: self._status.get(sid) for sid in self.ids}

    def _sync(self) -> None:
        if self._lockstep:
            self.clock.sync()

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=2.0)
        if self._lockstep:
            self.clock.detach(self.address)
        self._sock.close()
        if self._on_close is not None:
            self._on_close()

    def __enter__(self) -> SensorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
