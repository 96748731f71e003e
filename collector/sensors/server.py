"""A simulated CSI sensor: a real UDP server thread speaking the sensor protocol.

On START it becomes a participant of the clock (so a lockstep SimClock waits for its frames), produces
frame k at t0 + k / rate from `frame_source(seq, t)`, sends each as one esp-radar line, then DONE, and
leaves the clock. `loss` drops a frame on the wire (the sequence number still counts, as on a real
radio). A `fault` object may rewrite what goes out: `fault.outgoing(payload, seq) -> list[bytes]`
(empty: drop, two: duplicate, ...); every frame passes through `_send_frame`.

On a lockstep SimClock the server's socket is an attached endpoint of the clock: it posts every datagram
it sends and reports every one it has handled, so the clock's barrier knows when nothing is in flight.
"""

from __future__ import annotations

import random
import socket
import threading
from collections.abc import Callable
from typing import Any

from collector.clock import Clock
from collector.csi.frame import ESP_RADAR, CsiFrame
from collector.csi.write import format_line
from collector.sensors import protocol as p

FrameSource = Callable[[int, float], CsiFrame]
BatchSource = Callable[[list[int], list[float]], list[CsiFrame]]


class SensorServer:
    def __init__(self, sensor_id: int, frame_source: FrameSource, clock: Clock, host: str = "127.0.0.1",
                 port: int = 0, loss: float = 0.0, seed: int = 0, fault: Any = None,
                 batch_source: BatchSource | None = None):
        if not 0.0 <= loss <= 1.0:
            raise ValueError(f"loss must be within [0, 1], got {loss}")
        self.sensor_id = sensor_id
        self.frame_source = frame_source
        self.batch_source = batch_source  # optional: (seqs, times) -> frames, one call for many due frames
        self.clock = clock
        self.loss = loss
        self.fault = fault
        self._rng = random.Random(seed)
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((host, port))
        self._sock.settimeout(0.05)
        self._ledger = getattr(clock, "lockstep", False)
        if self._ledger:
            clock.attach(self.address)
        self._closed = threading.Event()
        self._lock = threading.Lock()
        self._seq = 0  # like a real sensor: counts every frame since boot
        self._capture: tuple[str, threading.Event, threading.Thread] | None = None
        self._sent = 0
        self.dropped = 0
        self.sent_datagrams = 0
        self._thread = threading.Thread(target=self._serve, name=f"sensor-{sensor_id}", daemon=True)
        self._thread.start()

    @property
    def address(self) -> tuple[str, int]:
        return self._sock.getsockname()

    def _reply(self, msg: p.Message, addr: tuple[str, int]) -> None:
        self._sendto(p.encode(msg), addr)

    def _sendto(self, payload: bytes, addr: tuple[str, int]) -> bool:
        counted = self._ledger and self.clock.post(addr)
        try:
            self._sock.sendto(payload, addr)
            return True
        except OSError:  # closed or unreachable: UDP gives no guarantee anyway
            if counted:
                self.clock.handled(addr)
            return False

    def _serve(self) -> None:
        while not self._closed.is_set():
            try:
                data, addr = self._sock.recvfrom(p.MAX_DATAGRAM)
            except TimeoutError:
                continue
            except OSError:
                break
            counted = self._ledger and self.clock.attached(addr)
            if counted:
                self.clock.wait_posted(self.address)
            try:
                self._handle(data, addr)
            finally:
                if counted:
                    self.clock.handled(self.address)

    def _handle(self, data: bytes, addr: tuple[str, int]) -> None:
        try:
            msg = p.decode(data)
        except p.ProtocolError as exc:
            self._reply(p.Error(str(exc)), addr)
            return
        if isinstance(msg, p.Start):
            self._start(msg, addr)
            self._reply(p.Ack("START", msg.capture_id), addr)
        elif isinstance(msg, p.Stop):
            self._stop(msg.capture_id)
            self._reply(p.Ack("STOP", msg.capture_id), addr)
        elif isinstance(msg, p.StatusRequest):
            with self._lock:
                busy = self._capture is not None and self._capture[2].is_alive()
                cid = self._capture[0] if self._capture else None
                self._reply(p.Status(self.sensor_id, "capturing" if busy else "idle", cid, self._sent), addr)

    def _start(self, msg: p.Start, addr: tuple[str, int]) -> None:
        with self._lock:
            if self._capture is not None and self._capture[0] == msg.capture_id:
                return  # a re-sent START: already running (or done), just ACK again
        self._stop(None)
        # Join the clock here, before the ACK, so no simulated time passes unseen by this capture.
        token = self.clock.join() if hasattr(self.clock, "join") else None
        t0 = self.clock.now()
        stop = threading.Event()
        worker = threading.Thread(target=self._run, args=(msg, addr, token, t0, stop), daemon=True,
                                  name=f"sensor-{self.sensor_id}-{msg.capture_id}")
        with self._lock:
            self._capture = (msg.capture_id, stop, worker)
            self._sent = 0
        worker.start()

    def _stop(self, capture_id: str | None) -> None:
        with self._lock:
            current = self._capture
        if current is None or (capture_id is not None and current[0] != capture_id):
            return
        current[1].set()
        if current[2] is not threading.current_thread():
            current[2].join(timeout=2.0)

    def _run(self, msg: p.Start, addr: tuple[str, int], token: int | None, t0: float, stop: threading.Event) -> None:
        """Frame k is due at t0 + k / rate. Each wake-up sends every frame already due, computed in one
        batch when the source can (a lockstep clock jumps a whole control period at a time)."""
        try:
            k, n, rate = 0, msg.n_frames, msg.rate_hz
            while k < n:
                t = t0 + k / rate
                if token is not None:
                    if not self.clock.wait_until(t, token, stop):
                        break
                else:
                    while not stop.is_set() and self.clock.now() < t:
                        self.clock.sleep(min(0.01, t - self.clock.now()))
                    if stop.is_set():
                        break
                k_end = min(n, max(k + 1, int((self.clock.now() - t0) * rate + 1e-9) + 1))
                times = [t0 + j / rate for j in range(k, k_end)]
                seqs = list(range(self._seq, self._seq + len(times)))
                self._seq += len(times)
                if self.batch_source is not None:
                    frames = self.batch_source(seqs, times)
                else:
                    frames = [self.frame_source(q, tj) for q, tj in zip(seqs, times, strict=True)]
                batch: list[bytes] | None = [] if msg.batch and self.fault is None else None
                for seq, frame in zip(seqs, frames, strict=True):
                    if frame is None:  # the source lost this packet (its own radio model)
                        self.dropped += 1
                    else:
                        self._send_frame(addr, frame, seq, batch)
                # On the lockstep clock the batch carries its simulated send time: the host stamps its frames
                # with it, so they need not reach the host before its clock moves on (collector.clock, Peer).
                sent_at = self.clock.now() if self._ledger else None
                for i in range(0, len(batch or ()), p.MAX_BATCH):
                    if self._sendto(p.encode_batch(batch[i:i + p.MAX_BATCH], sent_at), addr):
                        self.sent_datagrams += 1
                with self._lock:
                    self._sent += len(times)
                k = k_end
            with self._lock:
                sent = self._sent
            self._reply(p.Done(msg.capture_id, sent), addr)
        finally:
            if token is not None:
                self.clock.leave(token)

    def _send_frame(self, addr: tuple[str, int], frame: CsiFrame, seq: int, batch: list[bytes] | None = None) -> None:
        """The one send path for CSI frames: sequence number, loss and fault injection. With `batch` (a START
        that asked for CSIB, no fault hook), the line joins the batch the caller sends once all are made.

        The line carries `seq` in place of `frame.seq` (no copy of the frame: ~900k of these per simulated
        mission); the sensor id is not on the wire, the receiver knows it from the address.
        """
        payload = format_line(frame, ESP_RADAR, seq=seq).encode("ascii")
        payloads = (payload,) if self.fault is None else self.fault.outgoing(payload, seq)
        if self.loss and self._rng.random() < self.loss:
            self.dropped += 1
            return
        if batch is not None:
            batch.append(payload)
            return
        for payload in payloads:
            if not self._sendto(payload, addr):
                return
            self.sent_datagrams += 1

    def close(self) -> None:
        self._stop(None)
        self._closed.set()
        self._thread.join(timeout=2.0)
        if self._ledger:
            self.clock.detach(self.address)
        self._sock.close()

    def __enter__(self) -> SensorServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
