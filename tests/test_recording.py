"""Recording format: exact round trip, atomic writes under crashes and full disks, resume, clear errors."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from collector import recording
from collector.csi.frame import LLTF_SUBCARRIERS, CsiFrame
from collector.grid_file import load_grid
from collector.recording import (
    ORDER_POS_FIRST,
    RecordingError,
    RecordingWriteError,
    RunWriter,
    read_run,
    read_runs,
    safe_run_dir,
    writer,
)

ROOT = Path(__file__).resolve().parents[1]
GRID = load_grid(ROOT / "grids" / "quick.yaml")
TARGETS = GRID.targets()
SENSORS = [{"id": s.id, "position": list(s.position), "simulated": True} for s in GRID.room.sensors]


def make_frame(rng: np.random.Generator, sensor_id: int = 1, seq: int = 0, *, layout: str = "lltf",
               secondary: int = 0, fwi: bool = False, gains: bool = True, order_pos_first: bool = False) -> CsiFrame:
    """A frame whose raw bytes are built from its `csi` by the rules of docs/csi-formats.md#the-csi-buffer
    (not by the decoder)."""
    re, im = rng.integers(-40, 41, size=(2, 52))
    csi = (re + 1j * im).astype(np.complex64)
    if layout == "lltf":  # filtered on the sensor: 52 pairs, imaginary first
        order = np.r_[26:52, 0:26] if order_pos_first else np.arange(52)
        raw = np.empty(104, np.int8)
        raw[0::2], raw[1::2] = im[order], re[order]
    else:  # full 64-entry LLTF buffer (128 bytes) followed by HT-LTF padding
        raw = rng.integers(-128, 128, size=256).astype(np.int8)
        for s_idx, sc in enumerate(LLTF_SUBCARRIERS):
            entry = (sc % 64) if secondary == 0 else sc + 32
            raw[2 * entry], raw[2 * entry + 1] = im[s_idx], re[s_idx]
    if fwi and secondary == 0:
        csi[26] = np.nan  # subcarrier +1 is LLTF entry 1, inside the invalid first word
    return CsiFrame(sensor_id=sensor_id, seq=seq, host_time=1000.0 + seq * 0.02 + rng.random() * 1e-3,
                    timestamp=int(rng.integers(0, 2**40)), rssi=int(rng.integers(-90, -20)),
                    noise_floor=int(rng.integers(-100, -80)), agc_gain=int(rng.integers(0, 80)) if gains else None,
                    fft_gain=int(rng.integers(-128, 128)) if gains else None, channel=6, secondary_channel=secondary,
                    cwb=0, first_word_invalid=fwi, csi=csi, raw=raw, mac="aa:bb:cc:dd:ee:0" + str(sensor_id))


def capture(rng: np.random.Generator, n_per_sensor: int = 4, **kw) -> list[CsiFrame]:
    return [make_frame(rng, sid, k, **kw) for k in range(n_per_sensor) for sid in (1, 2, 3)]


def labels_for(rng: np.random.Generator, n: int, target) -> dict:
    return {"pose_x": target.x + rng.normal(0, 0.02, n), "pose_y": target.y + rng.normal(0, 0.02, n),
            "pose_z": target.z + rng.normal(0, 0.02, n), "pose_yaw": rng.normal(0, 3, n),
            "pose_valid": rng.random(n) > 0.1, "in_tolerance": rng.random(n) > 0.2,
            "true_x": np.full(n, target.x), "true_y": np.full(n, target.y), "true_z": np.full(n, target.z)}


def new_writer(tmp: Path, session: int = 0, **kw) -> RunWriter:
    return RunWriter.create(tmp, GRID, session=session, seed=7, drone="sim", sensors_meta=SENSORS, **kw)


def assert_frames_equal(got, frames: list[CsiFrame], labels: dict, target) -> None:
    assert len(got) == len(frames)
    for name in ("sensor_id", "seq", "host_time", "timestamp", "rssi", "noise_floor", "channel", "first_word_invalid"):
        np.testing.assert_array_equal(getattr(got, name), [getattr(f, name) for f in frames], err_msg=name)
    for name in ("agc_gain", "fft_gain"):
        want = [np.nan if getattr(f, name) is None else getattr(f, name) for f in frames]
        np.testing.assert_array_equal(getattr(got, name), want, err_msg=name)
    np.testing.assert_array_equal(got.csi, np.array([f.csi for f in frames]).reshape(-1, 52))
    assert got.csi.dtype == np.complex64 and got.csi.shape == (len(frames), 52)
    np.testing.assert_array_equal(got.target, np.tile(target.xyz, (len(frames), 1)))
    np.testing.assert_array_equal(got.grid_index, np.tile((target.ix, target.iy, target.iz), (len(frames), 1)))
    np.testing.assert_array_equal(got.pose, np.stack([labels["pose_x"], labels["pose_y"], labels["pose_z"]], 1))
    np.testing.assert_array_equal(got.truth, np.stack([labels["true_x"], labels["true_y"], labels["true_z"]], 1))
    np.testing.assert_array_equal(got.pose_valid, labels["pose_valid"])
    np.testing.assert_array_equal(got.in_tolerance, labels["in_tolerance"])


def test_round_trip_is_exact_and_meta_describes_the_run(tmp_path):
    rng = np.random.default_rng(0)
    w = new_writer(tmp_path, session=2)
    assert w.run_dir.parent == tmp_path and w.run_dir.name.endswith("_quick_s2")
    written = {}
    for t in TARGETS[:3]:
        frames = capture(rng, fwi=bool(t.point_id % 2))
        labels = labels_for(rng, len(frames), t)
        w.write_capture(t, frames, labels, missing_sensors=[3] if t.point_id == 0 else [], attempt=1)
        written[t.point_id] = (t, frames, labels)
    assert w.done_points() == {t.point_id for t in TARGETS[:3]}
    run = read_run(w.run_dir)
    for pid, (t, frames, labels) in written.items():
        assert_frames_equal(run.frames.select(run.frames.point_id == pid), frames, labels, t)
    assert (run.frames.session == 2).all() and (run.frames.attempt == 1).all()
    meta = json.loads((w.run_dir / "meta.json").read_text())
    assert meta["grid"] == GRID.to_dict() and run.grid.targets() == TARGETS
    assert meta["status"] == "running" and meta["seed"] == 7 and meta["drone"] == "sim"
    assert meta["progress"]["missing_sensors"]["0"] == [3]
    assert {"python", "numpy", "pyarrow", "rerun-sdk", "ciuav"} <= set(meta["software"])
    assert meta["csi"]["subcarrier_order"] == "lltf -26..-1,+1..+26"
    assert meta["csi"]["compensated_on_sensor"] is False and meta["csi"]["source_format"] == "esp-radar"
    assert [s["id"] for s in meta["sensors"]] == [1, 2, 3] and meta["sensors"][0]["address"] is None
    md = pq.read_metadata(recording.capture_path(w.run_dir, TARGETS[0].point_id)).metadata
    assert md[b"ciuav.recording_schema"] == b"1"


@pytest.mark.parametrize("layout,secondary,pos_first", [("full", 0, False), ("full", 1, False), ("full", 2, False),
                                                        ("lltf", 0, True), ("lltf", 1, False)])
def test_decodes_full_buffers_secondary_channels_and_the_old_order(tmp_path, layout, secondary, pos_first):
    rng = np.random.default_rng(1)
    w = new_writer(tmp_path, subcarrier_order=ORDER_POS_FIRST if pos_first else recording.ORDER_NEG_FIRST)
    frames = [make_frame(rng, 1, k, layout=layout, secondary=secondary, fwi=k % 2 == 1, gains=False,
                         order_pos_first=pos_first) for k in range(6)]
    w.write_capture(TARGETS[0], frames, {}, [], 1)
    got = read_run(w.run_dir).frames
    np.testing.assert_array_equal(got.csi, np.stack([f.csi for f in frames]))
    assert np.isnan(got.agc_gain).all() and np.isnan(got.truth).all() and not got.pose_valid.any()
    assert np.isnan(got.csi[1, 26]) == (secondary == 0)


def test_crash_between_temp_write_and_rename_is_cleaned_up_on_resume(tmp_path, monkeypatch):
    rng = np.random.default_rng(2)
    w = new_writer(tmp_path)
    w.write_capture(TARGETS[0], capture(rng), {}, [], 1)
    before = (w.run_dir / "meta.json").read_bytes()

    def crash(src, dst):
        raise KeyboardInterrupt  # Ctrl-C after the temporary file is complete, before the rename

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        w.write_capture(TARGETS[1], capture(rng), {}, [], 1)
    monkeypatch.undo()
    assert not list(w.run_dir.rglob(".*.tmp")), "an interrupt removes its temporary file"
    assert (w.run_dir / "meta.json").read_bytes() == before
    # What a kill -9 at that moment leaves behind: a complete temporary file that was never renamed.
    (w.run_dir / "captures" / ".point_00001.parquet.4242-0123abcd.tmp").write_bytes(b"PAR1")
    resumed = RunWriter.open(w.run_dir)
    assert not list((w.run_dir / "captures").glob(".*.tmp"))
    assert resumed.done_points() == {TARGETS[0].point_id} and resumed.problems == []
    assert len(read_run(w.run_dir).frames) == 12


def test_capture_renamed_but_not_yet_listed_is_captured_again(tmp_path, monkeypatch):
    rng = np.random.default_rng(3)
    w = new_writer(tmp_path)
    real_write = writer._write_json
    monkeypatch.setattr(writer, "_write_json", lambda *a: (_ for _ in ()).throw(KeyboardInterrupt))
    with pytest.raises(KeyboardInterrupt):
        w.write_capture(TARGETS[0], capture(rng), {}, [], 1)
    monkeypatch.setattr(writer, "_write_json", real_write)
    assert recording.capture_path(w.run_dir, TARGETS[0].point_id).exists()
    resumed = RunWriter.open(w.run_dir)
    assert resumed.done_points() == set() and len(read_run(w.run_dir).frames) == 0
    frames = capture(rng, 2)
    resumed.write_capture(TARGETS[0], frames, {}, [], 2)
    assert read_run(w.run_dir).frames.seq.tolist() == [f.seq for f in frames]


KILLER = """
import sys, numpy as np
sys.path.insert(0, sys.argv[2]); sys.path.insert(0, sys.argv[3])
from test_recording import GRID, TARGETS, capture, new_writer
from collector.recording import RunWriter
from pathlib import Path
w = new_writer(Path(sys.argv[1]), name="killed")
rng = np.random.default_rng(0)
print("ready", flush=True)
for attempt in range(1, 10_000):
    for t in TARGETS:
        w.write_capture(t, capture(rng, 30), {}, [], attempt)
