"""Grid loader: the shipped grids load, and every kind of bad field gives one clear error."""

import copy
from pathlib import Path

import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from collector.grid import GridError
from collector.grid_file import load_grid, parse_grid

ROOT = Path(__file__).resolve().parents[1]
BASE = yaml.safe_load((ROOT / "grids" / "quick.yaml").read_text())


def test_paper_grid_has_605_point_heights():
    g = load_grid(ROOT / "grids" / "5x5.yaml")
    targets = g.targets()
    assert len(targets) == 605
    assert g.capture.frames == 500 and g.capture.rate_hz == 50
    assert sorted({t.z for t in targets}) == [0.75, 1.05, 1.35, 1.65, 1.95]
    xs = sorted({t.x for t in targets})
    assert len(xs) == 11 and xs[1] - xs[0] == pytest.approx(0.5)
    assert len({t.point_id for t in targets}) == 605
    assert len(g.room.sensors) == 3 and all(s.position[2] <= g.room.ceiling for s in g.room.sensors)


def test_round_trip_through_to_dict():
    g = load_grid(ROOT / "grids" / "5x5.yaml")
    again = parse_grid(g.to_dict(), "copy")
    assert again.targets() == g.targets()
    assert again.aruco == g.aruco and again.room == g.room


def test_keep_out_box_removes_points():
    d = copy.deepcopy(BASE)
    d["keep_out"] = [{"min": [2.9, 2.9, 0.0], "max": [3.1, 3.1, 2.0]}]
    g = parse_grid(d)
    assert len(g.targets()) == 6 and all((t.x, t.y) != (3.0, 3.0) for t in g.targets())


def _error(d, source="bad.yaml") -> GridError:
    with pytest.raises(GridError) as e:
        parse_grid(d, source)
    return e.value


@pytest.mark.parametrize(
    "mutate, key, fragment",
    [
        (lambda d: d.update(colour="red"), "colour", "unknown key"),
        (lambda d: d["capture"].update(frames=0), "capture.frames", ">= 1"),
        (lambda d: d["capture"].update(frames="many"), "capture.frames", "integer"),
        (lambda d: d.update(heights=[1.0, 2.6]), "heights[1]", "ceiling"),
        (lambda d: d["aruco"]["markers"][1].update(id=0), "aruco.markers[1].id", "duplicate"),
        (lambda d: d["area"].update(origin=[0.2, 3.0]), "area", "geofence"),
        (lambda d: d["aruco"].update(dictionary="DICT_9X9"), "aruco.dictionary", "unknown dictionary"),
        (lambda d: d["room"]["sensors"][0].update(position=[1.0, 1.0, 3.0]), "room.sensors[0].position[2]", "room"),
        (lambda d: d["geofence"].update(max=[6.5, 0.4, 2.2]), "geofence.max[1]", "greater than"),
        (lambda d: d.pop("capture"), "capture", "missing"),
        (lambda d: d["radio"].update(channel=14), "radio.channel", "<= 13"),
        (lambda d: d.update(heights=[True]), "heights[0]", "number"),
    ],
)
def test_bad_field_names_file_key_and_value(mutate, key, fragment):
    d = copy.deepcopy(BASE)
    mutate(d)
    err = _error(d)
    assert err.source == "bad.yaml"
    assert err.key_path == key
    assert fragment in str(err)
    assert str(err).startswith("bad.yaml: ")


def test_load_grid_reports_file_problems(tmp_path):
    with pytest.raises(GridError, match="file not found"):
        load_grid(tmp_path / "nope.yaml")
    p = tmp_path / "broken.yaml"
    p.write_text("area: [unclosed")
    with pytest.raises(GridError, match="broken.yaml: <top>: not valid YAML"):
        load_grid(p)
    p.write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(GridError, match="cannot read"):
        load_grid(p)


@settings(max_examples=60, deadline=None)
@given(
    nx=st.integers(1, 6), ny=st.integers(1, 6),
    sx=st.floats(0.1, 4.0), sy=st.floats(0.1, 4.0),
    heights=st.lists(st.floats(0.35, 2.4), min_size=1, max_size=4, unique=True),
    frames=st.integers(-5, 2000),
)
def test_loader_property_valid_or_one_clear_error(nx, ny, sx, sy, heights, frames):
    """Any variation either loads into a grid whose targets honour the fence, or raises GridError with a key path."""
    d = copy.deepcopy(BASE)
    d["area"] = {"origin": [1.0, 1.0], "size": [sx if nx > 1 else 0.0, sy if ny > 1 else 0.0], "points": [nx, ny]}
    d["heights"] = heights
    d["capture"]["frames"] = frames
    try:
        g = parse_grid(d, "prop.yaml")
    except GridError as e:
        assert e.key_path and str(e).startswith("prop.yaml: ")
        return
    assert frames >= 1 and max(heights) < g.room.ceiling
    fence = g.geofence
    for t in g.targets():
        for k in range(3):
            assert fence.min[k] + g.margin - 1e-9 <= t.xyz[k] <= fence.max[k] - g.margin + 1e-9
    assert len(g.targets()) == nx * ny * len(heights)


@settings(max_examples=80, deadline=None)
@given(st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
                    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3),
                    max_leaves=10))
def test_loader_never_crashes_on_garbage(data):
    with pytest.raises(GridError):
        parse_grid(data, "junk.yaml")
