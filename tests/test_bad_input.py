"""Bad input wherever a user or the network reaches: grid and hardware files, recordings, checkpoints,
stray datagrams, run names, and a fuzz test per parser that may only ever raise its documented error."""

import copy
import json
import shutil
import socket
import string
from pathlib import Path

import numpy as np
import pytest
import yaml
from _sensors import capture
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from collector import cli
from collector.clock import SimClock
from collector.collect import CollectOptions, collect
from collector.csi.frame import ESP_RADAR, CsiFrame
from collector.csi.parse import format_line, parse_line, try_parse_line
from collector.grid import GridError
from collector.grid_file import load_grid
from collector.hardware import HardwareError, load_hardware
from collector.recording import RecordingError, RunWriter, capture_path, read_run, safe_run_dir
from collector.sensors import protocol as p
from collector.sensors.client import SensorClient
from collector.sensors.server import SensorServer

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "grids" / "quick.yaml"
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    """One finished quick-grid run; tests work on copies of it."""
    out = tmp_path_factory.mktemp("flown")
    return collect(CollectOptions(grid=QUICK, out=out, progress=False, rerun=False)).run_dir


def _copy(run_dir: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(run_dir, tmp_path / run_dir.name))


# -- grid and hardware files through the command line -----------------------------------------------------

