"""Which real hardware to use. With no hardware file, everything is simulated.

A hardware file (`--hardware FILE`, see `docs/hardware.example.yaml`) names the real sensors, by UDP
address or serial port, and optionally the Tello's address. Sensor ids must match the grid's
`room.sensors` ids, so the recorded layout is the one that was flown.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from collector.grid import Grid, GridError


class HardwareError(ValueError):
    pass


@dataclass(frozen=True)
class SensorLink:
    id: int
    host: str | None = None  # UDP sensors speak docs/sensor-protocol.md
    port: int = 5000
    serial: str | None = None  # or a USB serial port printing esp-csi lines
    baud: int = 921600

    @property
    def kind(self) -> str:
        return "serial" if self.serial else "udp"


@dataclass(frozen=True)
class Hardware:
    sensors: tuple[SensorLink, ...] = ()
    tello_host: str | None = None
    source: str = "<none>"

    @property
    def simulated_sensors(self) -> bool:
        return not self.sensors

    def check_against(self, grid: Grid) -> None:
        ids = {s.id for s in grid.room.sensors}
        for s in self.sensors:
            if s.id not in ids:
                raise HardwareError(
                    f"{self.source}: sensors: id {s.id} is not in the grid's room.sensors ({sorted(ids)})")


def _fail(source: str, path: str, problem: str, value: Any) -> HardwareError:
    return HardwareError(f"{source}: {path}: {problem} (got {value!r})")


def _host(source: str, path: str, value: Any) -> str:
    try:
        return str(ipaddress.ip_address(value))
    except ValueError:
        raise _fail(source, path, "must be an IP address (djitellopy matches replies by exact IP)", value) from None


def parse_hardware(data: Any, source: str = "<memory>") -> Hardware:
    if not isinstance(data, dict):
        raise _fail(source, "<top>", "must be a mapping", data)
    unknown = set(data) - {"sensors", "tello"}
    if unknown:
        raise _fail(source, sorted(unknown)[0], "unknown key (allowed: sensors, tello)", sorted(unknown)[0])
    links = []
    for i, s in enumerate(data.get("sensors") or []):
        p = f"sensors[{i}]"
        if not isinstance(s, dict) or "id" not in s:
            raise _fail(source, p, "must be a mapping with an id", s)
        bad = set(s) - {"id", "host", "port", "serial", "baud"}
        if bad:
            raise _fail(source, f"{p}.{sorted(bad)[0]}", "unknown key", sorted(bad)[0])
        if ("host" in s) == ("serial" in s):
            raise _fail(source, p, "give exactly one of host (UDP) or serial (USB)", s)
        if not isinstance(s["id"], int) or isinstance(s["id"], bool):
            raise _fail(source, f"{p}.id", "must be an integer", s["id"])
        port = s.get("port", 5000)
        if isinstance(port, bool) or not isinstance(port, int) or not 1 <= port <= 65535:
            raise _fail(source, f"{p}.port", "must be a port number 1..65535", port)
        baud = s.get("baud", 921600)
        if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
            raise _fail(source, f"{p}.baud", "must be a positive integer (bits per second)", baud)
        host = _host(source, f"{p}.host", s["host"]) if "host" in s else None
        links.append(SensorLink(s["id"], host, port, s.get("serial"), baud))
    if len({s.id for s in links}) != len(links):
        raise _fail(source, "sensors", "duplicate sensor id", [s.id for s in links])
    tello = data.get("tello") or {}
    if not isinstance(tello, dict) or set(tello) - {"host"}:
        raise _fail(source, "tello", "must be a mapping with only `host`", tello)
    host = _host(source, "tello.host", tello["host"]) if "host" in tello else None
    return Hardware(tuple(links), host, source)


def load_hardware(path: str | Path | None) -> Hardware:
    """No path: everything simulated."""
    if path is None:
        return Hardware()
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise HardwareError(f"{path}: cannot read hardware file: {e}") from None
    return parse_hardware(data, str(path))


__all__ = ["Hardware", "HardwareError", "SensorLink", "load_hardware", "parse_hardware", "GridError"]
