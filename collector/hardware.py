"""Which real hardware to use. With no hardware file, everything is simulated.

A hardware file (`--hardware FILE`; the guide is docs/hardware.md, a template docs/hardware.example.yaml)
names the sensors, each on a UDP address (docs/sensor-protocol.md) or a USB serial port (an ESP32-S3 on
Espressif's stock esp-radar `console_test` firmware), the network the sensors join and the drone. Sensor
ids must match the grid's `room.sensors` ids, so the recorded layout is the one that was flown. Every
problem is reported as `FILE: key.path: problem (got VALUE)`.
"""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from collector.grid import Grid, GridError

TOPOLOGIES = ("direct", "router")
JOIN_COMMANDS = ("wifi_config", "sta")  # Espressif's desktop tool sends wifi_config; older builds also have sta
OUTPUT_TYPES = ("LLFT", "LLTF")  # console_test's spelling of the LLTF output type changed between versions
CONSOLE_BAUD = 2_000_000  # console_test's sdkconfig.defaults: CONFIG_ESP_CONSOLE_UART_BAUDRATE
_MAC = re.compile(r"^[0-9a-f]{2}(:[0-9a-f]{2}){5}$")


class HardwareError(ValueError):
    pass


@dataclass(frozen=True)
class SensorLink:
    id: int
    host: str | None = None  # UDP sensors speak docs/sensor-protocol.md
    port: int = 5000
    serial: str | None = None  # or a USB serial port with console_test (a device path or a pyserial URL)
    baud: int = CONSOLE_BAUD

    @property
    def kind(self) -> str:
        return "serial" if self.serial else "udp"


@dataclass(frozen=True)
class Network:
    """The access point the serial sensors join, and whose frames they measure."""

    topology: str = "direct"  # direct: the Tello's own AP; router: a router the Tello EDU joined (SDK `ap`)
    ssid: str = ""
    password: str | None = None  # None: an open network (the Tello's AP)
    drone_mac: str | None = None  # lower-case aa:bb:cc:dd:ee:ff; None: learn it (direct only: the AP's bssid)


@dataclass(frozen=True)
class ConsoleSettings:
    """How the host drives console_test sensors (defaults suit the stock firmware)."""

    join: str = "wifi_config"
    output_type: str = "LLFT"
    boot_timeout_s: float = 10.0  # from opening the port (or a reboot) to the `csi> ` prompt
    join_timeout_s: float = 15.0  # from the join command to an IP address
    csi_timeout_s: float = 3.0  # from the traffic start to the first CSI line from the drone


@dataclass(frozen=True)
class Hardware:
    sensors: tuple[SensorLink, ...] = ()
    tello_host: str | None = None
    source: str = "<none>"
    network: Network | None = None  # required when any sensor is on a serial port
    console: ConsoleSettings = field(default_factory=ConsoleSettings)

    @property
    def simulated_sensors(self) -> bool:
        return not self.sensors

    @property
    def serial_sensors(self) -> tuple[SensorLink, ...]:
        return tuple(s for s in self.sensors if s.kind == "serial")

    @property
    def udp_sensors(self) -> tuple[SensorLink, ...]:
        return tuple(s for s in self.sensors if s.kind == "udp")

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


