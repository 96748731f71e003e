"""A dataset knows its capture rate (checkpoints used to say 50 Hz whatever the grid said)."""

from pathlib import Path

import yaml

from collector.grid_file import parse_grid
from collector.sim.direct import simulate_run
from localization.dataset import load_dataset

ROOT = Path(__file__).resolve().parents[1]


def test_rate_comes_from_the_grid(tmp_path):
    data = yaml.safe_load((ROOT / "grids" / "quick.yaml").read_text())
    data["capture"]["rate_hz"] = 20
    run = simulate_run(parse_grid(data, "quick-20hz"), tmp_path, frames=12, name="r20")
    ds = load_dataset([run])
    assert len(ds) > 0 and ds.info["rate_hz"] == 20.0
