"""`collect --drone tello --tello-host 127.0.0.1`: stock djitellopy flies a small mission against the Tello
emulator (commands, state packets and H.264 video over real UDP), with the simulated sensors."""

import gc
import logging
from pathlib import Path

import pytest

dt = pytest.importorskip("djitellopy.tello")

from _tello import tello_ports  # noqa: E402

from collector.collect import CollectOptions, collect  # noqa: E402
from collector.recording import read_run  # noqa: E402
from collector.sim.tello_emulator import h264_available  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(not h264_available(), reason="this PyAV build has no H.264 encoder")
def test_small_mission_through_djitellopy_and_the_emulator(tmp_path):
    with tello_ports(wait_s=30.0):
        dt.Tello.LOGGER.setLevel(logging.WARNING)
        dt.drones.pop("127.0.0.1", None)  # a stale entry from an earlier Tello in this process
        result = collect(CollectOptions(grid=ROOT / "grids" / "quick.yaml", drone="tello", tello_host="127.0.0.1",
                                        emulator_speed=3.0, out=tmp_path, progress=False, rerun=False))
        # djitellopy keeps one reply list per host IP and a Tello's __del__ deletes it: finalise ours now,
        # not in the middle of a later test's Tello on the same IP.
        gc.collect()
        dt.drones.pop("127.0.0.1", None)
    run = read_run(result.run_dir)
    assert run.meta["status"] == "complete" and run.meta["drone"] == "tello"
    assert len(run.meta["progress"]["done"]) == len(run.grid.targets())
    f = run.frames
    for sid in (1, 2, 3):
        assert (f.sensor_id == sid).sum() >= 0.8 * 100 * len(run.grid.targets())
    # The labels came from the video decoded by djitellopy: still close to the simulator's truth.
    ok = f.pose_valid
    assert ok.mean() > 0.8  # video over H.264 at 3x speed: some frames arrive late or not at all
    err = ((f.pose[ok, :2] - f.truth[ok, :2]) ** 2).sum(axis=1) ** 0.5
    assert sorted(err)[len(err) // 2] < 0.03
