"""Hardware file: no file means simulated; bad entries are named."""

from pathlib import Path

import pytest

from collector.grid import load_grid
from collector.hardware import HardwareError, load_hardware, parse_hardware

ROOT = Path(__file__).resolve().parents[1]


def test_no_file_means_everything_simulated():
    hw = load_hardware(None)
    assert hw.simulated_sensors and hw.tello_host is None


def test_example_file_loads_and_matches_grid():
    hw = load_hardware(ROOT / "docs" / "hardware.example.yaml")
    assert [s.kind for s in hw.sensors] == ["udp", "udp", "serial"]
    assert hw.tello_host == "192.168.10.1"
    hw.check_against(load_grid(ROOT / "grids" / "5x5.yaml"))


@pytest.mark.parametrize("data, fragment", [
    ({"sensors": [{"id": 1, "host": "localhost"}]}, "sensors[0].host: must be an IP"),
    ({"sensors": [{"id": 1, "host": "10.0.0.1", "serial": "/dev/x"}]}, "exactly one of host"),
    ({"sensors": [{"id": 1, "host": "10.0.0.1", "port": 70000}]}, "sensors[0].port"),
    ({"sensors": [{"id": 1, "host": "10.0.0.1"}, {"id": 1, "host": "10.0.0.2"}]}, "duplicate sensor id"),
    ({"drones": {}}, "unknown key"),
])
def test_bad_hardware_entries(data, fragment):
    with pytest.raises(HardwareError, match=None) as e:
        parse_hardware(data, "hw.yaml")
    assert fragment in str(e.value) and str(e.value).startswith("hw.yaml: ")


def test_sensor_not_in_grid_is_rejected():
    hw = parse_hardware({"sensors": [{"id": 9, "host": "10.0.0.9"}]}, "hw.yaml")
    with pytest.raises(HardwareError, match="id 9 is not in the grid"):
        hw.check_against(load_grid(ROOT / "grids" / "quick.yaml"))