"""


def test_kill_9_at_a_random_moment_never_leaves_a_corrupt_run(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", KILLER, str(tmp_path), str(ROOT / "tests"), str(ROOT)],
                            stdout=subprocess.PIPE, cwd=ROOT)
    assert proc.stdout.readline().strip() == b"ready"
    time.sleep(0.4 + np.random.default_rng().random() * 0.4)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    w = RunWriter.open(tmp_path / "killed")
    assert w.problems == [] and w.done_points(), "some captures finished before the kill"
    frames = read_run(w.run_dir).frames
    assert set(np.unique(frames.point_id)) == w.done_points()
    assert len(frames) == 90 * len(w.done_points())


def test_recapture_replaces_the_file_and_is_logged(tmp_path):
    rng = np.random.default_rng(4)
    w = new_writer(tmp_path)
    w.write_capture(TARGETS[0], capture(rng, 5), {}, [2], 1)
    second = capture(rng, 2)
    w.write_capture(TARGETS[0], second, {}, [], 2)
    got = read_run(w.run_dir).frames
    assert len(got) == 6 and (got.attempt == 2).all()
    np.testing.assert_array_equal(got.csi, np.stack([f.csi for f in second]))
    meta = w.meta
    assert [r["attempt"] for r in meta["progress"]["recaptures"]] == [2]
    assert meta["progress"]["missing_sensors"]["0"] == []
    assert not list((w.run_dir / "captures").glob(".*"))


def test_meta_json_keeps_one_line_per_capture_record(tmp_path):
    rng = np.random.default_rng(6)
    w = new_writer(tmp_path)
    for t in TARGETS[:3]:
        w.write_capture(t, capture(rng), {}, [], 1, info={"frames": {"1": 4}, "sensors": {"1": {"bad": 0}}})
    text = (w.run_dir / "meta.json").read_text()
    assert json.loads(text) == w.meta
    records = [line for line in text.splitlines() if '"sha256"' in line]
    assert len(records) == 3 and all(line.rstrip(",").endswith("}}}") for line in records)


@pytest.mark.parametrize("fail_on", ["capture", "meta"])
def test_disk_full_raises_clearly_and_leaves_previous_files_intact(tmp_path, monkeypatch, fail_on):
    rng = np.random.default_rng(5)
    w = new_writer(tmp_path)
    w.write_capture(TARGETS[0], capture(rng), {}, [], 1)
    snapshot = {p: p.read_bytes() for p in w.run_dir.rglob("*") if p.is_file()}
    before = w.meta
    real_fsync = os.fsync

    def fsync(fd):
        name = os.readlink(f"/proc/self/fd/{fd}")
        if (".point_" in name) == (fail_on == "capture") and name.endswith(".tmp"):
            raise OSError(errno.ENOSPC, "No space left on device")
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(RecordingWriteError, match="ENOSPC.*No space left on device.*intact") as info:
        w.write_capture(TARGETS[1], capture(rng), {}, [], 1)
    assert info.value.errno == errno.ENOSPC
    assert not list(w.run_dir.rglob(".*.tmp")), "the temporary file is removed"
    for p, data in snapshot.items():
        assert p.read_bytes() == data, p
    assert w.done_points() == {TARGETS[0].point_id}
    assert w.meta == before, "a failed write leaves the writer's meta as it was (nothing shared was changed)"
    monkeypatch.undo()
    assert RunWriter.open(w.run_dir).done_points() == {TARGETS[0].point_id}
    assert len(read_run(w.run_dir).frames) == 12


def test_truncated_capture_is_a_clear_error_and_is_requeued_on_resume(tmp_path):
    rng = np.random.default_rng(6)
    w = new_writer(tmp_path)
    for t in TARGETS[:2]:
        w.write_capture(t, capture(rng), {}, [], 1)
    path = recording.capture_path(w.run_dir, TARGETS[1].point_id)
    path.write_bytes(path.read_bytes()[:-40])
    with pytest.raises(RecordingError, match=r"point_00001\.parquet.*unreadable parquet"):
        read_run(w.run_dir, strict=True)
    lenient = read_run(w.run_dir)  # the default: the bad capture is reported, the rest is read
    assert len(lenient.frames) == 12 and len(lenient.problems) == 1 and "point_00001" in lenient.problems[0]
    resumed = RunWriter.open(w.run_dir)
    assert resumed.done_points() == {TARGETS[0].point_id}
    assert len(resumed.problems) == 1 and "point_00001.parquet" in resumed.problems[0]
    assert path.with_name(path.name + ".corrupt").exists() and not path.exists()
    assert len(read_run(w.run_dir).frames) == 12


@pytest.mark.parametrize("edit,field,value", [
    (lambda m: m.update(schema_version=2), "schema_version", "2"),
    (lambda m: m.update(status="flying"), "status", "'flying'"),
    (lambda m: m["progress"]["done"].append(99999), r"progress\.done\[1\]", "99999"),
    (lambda m: m.pop("session"), "session", "missing"),
    (lambda m: m["grid"]["capture"].update(frames=-5), r"grid\.capture\.frames", "-5"),
    (lambda m: m["csi"].update(subcarrier_order="natural"), r"csi\.subcarrier_order", "'natural'"),
])
def test_edited_meta_json_names_the_field_and_value(tmp_path, edit, field, value):
    w = new_writer(tmp_path)
    w.write_capture(TARGETS[0], capture(np.random.default_rng(7)), {}, [], 1)
    meta = json.loads((w.run_dir / "meta.json").read_text())
    edit(meta)
    (w.run_dir / "meta.json").write_text(json.dumps(meta))
    for load in (read_run, RunWriter.open):
        with pytest.raises(RecordingError, match=rf"meta\.json.*{field}.*{value}"):
            load(w.run_dir)


def test_broken_json_and_foreign_parquet_give_clear_errors(tmp_path):
    w = new_writer(tmp_path)
    w.write_capture(TARGETS[0], capture(np.random.default_rng(8)), {}, [], 1)
    path = recording.capture_path(w.run_dir, 0)
    table = pq.read_table(path)
    pq.write_table(table.drop_columns(["rssi"]), path)
    with pytest.raises(RecordingError, match=r"point_00000\.parquet: rssi: column missing"):
        read_run(w.run_dir, strict=True)
    pq.write_table(table.replace_schema_metadata({b"ciuav.recording_schema": b"9"}), path)
    with pytest.raises(RecordingError, match=r"point_00000\.parquet.*recording_schema.*b'9'"):
        read_run(w.run_dir, strict=True)
    (w.run_dir / "meta.json").write_text('{"schema_version": 1,')
    with pytest.raises(RecordingError, match=r"meta\.json.*not valid JSON"):
        read_run(w.run_dir)
    with pytest.raises(RecordingError, match="not a recording folder"):
        read_run(tmp_path)


@pytest.mark.parametrize("name", ["..", "../escape", "/tmp/abs", "a/b", "a\\b", "", ".hidden", "x\0y"])
def test_path_escaping_run_names_are_rejected(tmp_path, name):
    with pytest.raises(RecordingError, match="run name"):
        safe_run_dir(tmp_path, name)
    with pytest.raises(RecordingError, match="run name"):
        new_writer(tmp_path, name=name or " ")
    assert list(tmp_path.iterdir()) == []


def test_bad_calls_are_refused_without_touching_disk(tmp_path):
    rng = np.random.default_rng(9)
    w = new_writer(tmp_path, name="run")
    with pytest.raises(RecordingError, match="already exists"):
        new_writer(tmp_path, name="run")
    frames = capture(rng)
    with pytest.raises(RecordingError, match=r"labels\.pose_x: must hold one value per frame"):
        w.write_capture(TARGETS[0], frames, {"pose_x": np.zeros(3)}, [], 1)
    with pytest.raises(RecordingError, match=r"labels\.pos_x: unknown label"):
        w.write_capture(TARGETS[0], frames, {"pos_x": np.zeros(12)}, [], 1)
    with pytest.raises(RecordingError, match="not a target"):
        w.write_capture(TARGETS[0].__class__(0, 0, 0, 0, 9.0, 9.0, 1.0), frames, {}, [], 1)
    frames[3].raw = frames[3].raw[:50]
    with pytest.raises(RecordingError, match=r"frames\[3\]\.raw.*50"):
        w.write_capture(TARGETS[0], frames, {}, [], 1)
    with pytest.raises(RecordingError, match="status"):
        w.set_status("done")
    with pytest.raises(RecordingError, match="progress.*managed"):
        w.update(progress={})
    assert w.done_points() == set() and not list((w.run_dir / "captures").iterdir())


def test_status_update_and_many_runs(tmp_path):
    rng = np.random.default_rng(10)
    dirs = []
    for session in (0, 1):
        w = new_writer(tmp_path, session=session, name=f"run{session}")
        for t in TARGETS[: 2 + session]:
            w.write_capture(t, capture(rng, 2), {}, [], 1)
        w.set_status("complete", reason="all points")
        w.update(notes="door open", battery=[87, 40])
        dirs.append(w.run_dir)
    meta = RunWriter.open(dirs[1]).meta
    assert meta["status"] == "complete" and meta["status_info"]["reason"] == "all points"
    assert meta["notes"] == "door open" and meta["battery"] == [87, 40]
    f = read_runs(dirs)
    assert len(f) == 6 * 2 + 6 * 3 and f.run.tolist() == [0] * 12 + [1] * 18
    assert (f.session == f.run).all() and [m["name"] for m in f.meta] == ["run0", "run1"]
    assert len(read_runs([])) == 0


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(0, 3), layout=st.sampled_from(["lltf", "full"]),
       secondary=st.sampled_from([0, 1, 2]), gains=st.booleans(), fwi=st.booleans(), with_labels=st.booleans())
def test_property_random_frames_round_trip(seed, n, layout, secondary, gains, fwi, with_labels):
    rng = np.random.default_rng(seed)
    target = TARGETS[int(rng.integers(len(TARGETS)))]
    frames = capture(rng, n, layout=layout, secondary=secondary, gains=gains, fwi=fwi)
    for f in frames:
        f.seq, f.rssi = int(rng.integers(0, 2**31)), int(rng.integers(-128, 0))
    labels = labels_for(rng, len(frames), target) if with_labels else {}
    with tempfile.TemporaryDirectory() as tmp:
        w = new_writer(Path(tmp))
        w.write_capture(target, frames, labels, [], 1)
        got = read_run(w.run_dir).frames
    nan3 = np.full(len(frames), np.nan)
    want_labels = labels or {**{k: nan3 for k in ("pose_x", "pose_y", "pose_z", "true_x", "true_y", "true_z")},
                             "pose_valid": np.zeros(len(frames), bool), "in_tolerance": np.zeros(len(frames), bool)}
    assert_frames_equal(got, frames, want_labels, target)


def test_frame_problems_by_column_match_the_per_frame_check():
    """The column-wise check (the mission's hot path) says exactly what `frame_problem` says of each frame:
    None for good frames (with and without gains), the field for an out-of-range, mistyped or non-finite one."""
    from dataclasses import replace

    from collector.recording.capture import frame_problem, frame_problems

    rng = np.random.default_rng(4)
    good = capture(rng, 6) + capture(rng, 2, gains=False)
    assert frame_problems(good) == [None] * len(good) == [frame_problem(f) for f in good]
    bad_values = {"rssi": 40000, "seq": 10**20, "agc_gain": np.int16(3), "cwb": True, "host_time": float("nan"),
                  "mac": None, "timestamp": -2**63 - 1}
    for field, value in bad_values.items():
        frames = list(good)
        frames[5] = replace(frames[5], **{field: value})
        got = frame_problems(frames)
        assert got == [frame_problem(f) for f in frames]
        if field != "agc_gain":  # a numpy integer in range fits its column: only the per-frame check sees that
            assert got[5] is not None and got[5].startswith(field) and got.count(None) == len(frames) - 1
