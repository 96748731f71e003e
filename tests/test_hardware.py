"""Hardware file: no file means simulated; every key is checked and a bad one is named with file and value."""

from pathlib import Path

import pytest

from collector.grid_file import load_grid
from collector.hardware import CONSOLE_BAUD, HardwareError, load_hardware, parse_hardware

ROOT = Path(__file__).resolve().parents[1]
NET = {"ssid": "TELLO-5A3CE1"}


def test_no_file_means_everything_simulated():
    hw = load_hardware(None)
    assert hw.simulated_sensors and hw.tello_host is None and hw.network is None


def test_example_file_loads_and_matches_grid():
    hw = load_hardware(ROOT / "docs" / "hardware.example.yaml")
    assert [s.kind for s in hw.sensors] == ["serial", "serial", "udp"]
    assert [s.id for s in hw.serial_sensors] == [1, 2] and [s.id for s in hw.udp_sensors] == [3]
    assert hw.sensors[0].baud == CONSOLE_BAUD == 2_000_000
    assert hw.tello_host == "192.168.10.1"
    net = hw.network
    assert (net.topology, net.ssid, net.password, net.drone_mac) == ("direct", "TELLO-5A3CE1", None, None)
    assert hw.console.join == "wifi_config" and hw.console.output_type == "LLFT"
    hw.check_against(load_grid(ROOT / "grids" / "5x5.yaml"))


def test_router_topology_needs_the_drone_mac_and_address():
    hw = parse_hardware({"network": {"topology": "router", "ssid": "lab", "password": "secret-pass",
                                     "drone_mac": "60:60:1F:5A:3C:E1"},
                         "sensors": [{"id": 1, "serial": "/dev/ttyACM0"}], "tello": {"host": "192.168.1.50"}})
    assert hw.network.drone_mac == "60:60:1f:5a:3c:e1" and hw.network.password == "secret-pass"


@pytest.mark.parametrize("data, fragment", [
    ({"sensors": [{"id": 1, "host": "localhost"}]}, "sensors[0].host: must be an IP"),
    ({"sensors": [{"id": 1, "host": "10.0.0.1", "serial": "/dev/x"}]}, "exactly one of host"),
    ({"sensors": [{"id": 1, "host": "10.0.0.1", "port": 70000}]}, "sensors[0].port"),
    ({"sensors": [{"id": 1, "host": "10.0.0.1"}, {"id": 1, "host": "10.0.0.2"}]}, "duplicate sensor id"),
    ({"sensors": [{"id": 1, "host": "10.0.0.1", "colour": 1}]}, "sensors[0].colour: unknown key"),
    ({"sensors": {"id": 1}}, "sensors: must be a list"),
    ({"drones": {}}, "drones: unknown key"),
    ({"sensors": [{"id": 1, "serial": "/dev/ttyUSB0"}]}, "network: is required with serial sensors"),
    ({"network": NET, "sensors": [{"id": 1, "serial": ""}]}, "sensors[0].serial: must be a serial device"),
    ({"network": NET, "sensors": [{"id": 1, "serial": "/dev/ttyUSB0", "baud": 0}]}, "sensors[0].baud"),
    ({"network": {"ssid": "x", "topology": "mesh"}}, "network.topology: must be one of direct, router"),
    ({"network": {"ssid": ""}}, "network.ssid"),
    ({"network": {}}, "network.ssid"),
    ({"network": {**NET, "password": "short"}}, "network.password: must be 8..63"),
    ({"network": {**NET, "drone_mac": "60:60:1f"}}, "network.drone_mac: must be a MAC"),
    ({"network": {**NET, "topology": "router"}, "tello": {"host": "10.0.0.9"}}, "network.drone_mac: is required"),
    ({"network": {**NET, "topology": "router", "drone_mac": "60:60:1f:5a:3c:e1"}}, "tello.host: is required"),
    ({"network": {**NET, "wifi": 1}}, "network.wifi: unknown key"),
    ({"console": {"join": "connect"}}, "console.join: must be one of wifi_config, sta"),
    ({"console": {"output_type": "HT-LFT"}}, "console.output_type"),
    ({"console": {"boot_timeout_s": 0}}, "console.boot_timeout_s"),
    ({"console": {"join_timeout_s": True}}, "console.join_timeout_s"),
])
def test_bad_hardware_entries(data, fragment):
    with pytest.raises(HardwareError) as e:
        parse_hardware(data, "hw.yaml")
    assert fragment in str(e.value) and str(e.value).startswith("hw.yaml: ") and "(got " in str(e.value)


def test_sensor_not_in_grid_is_rejected():
    hw = parse_hardware({"sensors": [{"id": 9, "host": "10.0.0.9"}]}, "hw.yaml")
    with pytest.raises(HardwareError, match="id 9 is not in the grid"):
        hw.check_against(load_grid(ROOT / "grids" / "quick.yaml"))