@pytest.mark.parametrize("edit, fragment", [
    (lambda d: d.update(heights=[1.0, 9.0]), "heights"),
    (lambda d: d["capture"].update(frames=-5), "capture.frames"),
    (lambda d: d["room"]["sensors"].append(copy.deepcopy(d["room"]["sensors"][0])), "duplicate sensor id"),
], ids=["height-outside-fence", "negative-frames", "duplicate-sensor"])
def test_cli_refuses_a_bad_grid_naming_file_and_field(tmp_path, capsys, edit, fragment):
    d = yaml.safe_load(QUICK.read_text())
    edit(d)
    bad = tmp_path / "edited.yaml"
    bad.write_text(yaml.safe_dump(d))
    assert cli.main(["--grid", str(bad), "--out", str(tmp_path / "runs"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "edited.yaml" in err and fragment in err
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())  # no run folder started


def test_cli_refuses_missing_grid_and_bad_hardware_file(tmp_path, capsys):
    assert cli.main(["--grid", str(tmp_path / "nope.yaml"), "--quiet"]) == 2
    assert "nope.yaml" in capsys.readouterr().err
    hw = tmp_path / "hw.yaml"
    hw.write_text("sensors:\n  - {id: 1, host: not-an-ip}\n")
    assert cli.main(["--grid", str(QUICK), "--hardware", str(hw), "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "hw.yaml" in err and "sensors[0].host" in err


# -- recordings ------------------------------------------------------------------------------------------

def test_truncated_capture_is_an_error_to_read_and_recaptured_on_resume(flown, tmp_path):
    run_dir = _copy(flown, tmp_path)
    victim = capture_path(run_dir, 5)
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 3])
    with pytest.raises(RecordingError, match="point_00005.parquet.*unreadable parquet"):
        read_run(run_dir, strict=True)
    assert set(np.unique(read_run(run_dir).frames.point_id)) == set(range(8)) - {5}  # the rest still reads
    result = collect(CollectOptions(resume=run_dir, progress=False, rerun=False))
    assert result.stats.points_done == 1  # only the damaged point flown again
    run = read_run(run_dir)
    assert run.meta["status"] == "complete" and (run.frames.point_id == 5).sum() >= 240
    assert (victim.parent / (victim.name + ".corrupt")).exists()  # kept for inspection, out of the way


@pytest.mark.parametrize("edit, field", [
    (lambda m: m.update(schema_version=7), "schema_version"),
    (lambda m: m["progress"]["done"].append(999), "progress.done[8]"),
    (lambda m: m["grid"]["capture"].update(rate_hz="fast"), "grid.capture.rate_hz"),
    (lambda m: m.update(status="flying"), "status"),
], ids=["schema", "unknown-point", "grid-field", "status"])
def test_edited_meta_json_is_a_clear_error_in_read_run_and_resume(flown, tmp_path, capsys, edit, field):
    run_dir = _copy(flown, tmp_path)
    meta_path = run_dir / "meta.json"
    meta = json.loads(meta_path.read_text())
    edit(meta)
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(RecordingError) as e:
        read_run(run_dir)
    assert e.value.field == field and "meta.json" in str(e.value)
    assert cli.main(["--resume", str(run_dir), "--quiet", "--no-rerun"]) == 2
    err = capsys.readouterr().err
    assert "meta.json" in err and field in err
    assert json.loads(meta_path.read_text()) == meta  # a refused resume does not touch the run


def test_resume_of_a_folder_that_is_not_a_run(tmp_path, capsys):
    assert cli.main(["--resume", str(tmp_path), "--quiet"]) == 2
    assert "not a recording folder" in capsys.readouterr().err


# -- checkpoints -----------------------------------------------------------------------------------------

def test_corrupt_checkpoints_raise_checkpoint_error(tmp_path):
    torch = pytest.importorskip("torch")
    from localization.checkpoint import CheckpointError, load_checkpoint

    cases = {"garbage.pt": b"\x00\x01 definitely not torch", "empty.pt": b""}
    for name, data in cases.items():
        (tmp_path / name).write_bytes(data)
    torch.save({"format": "something else", "version": 1}, tmp_path / "foreign.pt")
    torch.save([1, 2, 3], tmp_path / "list.pt")
    for name in [*cases, "foreign.pt", "list.pt", "missing.pt"]:
        with pytest.raises(CheckpointError, match=name):
            load_checkpoint(tmp_path / name)


# -- the network: datagrams from strangers ---------------------------------------------------------------

def _frame(sensor_id: int, seq: int, t: float) -> CsiFrame:
    csi = (np.full(52, 7) + 1j * np.full(52, -3)).astype(np.complex64)
    return CsiFrame(sensor_id=sensor_id, seq=seq, host_time=0.0, timestamp=int(t * 1e6), rssi=-40, noise_floor=-96,
                    agc_gain=50, fft_gain=-50, channel=6, secondary_channel=0, cwb=0, first_word_invalid=False,
                    csi=csi, raw=np.zeros(0, np.int8))


def test_datagrams_from_unknown_addresses_are_dropped_and_counted():
    """A stray socket on the same host sends well-formed CSI lines and a forged DONE during a capture: none of
    it lands in the capture (the sender's address, not the content, decides which sensor a frame is from)."""
    clock = SimClock()
    server = SensorServer(1, lambda seq, t: _frame(1, seq, t), clock)
    client = SensorClient({1: server.address}, clock)
    stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    forged = [format_line(_frame(1, 10_000 + i, 0.0), ESP_RADAR).encode() for i in range(20)]
    sent = {"n": 0}

    def step(dt: float) -> None:
        if sent["n"] < len(forged):
            stray.sendto(forged[sent["n"]], client.address)
            sent["n"] += 1
        clock.sleep(dt)

    try:
        stray.sendto(b"DONE c1 0", client.address)
        result = capture(client, clock, "c1", 25, 50.0, timeout_s=5.0, step=step)
    finally:
        stray.close()
        client.close()
        server.close()
    frames = result.frames[1]
    assert result.complete and len(frames) == 25 and max(f.seq for f in frames) < 10_000
    assert client.unknown_dropped == 1 + sent["n"] and sent["n"] >= 15


# -- run names -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["../escape", "..", "a/../../b", "/etc", ".hidden", "x\0y", " ", "a\\b"])
def test_run_names_cannot_leave_recordings(tmp_path, name):
    with pytest.raises(RecordingError, match="run name"):
        safe_run_dir(tmp_path, name)


@given(st.text(max_size=40))
@FUZZ
def test_fuzz_run_names_stay_inside(tmp_path, name):
    try:
        path = safe_run_dir(tmp_path, name)
    except RecordingError:
        return
    assert path.resolve().parent == tmp_path.resolve() and not path.name.startswith(".")


# -- a fuzz test per parser ------------------------------------------------------------------------------

yaml_scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True),
                         st.text(string.printable, max_size=12))
