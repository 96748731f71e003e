"""Grid files that could exhaust the machine or fly the wrong thing (issue 14, item 8, and the smaller ones):
every one is refused before take-off with a short error naming file, place and value; no RecursionError,
MemoryError or multi-megabyte error line."""

import dataclasses
import time
from pathlib import Path

import pytest
import yaml

from collector import cli
from collector.drone.base import DroneProfile
from collector.grid import GridError
from collector.grid_file import load_grid
from collector.mission.settings import MissionSettings
from collector.recording import RecordingError, RunWriter
from collector.safety import check_capture_fits

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "grids" / "quick.yaml"
BASE = yaml.safe_load(QUICK.read_text())


def _bomb(levels: int = 9, width: int = 9) -> str:
    names = [f"l{i}" for i in range(levels + 1)]
    lines = [f"{names[0]}: &{names[0]} [" + ", ".join(["lol"] * width) + "]"]
    lines += [f"{names[i]}: &{names[i]} [" + ", ".join([f"*{names[i - 1]}"] * width) + "]"
              for i in range(1, levels + 1)]
    return "\n".join(lines) + "\n"


def _edited(tmp_path: Path, edit) -> Path:
    d = yaml.safe_load(QUICK.read_text())
    edit(d)
    path = tmp_path / "edited.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


CASES = {
    "alias-bomb": (lambda tmp: _write(tmp, _bomb()), "anchors"),
    "alias-in-a-real-grid": (lambda tmp: _write(tmp, QUICK.read_text().replace("heights:", "x: &h 1\nheights:", 1)),
                             "anchors"),
    "deep-nesting": (lambda tmp: _write(tmp, "a: " + "[" * 50_000 + "]" * 50_000 + "\n"), "nested deeper"),
    "duplicate-key": (lambda tmp: _write(tmp, QUICK.read_text() + "\nheights: [1.0]\n"), "duplicate key 'heights'"),
    "huge-file": (lambda tmp: _write(tmp, "# " + "x" * (2 << 20) + "\n"), "larger than"),
    "a-million-points": (lambda tmp: _edited(tmp, lambda d: d["area"].update(points=[1000, 1000])),
                         "point-heights; at most"),
    "0.001-hz": (lambda tmp: _edited(tmp, lambda d: d["capture"].update(rate_hz=0.001)), "capture.rate_hz"),
    "hour-long-capture": (lambda tmp: _edited(tmp, lambda d: d["capture"].update(frames=200_000)), "s per point"),
    "schema-true": (lambda tmp: _edited(tmp, lambda d: d.update(schema=True)), "schema"),
    "newline-in-name": (lambda tmp: _edited(tmp, lambda d: d.update(name="quick\n../x")), "printable"),
    "4-MB-value": (lambda tmp: _edited(tmp, lambda d: d["aruco"].update(dictionary="D" * 900_000)),
                   "aruco.dictionary"),
}


def _write(tmp: Path, text: str) -> Path:
    path = tmp / "edited.yaml"
    path.write_text(text)
    return path


@pytest.mark.parametrize("case", CASES)
def test_a_hostile_grid_is_refused_quickly_before_take_off(tmp_path, capsys, case):
    make, fragment = CASES[case]
    path = make(tmp_path)
    t0 = time.perf_counter()
    with pytest.raises(GridError) as e:
        load_grid(path)
    assert time.perf_counter() - t0 < 5.0
    msg = str(e.value)
    assert fragment in msg and "edited.yaml" in msg and len(msg) < 600, msg[:600]
    assert cli.main(["--grid", str(path), "--out", str(tmp_path / "runs"), "--quiet", "--no-rerun"]) == 2
    err = capsys.readouterr().err
    assert "edited.yaml" in err and "Traceback" not in err and len(err) < 800
    assert not (tmp_path / "runs").exists()  # nothing started, nothing flown


def test_a_capture_longer_than_a_battery_is_refused_before_take_off():
    grid = load_grid(QUICK)
    check_capture_fits(grid, DroneProfile(), MissionSettings())  # the shipped grid fits
    weak = dataclasses.replace(DroneProfile(), hover_endurance_s=20.0)
    with pytest.raises(GridError, match="capture.*more than a full battery"):
        check_capture_fits(grid, weak, MissionSettings())


def test_a_grid_name_never_reaches_a_folder_name_raw(tmp_path):
    sensors = [{"id": s.id, "position": list(s.position), "simulated": True} for s in load_grid(QUICK).room.sensors]
    grid = dataclasses.replace(load_grid(QUICK), name="a\nb")  # built in code, past the file check
    with pytest.raises(RecordingError, match="grid.name"):
        RunWriter.create(tmp_path, grid, session=0, seed=0, drone="sim", sensors_meta=sensors)
    assert list(tmp_path.iterdir()) == []  # refused before any folder was made
    grid = dataclasses.replace(load_grid(QUICK), name="a b/../c")
    with RunWriter.create(tmp_path, grid, session=0, seed=0, drone="sim", sensors_meta=sensors) as w:
        assert w.run_dir.parent == tmp_path and w.run_dir.name.endswith("_a_b_c_s0")


def test_option_errors_name_the_option_and_no_internal_class(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--grid", str(QUICK), "--session", "-1"])
    assert e.value.code == 2 and "--session: must be an integer >= 0" in capsys.readouterr().err
    a_file = tmp_path / "not-a-folder"
    a_file.write_text("x")
    assert cli.main(["--grid", str(QUICK), "--out", str(a_file), "--quiet", "--no-rerun"]) == 2
    err = capsys.readouterr().err
    assert "not-a-folder" in err and "is a file" in err and "RunWriter" not in err


def test_no_replay_line_without_a_flight_log(tmp_path, capsys):
    d = yaml.safe_load(QUICK.read_text())
    d["area"]["points"], d["area"]["size"], d["heights"], d["capture"]["frames"] = [1, 1], [0.0, 0.0], [1.2], 20
    (tmp_path / "one.yaml").write_text(yaml.safe_dump(d))
    assert cli.main(["--grid", str(tmp_path / "one.yaml"), "--out", str(tmp_path / "runs"), "--quiet",
                     "--no-rerun"]) == 0
    out = capsys.readouterr().out
    assert "points: 1 flown" in out and "replay:" not in out
