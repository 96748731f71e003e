"""The host side of the sensor protocol: one UDP socket for all sensors.

Datagrams are accepted only from the configured sensor addresses (others are dropped and counted); the
sender's address gives the frame its sensor_id. A receiver thread parses each CSI datagram with the
one-line parser and stamps `host_time = clock.now()`. With a lockstep SimClock, simulated time moves only
while someone calls `clock.sleep`, so `capture` sleeps in small steps through an injectable `step`
callback (the mission passes one that also holds the drone).
"""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from collector.clock import Clock
from collector.csi.frame import CsiFrame
from collector.csi.parse import parse_line
from collector.sensors import protocol as p


@dataclass
class SensorStats:
    frames: int = 0  # unique frames received
    lost: int = 0  # sequence numbers never received (known once DONE says how many were sent)
    duplicates: int = 0
    reordered: int = 0  # arrived after a later sequence number
    bad: int = 0  # datagrams from this sensor that did not parse
    sent: int | None = None  # from DONE
    start_resends: int = 0


@dataclass
class CaptureResult:
    capture_id: str
    frames: dict[int, list[CsiFrame]]
    stats: dict[int, SensorStats]
    complete: bool  # every sensor sent DONE
    timed_out: list[int]  # sensors without DONE
    unacked: list[int]  # sensors that never acknowledged START
    elapsed: float  # clock seconds


@dataclass
class _Capture:
    capture_id: str
    frames: dict[int, list[CsiFrame]]
    stats: dict[int, SensorStats]
    seen: dict[int, set[int]] = field(default_factory=dict)
    last_seq: dict[int, int] = field(default_factory=dict)
    done: dict[int, int] = field(default_factory=dict)


class SensorClient:
    def __init__(self, sensors: dict[int, tuple[str, int]], clock: Clock, bind: tuple[str, int] = ("127.0.0.1", 0),
                 ack_timeout: float = 0.2, retries: int = 5):
        if not sensors:
            raise ValueError("SensorClient needs at least one sensor address")
        self.clock = clock
        self.ack_timeout = ack_timeout  # wall seconds: network round trips happen in real time
        self.retries = retries
        self.sensors = {sid: (socket.gethostbyname(host), int(port)) for sid, (host, port) in sensors.items()}
        self._by_addr = {addr: sid for sid, addr in self.sensors.items()}
        self.unknown_dropped = 0
        self.stray_frames = 0  # CSI frames while no capture is active
        self.errors: list[tuple[int, str]] = []
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind(bind)
        self._sock.settimeout(0.05)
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
            if p.is_csi(data):
                self._on_frame(sid, data)
                continue
            try:
                msg = p.decode(data)
            except p.ProtocolError as exc:
                with self._lock:
                    self.errors.append((sid, str(exc)))
                continue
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

    def _on_frame(self, sid: int, data: bytes) -> None:
        frame = parse_line(data, sensor_id=sid, host_time=self.clock.now())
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

    def _send(self, sid: int, msg: p.Message) -> None:
        try:
            self._sock.sendto(p.encode(msg), self.sensors[sid])
        except OSError:
            pass  # unreachable sensor: shows up as a missing ACK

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

    def start(self, capture_id: str, n: int, rate: float) -> set[int]:
        """START on every sensor; returns the sensors that acknowledged. Frames are collected from now on."""
        msg = p.Start(p.check_capture_id(capture_id), n, rate)
        p.encode(msg)  # validate before touching any state
        sids = sorted(self.sensors)
        with self._lock:
            self._capture = _Capture(capture_id, {s: [] for s in sids}, {s: SensorStats() for s in sids})
        acked, resends = self._await_acks(msg, sids)
        with self._lock:
            for sid, k in resends.items():
                self._capture.stats[sid].start_resends = k
        return acked

    def stop(self, capture_id: str) -> set[int]:
        return self._await_acks(p.Stop(p.check_capture_id(capture_id)), sorted(self.sensors))[0]

    def capture(self, capture_id: str, n: int, rate: float, timeout_s: float,
                sleep: Callable[[float], None] | None = None, step: Callable[[float], None] | None = None,
                grace_wall_s: float = 0.5) -> CaptureResult:
        """START, then collect until every sensor sent DONE or `timeout_s` of clock time passed.

        `step(dt)` (default `sleep`, default `clock.sleep`) is called with dt = 1 / rate between checks.
        After the clock timeout, waits up to `grace_wall_s` wall seconds for DONEs already on the wire.
        """
        step = step or sleep or self.clock.sleep
        t_start = self.clock.now()
        acked = self.start(capture_id, n, rate)
        dt = 1.0 / rate
        t_last = self.clock.now() + (n - 1) * dt  # when the last frame is due
        graced = False
        while not self._all_done(acked) and self.clock.now() - t_start < timeout_s:
            if not graced and self.clock.now() >= t_last:
                graced = True  # all frames due: the DONEs are on the wire, give them wall time once
                self._wait_done(acked, grace_wall_s)
                continue
            step(dt)
        if not graced:
            self._wait_done(acked, grace_wall_s)
        with self._lock:
            cap, self._capture = self._capture, None
        if len(cap.done) < len(acked):
            self.stop(capture_id)  # a sensor still running: tell it to stop (best effort)
        for sid, st in cap.stats.items():
            st.sent = cap.done.get(sid)
            if st.sent is not None:
                st.lost = max(0, st.sent - st.frames)
            elif cap.seen.get(sid):
                st.lost = max(cap.seen[sid]) - min(cap.seen[sid]) + 1 - st.frames
        for frames in cap.frames.values():
            frames.sort(key=lambda f: f.seq)
        timed_out = sorted(s for s in self.sensors if s not in cap.done)
        return CaptureResult(capture_id, cap.frames, cap.stats, not timed_out, timed_out,
                             sorted(set(self.sensors) - acked), self.clock.now() - t_start)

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
        for sid in self.sensors:
            self._send(sid, p.StatusRequest())
        deadline = time.monotonic() + (self.ack_timeout if timeout is None else timeout)
        with self._event:
            while len(self._status) < len(self.sensors) and time.monotonic() < deadline:
                self._event.wait(max(0.0, deadline - time.monotonic()))
            return {sid: self._status.get(sid) for sid in self.sensors}

    def close(self) -> None:
        self._closed.set()
        self._thread.join(timeout=2.0)
        self._sock.close()

    def __enter__(self) -> SensorClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