def _int(source: str, path: str, value: Any, lo: int, hi: int | None, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo or (hi is not None and value > hi):
        raise _fail(source, path, f"must be {what}", value)
    return value


def _mapping(source: str, path: str, value: Any, allowed: set[str]) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise _fail(source, path, "must be a mapping", value)
    unknown = sorted(str(k) for k in set(value) - allowed)
    if unknown:
        where = unknown[0] if path == "<top>" else f"{path}.{unknown[0]}"
        raise _fail(source, where, f"unknown key (allowed: {', '.join(sorted(allowed))})", unknown[0])
    return value


def _sensor(source: str, i: int, s: Any) -> SensorLink:
    p = f"sensors[{i}]"
    if not isinstance(s, dict) or "id" not in s:
        raise _fail(source, p, "must be a mapping with an id", s)
    _mapping(source, p, s, {"id", "host", "port", "serial", "baud"})
    if ("host" in s) == ("serial" in s):
        raise _fail(source, p, "give exactly one of host (UDP) or serial (USB)", s)
    sid = _int(source, f"{p}.id", s["id"], 0, None, "a non-negative integer")
    port = _int(source, f"{p}.port", s.get("port", 5000), 1, 65535, "a port number 1..65535")
    baud = _int(source, f"{p}.baud", s.get("baud", CONSOLE_BAUD), 1, None, "a positive integer (bits per second)")
    if "serial" in s and (not isinstance(s["serial"], str) or not s["serial"].strip()):
        raise _fail(source, f"{p}.serial", "must be a serial device path (e.g. /dev/ttyUSB0) or a pyserial URL",
                    s["serial"])
    host = _host(source, f"{p}.host", s["host"]) if "host" in s else None
    return SensorLink(sid, host, port, s.get("serial"), baud)


def _network(source: str, data: Any) -> Network:
    d = _mapping(source, "network", data, {"topology", "ssid", "password", "drone_mac"})
    topology = d.get("topology", "direct")
    if topology not in TOPOLOGIES:
        raise _fail(source, "network.topology", f"must be one of {', '.join(TOPOLOGIES)}", topology)
    ssid = d.get("ssid")
    if not isinstance(ssid, str) or not 1 <= len(ssid) <= 32 or any(c in ssid for c in '"\r\n'):
        raise _fail(source, "network.ssid", "must be the network name, 1..32 characters, no quotes", ssid)
    password = d.get("password")
    if password == "":
        password = None
    if password is not None and (not isinstance(password, str) or not 8 <= len(password) <= 63
                                 or any(c.isspace() or c == '"' for c in password)):
        raise _fail(source, "network.password", "must be 8..63 characters without spaces or quotes, or empty "
                    "for an open network", password)
    mac = d.get("drone_mac", "auto")
    if mac == "auto":
        mac = None
        if topology == "router":
            raise _fail(source, "network.drone_mac", "is required in the router topology (the sensors cannot tell "
                        "the drone from the router): see the Tello's label or the router's client list", "auto")
    elif not isinstance(mac, str) or not _MAC.match(mac.lower()):
        raise _fail(source, "network.drone_mac", "must be a MAC address aa:bb:cc:dd:ee:ff, or auto", mac)
    else:
        mac = mac.lower()
    return Network(topology, ssid, password, mac)


def _console(source: str, data: Any) -> ConsoleSettings:
    d = _mapping(source, "console", data, {"join", "output_type", "boot_timeout_s", "join_timeout_s",
                                           "csi_timeout_s"})
    base = ConsoleSettings()
    join = d.get("join", base.join)
    if join not in JOIN_COMMANDS:
        raise _fail(source, "console.join", f"must be one of {', '.join(JOIN_COMMANDS)}", join)
    out = d.get("output_type", base.output_type)
    if out not in OUTPUT_TYPES:
        raise _fail(source, "console.output_type", f"must be one of {', '.join(OUTPUT_TYPES)}", out)
    times = {}
    for name in ("boot_timeout_s", "join_timeout_s", "csi_timeout_s"):
        v = d.get(name, getattr(base, name))
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v <= 600:
            raise _fail(source, f"console.{name}", "must be a number of seconds in (0, 600]", v)
        times[name] = float(v)
    return ConsoleSettings(join, out, **times)


def parse_hardware(data: Any, source: str = "<memory>") -> Hardware:
    if not isinstance(data, dict):
        raise _fail(source, "<top>", "must be a mapping", data)
    _mapping(source, "<top>", data, {"sensors", "tello", "network", "console"})
    raw = data.get("sensors") or []
    if not isinstance(raw, list):
        raise _fail(source, "sensors", "must be a list", raw)
    links = [_sensor(source, i, s) for i, s in enumerate(raw)]
    if len({s.id for s in links}) != len(links):
        raise _fail(source, "sensors", "duplicate sensor id", [s.id for s in links])
    tello = data.get("tello") or {}
    if not isinstance(tello, dict) or set(tello) - {"host"}:
        raise _fail(source, "tello", "must be a mapping with only `host`", tello)
    host = _host(source, "tello.host", tello["host"]) if "host" in tello else None
    network = _network(source, data["network"]) if data.get("network") is not None else None
    if network is None and any(s.kind == "serial" for s in links):
        raise _fail(source, "network", "is required with serial sensors (the network they join: topology, ssid, "
                    "password, drone_mac)", None)
    if network is not None and network.topology == "router" and host is None:
        raise _fail(source, "tello.host", "is required in the router topology (the drone's address on the router)",
                    None)
    return Hardware(tuple(links), host, source, network, _console(source, data.get("console")))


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


__all__ = ["ConsoleSettings", "Hardware", "HardwareError", "Network", "SensorLink", "load_hardware",
           "parse_hardware", "GridError", "CONSOLE_BAUD"]