yaml_values = st.recursive(yaml_scalars, lambda kids: st.one_of(st.lists(kids, max_size=4),
                                                                st.dictionaries(st.text(max_size=8), kids, max_size=4)),
                           max_leaves=12)


def _mutate(data, path_choices, value):
    """Replace one node of a nested structure (chosen by `path_choices`) with `value`."""
    node = data
    for choice in path_choices[:-1]:
        if isinstance(node, dict) and node:
            node = node[sorted(node, key=str)[choice % len(node)]]
        elif isinstance(node, list) and node:
            node = node[choice % len(node)]
    if isinstance(node, dict) and node:
        node[sorted(node, key=str)[path_choices[-1] % len(node)]] = value
    elif isinstance(node, list) and node:
        node[path_choices[-1] % len(node)] = value
    return data


@given(st.one_of(st.text(max_size=300), st.binary(max_size=200).map(lambda b: b.decode("latin-1"))))
@FUZZ
def test_fuzz_grid_yaml_text(tmp_path, text):
    path = tmp_path / "g.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        load_grid(path)
    except GridError as e:
        assert "g.yaml" in str(e)


@given(st.lists(st.integers(0, 50), min_size=1, max_size=4), yaml_values)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
def test_fuzz_grid_file_one_field_changed(tmp_path, where, value):
    data = _mutate(yaml.safe_load(QUICK.read_text()), where, value)
    path = tmp_path / "g.yaml"
    path.write_text(yaml.safe_dump(data))
    try:
        load_grid(path)
    except GridError as e:
        assert "g.yaml" in str(e)


hardware_docs = st.one_of(
    st.text(max_size=200),
    st.fixed_dictionaries({"sensors": st.lists(st.dictionaries(
        st.sampled_from(["id", "host", "port", "serial", "extra"]), yaml_scalars, max_size=5), max_size=3)},
        optional={"tello": yaml_values}).map(yaml.safe_dump),
)


@given(hardware_docs)
@FUZZ
def test_fuzz_hardware_file(tmp_path, text):
    path = tmp_path / "hw.yaml"
    path.write_text(text, encoding="utf-8")
    try:
        load_hardware(path)
    except HardwareError as e:
        assert "hw.yaml" in str(e)


@pytest.mark.parametrize("sensor", [{"id": 1, "serial": "/dev/ttyACM0", "baud": "fast"},
                                    {"id": 1, "serial": "/dev/ttyACM0", "baud": [1]},
                                    {"id": 1, "host": "127.0.0.1", "port": True}])
def test_hardware_baud_and_port_types_are_checked(tmp_path, sensor):
    path = tmp_path / "hw.yaml"
    path.write_text(yaml.safe_dump({"sensors": [sensor]}))
    with pytest.raises(HardwareError, match="hw.yaml"):
        load_hardware(path)


GOOD_LINE = format_line(_frame(2, 5, 1.0), ESP_RADAR)


@given(st.one_of(st.binary(max_size=600),
                 st.tuples(st.integers(0, len(GOOD_LINE)), st.integers(0, 20), st.binary(max_size=6)).map(
                     lambda a: GOOD_LINE.encode()[: a[0]] + a[2] + GOOD_LINE.encode()[a[0] + a[1]:])))
@FUZZ
def test_fuzz_csi_line(line):
    frame = parse_line(line, sensor_id=3)
    reason = try_parse_line(line, sensor_id=3)
    assert (frame is None) == isinstance(reason, str)
    if frame is not None:
        assert frame.sensor_id == 3 and np.asarray(frame.csi).shape == (52,)


@given(st.one_of(st.binary(max_size=120),
                 st.lists(st.sampled_from(["START", "STOP", "STATUS", "ACK", "DONE", "ERR", "c1", "-", "0", "-3",
                                           "1e9", "nan", "inf", "idle", "x" * 70, "é"]), max_size=6)
                 .map(lambda w: " ".join(w).encode("utf-8"))))
