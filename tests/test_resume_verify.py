"""Resumes verify what they keep, and one run has one writer (issue 14, items 5 and 6).

A capture's sha256 and frame count go into meta.json when it is written; a resume re-reads every kept capture
in full against them and re-queues what does not match (corrupted data pages behind an intact footer, another
point's file copied in). `read_run` leaves a bad capture out and reads the rest (`strict=True` refuses). The
run folder is locked (a second writer is refused while the first lives; a dead one's lock is stale), and
meta.json's grid may not change under a run."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from collector import cli
from collector.collect import CollectOptions, collect
from collector.grid_file import load_grid
from collector.recording import RecordingError, RunWriter, capture_path, read_run

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("verify")
    d = load_grid(ROOT / "grids" / "quick.yaml").to_dict()
    d["name"], d["area"]["points"], d["area"]["size"], d["heights"] = "verify", [3, 1], [1.0, 0.0], [1.2]
    d["capture"]["frames"] = 40
    (tmp / "g.yaml").write_text(yaml.safe_dump(d))
    return collect(CollectOptions(grid=tmp / "g.yaml", out=tmp / "runs", progress=False, rerun=False)).run_dir


def _copy(run_dir: Path, tmp_path: Path) -> Path:
    return Path(shutil.copytree(run_dir, tmp_path / run_dir.name))


def _flip_middle(path: Path) -> None:
    """Corrupt data pages, keep the footer (what a footer-only check accepts)."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 3
    data[mid:mid + 2000] = bytes(b ^ 0x5A for b in data[mid:mid + 2000])
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("damage", ["data-pages", "other-point"])
def test_resume_requeues_a_capture_that_is_not_what_was_written(flown, tmp_path, damage):
    run_dir = _copy(flown, tmp_path)
    victim = capture_path(run_dir, 1)
    if damage == "data-pages":
        _flip_middle(victim)
    else:
        shutil.copy(capture_path(run_dir, 2), victim)
    with pytest.raises(RecordingError, match="point_00001"):
        read_run(run_dir, strict=True)
    lenient = read_run(run_dir)  # the rest still reads, the bad one is named
    assert set(np.unique(lenient.frames.point_id)) == {0, 2} and "point_00001" in lenient.problems[0]
    result = collect(CollectOptions(resume=run_dir, progress=False, rerun=False))
    assert result.stats.points_done == 1  # only the bad point flown again
    run = read_run(run_dir, strict=True)
    assert run.meta["status"] == "complete" and set(np.unique(run.frames.point_id)) == {0, 1, 2}
    assert "point_00001" in run.meta["progress"]["resumes"][-1]["problems"][0]
    assert (victim.parent / (victim.name + ".corrupt")).exists()


HOLDER = """
import sys, time
from collector.recording import RunWriter
w = RunWriter.open(sys.argv[1])
print("holding", flush=True)
time.sleep(60)
"""


def test_a_second_writer_is_refused_while_the_first_lives_and_a_dead_ones_lock_is_stale(flown, tmp_path, capsys):
    run_dir = _copy(flown, tmp_path)
    proc = subprocess.Popen([sys.executable, "-c", HOLDER, str(run_dir)], cwd=ROOT, stdout=subprocess.PIPE)
    try:
        assert proc.stdout.readline().strip() == b"holding"
        with pytest.raises(RecordingError, match=f"in use by another collect \\(pid {proc.pid}"):
            RunWriter.open(run_dir)
        assert cli.main(["--resume", str(run_dir), "--quiet", "--no-rerun"]) == 2
        assert f"pid {proc.pid}" in capsys.readouterr().err
    finally:
        proc.kill()
        proc.wait()
    with RunWriter.open(run_dir) as w:  # killed: its lock file is left, and stale
        assert w.done_points() == {0, 1, 2}


def test_a_grid_swapped_in_meta_json_is_refused(flown, tmp_path, capsys):
    run_dir = _copy(flown, tmp_path)
    meta_path = run_dir / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["grid"]["heights"] = [1.0]  # still a valid grid, and the same point ids: only the hash tells
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(RecordingError, match="differs from the grid this run was started with"):
        RunWriter.open(run_dir)
    assert cli.main(["--resume", str(run_dir), "--quiet", "--no-rerun"]) == 2
    assert "meta.json: grid: differs" in capsys.readouterr().err
    assert json.loads(meta_path.read_text()) == meta  # untouched
