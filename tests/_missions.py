"""Shared by the mission, fault and soak tests: fly the quick grid through `collect`, check the run."""

from pathlib import Path

import numpy as np
import yaml

from collector.collect import CollectOptions, collect
from collector.grid_file import load_grid
from collector.recording import read_run

ROOT = Path(__file__).resolve().parents[1]
QUICK = ROOT / "grids" / "quick.yaml"


def fly(out: Path, **kw):
    kw.setdefault("rerun", False)
    return collect(CollectOptions(grid=kw.pop("grid", QUICK), out=out, progress=False, **kw))


def states(result) -> list[str]:
    return [new for _, _, new, _ in result.stats.transitions]


def check_run(run_dir: Path, frames_per_sensor: int = 100, sensors=(1, 2, 3), min_share: float = 0.8):
    """Every point captured once, every file readable, no duplicate frames, finite gains."""
    run = read_run(run_dir)
    assert run.meta["status"] == "complete"
    assert sorted(run.meta["progress"]["done"]) == sorted(t.point_id for t in run.grid.targets())
    f = run.frames
    for pid in np.unique(f.point_id):
        for sid in sensors:
            sel = (f.point_id == pid) & (f.sensor_id == sid)
            assert min_share * frames_per_sensor <= sel.sum() <= frames_per_sensor, (pid, sid, sel.sum())
            assert len(np.unique(f.seq[sel])) == sel.sum()  # no duplicates
    assert np.isfinite(f.agc_gain).all() and np.isfinite(f.fft_gain).all()
    return run


def write_two_point_grid(path: Path, name: str, frames: int) -> Path:
    """The quick grid cut to two points 0.5 m apart at 1.2 m, `frames` per capture, written to `path`."""
    d = load_grid(QUICK).to_dict()
    d["name"], d["area"]["points"], d["area"]["size"], d["heights"] = name, [2, 1], [0.5, 0.0], [1.2]
    d["capture"]["frames"] = frames
    path.write_text(yaml.safe_dump(d))
    return path