@FUZZ
def test_fuzz_sensor_protocol_message(datagram):
    try:
        msg = p.decode(datagram)
    except p.ProtocolError:
        return
    if not isinstance(msg, p.Status | p.Error):  # the rest round-trip exactly
        assert p.decode(p.encode(msg)) == msg


def _paths(node, prefix=()) -> list[tuple]:
    """Every node of a JSON structure (lists: their first two items), as key paths."""
    out = [prefix] if prefix else []
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node[:2]):
            out += _paths(v, (*prefix, i))
    return out


def _set(data, path: tuple, value):
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


_grid_dict = load_grid(QUICK).to_dict()
META_PATHS = _paths(  # the shape of a real meta.json (what RunWriter.create writes)
{"schema_version": 1, "name": "", "created": "", "updated": "", "status": "", "status_info": {},
                     "session": 0, "seed": 0, "drone": "", "sensors": [{"id": 1, "position": [0, 0, 0]}],
                     "software": {}, "grid": _grid_dict,
                     "csi": {"subcarrier_order": "", "compensated_on_sensor": None, "source_format": None},
                     "progress": {"done": [0], "missing_sensors": {}, "recaptures": [], "resumes": []}})
RESUME_PATHS = META_PATHS


def _edited_run(tmp_path, flown, path, value) -> Path:
    """A one-capture copy of the flown run with one meta.json node replaced."""
    meta = json.loads((flown / "meta.json").read_text())
    meta["progress"]["done"], meta["progress"]["missing_sensors"] = [0], {}
    try:
        _set(meta, path, value)
    except (KeyError, IndexError, TypeError):
        pass  # an earlier edit of this path changed the shape: the unedited meta is fine to test too
    run_dir = tmp_path / "run"
    shutil.rmtree(run_dir, ignore_errors=True)
    (run_dir / "captures").mkdir(parents=True)
    shutil.copy(capture_path(flown, 0), capture_path(run_dir, 0))
    (run_dir / "meta.json").write_text(json.dumps(meta))
    return run_dir


@given(st.sampled_from(META_PATHS), yaml_values)
@FUZZ
def test_fuzz_meta_json(tmp_path, flown, path, value):
    run_dir = _edited_run(tmp_path, flown, path, value)
    try:
        read_run(run_dir)
    except RecordingError as e:
        assert "meta.json" in str(e) or "captures" in str(e)


any_values = st.recursive(  # NaN and Infinity included: meta.json never holds them, so they are rejected by name
    st.one_of(st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(),
              st.text(string.printable, max_size=12)),
    lambda kids: st.one_of(st.lists(kids, max_size=4), st.dictionaries(st.text(max_size=8), kids, max_size=4)),
    max_leaves=12)


@given(st.sampled_from(RESUME_PATHS), any_values)
@FUZZ
def test_fuzz_meta_json_on_resume(tmp_path, flown, path, value):
    """The resume path (RunWriter.open) reads more of meta.json than read_run: same contract."""
    run_dir = _edited_run(tmp_path, flown, path, value)
    try:
        RunWriter.open(run_dir)
    except RecordingError as e:
        assert "meta.json" in str(e) or "captures" in str(e)


def test_resume_with_a_bad_resumes_list_is_a_clear_error(tmp_path, flown):
    run_dir = _edited_run(tmp_path, flown, ("progress", "resumes"), "yesterday")
    with pytest.raises(RecordingError, match="resumes"):
        RunWriter.open(run_dir)


def test_resume_with_infinity_in_meta_json_is_a_clear_error(tmp_path, flown):
    run_dir = _edited_run(tmp_path, flown, ("status_info",), float("inf"))
    with pytest.raises(RecordingError, match="meta.json"):
        RunWriter.open(run_dir)


@given(st.binary(max_size=300))
@FUZZ
def test_fuzz_meta_json_bytes(tmp_path, data):
    run_dir = tmp_path / "run"
    run_dir.mkdir(exist_ok=True)
    (run_dir / "meta.json").write_bytes(data)
    with pytest.raises(RecordingError, match="meta.json"):
        read_run(run_dir)
