"""The host <-> sensor UDP protocol: one ASCII message per datagram (docs/sensor-protocol.md).

host -> sensor:  START <capture_id> <n_frames> <rate_hz> [batch] | STOP <capture_id> | STATUS
sensor -> host:  ACK START <capture_id> | ACK STOP <capture_id> | DONE <capture_id> <sent>
                 | STATUS <sensor_id> <state> <capture_id or -> <sent> | ERR <reason>
                 | one esp-radar CSI line (30 columns, with gains) per frame
                 | CSIB <k> [<sent_at>] and k CSI lines, newline separated (only after START ... batch: the extension
                   for simulated sensors, which produce many frames at one simulated moment)
Pure functions, no I/O.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

MAX_DATAGRAM = 65507
MAX_BATCH = 64  # CSI lines per CSIB datagram (an esp-radar line is ~600 bytes: well inside MAX_DATAGRAM)
_ID = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")


class ProtocolError(ValueError):
    pass


@dataclass(frozen=True)
class Start:
    capture_id: str
    n_frames: int
    rate_hz: float
    batch: bool = False  # the host reads CSIB datagrams (simulated sensors only; real ones send one line each)


@dataclass(frozen=True)
class Stop:
    capture_id: str


@dataclass(frozen=True)
class StatusRequest:
    pass


@dataclass(frozen=True)
class Ack:
    command: str  # "START" or "STOP"
    capture_id: str


@dataclass(frozen=True)
class Done:
    capture_id: str
    sent: int  # frames the capture produced, dropped ones included (the seq span)


@dataclass(frozen=True)
class Status:
    sensor_id: int
    state: str  # "idle" or "capturing"
    capture_id: str | None
    sent: int


@dataclass(frozen=True)
class Error:
    reason: str


Message = Start | Stop | StatusRequest | Ack | Done | Status | Error


def check_capture_id(capture_id: str) -> str:
    if not _ID.match(capture_id):
        raise ProtocolError(f"capture_id must be 1-64 characters of [A-Za-z0-9_.:-], got {capture_id!r}")
    return capture_id


def is_csi(datagram: bytes) -> bool:
    return datagram.startswith(b"CSI_DATA")


def is_batch(datagram: bytes) -> bool:
    return datagram.startswith(b"CSIB ")


def encode_batch(lines: list[bytes], sent_at: float | None = None) -> bytes:
    """One CSIB datagram: a header with the line count (and, from a simulated sensor on the lockstep clock,
    the simulated time it was sent at), then the CSI lines, newline separated."""
    if not 0 < len(lines) <= MAX_BATCH:
        raise ProtocolError(f"CSIB carries 1-{MAX_BATCH} lines, got {len(lines)}")
    head = b"CSIB %d" % len(lines) if sent_at is None else b"CSIB %d %s" % (len(lines), repr(float(sent_at)).encode())
    return b"\n".join([head, *lines])


def decode_batch(datagram: bytes) -> list[bytes]:
    """The CSI lines of a CSIB datagram; raises ProtocolError if the header or the count is wrong."""
    return decode_stamped_batch(datagram)[0]


def decode_stamped_batch(datagram: bytes) -> tuple[list[bytes], float | None]:
    """(CSI lines, the send time of the header or None) of a CSIB datagram; ProtocolError if the header, the
    count or the time is wrong."""
    parts = datagram.split(b"\n")
    head = parts[0].split()
    if len(head) not in (2, 3) or head[0] != b"CSIB" or not head[1].isdigit() or int(head[1]) != len(parts) - 1:
        raise ProtocolError(f"bad CSIB datagram: header {parts[0][:40]!r}, {len(parts) - 1} lines")
    sent_at = None
    if len(head) == 3:
        try:
            sent_at = float(head[2])
        except ValueError:
            sent_at = math.nan
        if not math.isfinite(sent_at):
            raise ProtocolError(f"bad CSIB datagram: send time {head[2][:40]!r}")
    return parts[1:], sent_at


def encode(msg: Message) -> bytes:
    match msg:
        case Start(cid, n, rate, batch):
            if n < 0 or not rate > 0:
                raise ProtocolError(f"START needs n_frames >= 0 and rate_hz > 0, got {n}, {rate}")
            text = f"START {check_capture_id(cid)} {int(n)} {float(rate):g}" + (" batch" if batch else "")
        case Stop(cid):
            text = f"STOP {check_capture_id(cid)}"
        case StatusRequest():
            text = "STATUS"
        case Ack(command, cid):
            text = f"ACK {command} {check_capture_id(cid)}"
        case Done(cid, sent):
            text = f"DONE {check_capture_id(cid)} {int(sent)}"
        case Status(sid, state, cid, sent):
            text = f"STATUS {int(sid)} {state} {cid or '-'} {int(sent)}"
        case Error(reason):
            text = "ERR " + " ".join(reason.split())
        case _:
            raise ProtocolError(f"not a protocol message: {msg!r}")
    return text.encode("ascii")


def decode(datagram: bytes) -> Message:
    """Parse one control datagram; raises ProtocolError naming what is wrong (CSI lines are not messages)."""
    try:
        parts = datagram.decode("ascii").split()
    except UnicodeDecodeError as exc:
        raise ProtocolError(f"non-ASCII datagram {datagram[:40]!r}") from exc
    if not parts:
        raise ProtocolError("empty datagram")
    head, args = parts[0], parts[1:]
    try:
        if head == "START" and (len(args) == 3 or len(args) == 4 and args[3] == "batch"):
            n, rate = int(args[1]), float(args[2])
            if n < 0 or not rate > 0:
                raise ProtocolError(f"START needs n_frames >= 0 and rate_hz > 0, got {args[1:]}")
            return Start(check_capture_id(args[0]), n, rate, len(args) == 4)
        if head == "STOP" and len(args) == 1:
            return Stop(check_capture_id(args[0]))
        if head == "STATUS" and not args:
            return StatusRequest()
        if head == "ACK" and len(args) == 2 and args[0] in ("START", "STOP"):
            return Ack(args[0], check_capture_id(args[1]))
        if head == "DONE" and len(args) == 2:
            return Done(check_capture_id(args[0]), int(args[1]))
        if head == "STATUS" and len(args) == 4:
            return Status(int(args[0]), args[1], None if args[2] == "-" else args[2], int(args[3]))
        if head == "ERR":
            return Error(" ".join(args))
    except ValueError as exc:
        raise ProtocolError(f"bad {head} message {datagram[:80]!r}: {exc}") from exc
    raise ProtocolError(f"unknown message {datagram[:80]!r}")
