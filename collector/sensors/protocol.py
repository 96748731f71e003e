"""The host <-> sensor UDP protocol: one ASCII message per datagram (docs/sensor-protocol.md).

host -> sensor:  START <capture_id> <n_frames> <rate_hz> | STOP <capture_id> | STATUS
sensor -> host:  ACK START <capture_id> | ACK STOP <capture_id> | DONE <capture_id> <sent>
                 | STATUS <sensor_id> <state> <capture_id or -> <sent> | ERR <reason>
                 | one esp-radar CSI line (30 columns, with gains) per frame
Pure functions, no I/O.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

MAX_DATAGRAM = 65507
_ID = re.compile(r"^[A-Za-z0-9_.:-]{1,64}$")


class ProtocolError(ValueError):
    pass


@dataclass(frozen=True)
class Start:
    capture_id: str
    n_frames: int
    rate_hz: float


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


def encode(msg: Message) -> bytes:
    match msg:
        case Start(cid, n, rate):
            if n < 0 or not rate > 0:
                raise ProtocolError(f"START needs n_frames >= 0 and rate_hz > 0, got {n}, {rate}")
            text = f"START {check_capture_id(cid)} {int(n)} {float(rate):g}"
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
        if head == "START" and len(args) == 3:
            n, rate = int(args[1]), float(args[2])
            if n < 0 or not rate > 0:
                raise ProtocolError(f"START needs n_frames >= 0 and rate_hz > 0, got {args[1:]}")
            return Start(check_capture_id(args[0]), n, rate)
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
