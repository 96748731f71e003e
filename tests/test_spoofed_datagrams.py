"""Datagrams forged from a sensor's own address (issue 14, item 4): a line whose header value fits no column
and a DONE sent long before the last frame could be due. Neither may end a flight or cut a capture short; both
are counted in meta.json (per capture and per sensor) and in the end summary."""

import json
from pathlib import Path

import pytest
from _missions import check_run, write_two_point_grid
from _spoofing import Sent, spoof_after_each_frame

from collector.collect import CollectOptions, collect, format_summary

FRAMES = 50


@pytest.fixture
def small_grid(tmp_path) -> Path:
    return write_two_point_grid(tmp_path / "spoof.yaml", "spoof", FRAMES)


def spoof(monkeypatch, after: int = 10, rssi: int = 40000) -> dict:
    """Every sensor's socket also sends, once `after` frames of a capture went out: one well-formed line with
    `rssi` out of any column's range and a DONE claiming the capture is over."""
    sent = {"lines": 0, "dones": 0}

    def forge(f: Sent) -> None:
        if f.n == after:
            f.forge_line(rssi=rssi)
            f.forge_done(after)
            sent["lines"] += 1
            sent["dones"] += 1

    spoof_after_each_frame(monkeypatch, forge)
    return sent


@pytest.mark.parametrize("rssi", [40000, 10**20], ids=["int16-overflow", "int64-overflow"])
def test_forged_done_and_out_of_range_line_neither_abort_nor_cut_a_capture(tmp_path, small_grid, monkeypatch,
                                                                          rssi):
    sent = spoof(monkeypatch, rssi=rssi)
    result = collect(CollectOptions(grid=small_grid, out=tmp_path, progress=False, rerun=False))
    assert sent["dones"] >= 6 and sent["lines"] >= 6  # 3 sensors x 2 points
    run = check_run(result.run_dir, frames_per_sensor=FRAMES)  # complete, >= 80 % of the frames everywhere
    assert (run.frames.rssi < 0).all()  # the forged line is nowhere
    meta = json.loads((result.run_dir / "meta.json").read_text())
    for pid in meta["progress"]["done"]:
        rec = meta["progress"]["captures"][str(pid)]
        # On the simulator's lockstep clock the client's poll answers "not finished" until the last frame is due,
        # so the forged DONE never reaches the mission (its early-DONE count stays 0 here; real sensors count it).
        assert rec["short_sensors"] == [] and rec["expected_frames"] == FRAMES
        dropped = sum(c["out_of_range"] + c["bad"] for c in rec["sensors"].values())
        assert dropped >= 3, rec  # one forged line per sensor, counted where it was dropped
        assert all(n >= 0.8 * FRAMES for n in rec["frames"].values())
        assert len(rec["sha256"]) == 64 and rec["rows"] == sum(rec["frames"].values())
    s = result.summary
    assert s["short_sensor_points"] == 0
    assert sum(c["out_of_range"] + c["bad"] for c in s["client_per_sensor"].values()) >= 6
    assert "early DONEs ignored" in format_summary(result)


def test_a_capture_still_short_after_its_retries_is_recorded_short(tmp_path, small_grid):
    """30 % loss on every sensor: ~35 of 50 frames, under min_sensor_share 0.8 after both retries. The capture
    is kept (most of the frames are there) but never silently: meta.json lists the short sensors."""
    result = collect(CollectOptions(grid=small_grid, out=tmp_path, progress=False, rerun=False,
                                    world={"loss_probability": 0.3}))
    meta = json.loads((result.run_dir / "meta.json").read_text())
    shorts = {pid: rec["short_sensors"] for pid, rec in meta["progress"]["captures"].items()}
    assert shorts and all(shorts.values()), shorts
    assert result.summary["short_sensor_points"] == sum(len(v) for v in shorts.values()) >= 2
    for rec in meta["progress"]["captures"].values():
        assert all(rec["sensors"][str(sid)]["lost"] > 0 for sid in rec["short_sensors"])
