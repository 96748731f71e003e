"""`localize simulate` (through the rig) and `localize train`: a checkpoint records the runs' real capture rate."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from localization import cli
from localization.checkpoint import load_checkpoint

QUICK = Path(__file__).resolve().parents[1] / "grids" / "quick.yaml"


def _grid_at(tmp_path: Path, rate_hz: float) -> Path:
    data = yaml.safe_load(QUICK.read_text())
    data["capture"]["rate_hz"] = rate_hz
    path = tmp_path / f"quick_{rate_hz:g}hz.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


def _simulate(tmp_path: Path, rate_hz: float, name: str) -> Path:
    assert cli.main(["simulate", "--grid", str(_grid_at(tmp_path, rate_hz)), "--frames", "20", "--name", name,
                     "--out", str(tmp_path / "rec")]) == 0
    return tmp_path / "rec" / name


def test_checkpoint_stores_the_capture_rate(tmp_path):
    run = _simulate(tmp_path, 25.0, "slow")
    model = tmp_path / "m.pt"
    assert cli.main(["train", "--train", str(run), "--model", "sis-mobilenet", "--epochs", "1",
                     "--out", str(model)]) == 0
    assert load_checkpoint(model).meta["rate_hz"] == 25.0  # not the 50 Hz every checkpoint used to claim


def test_runs_at_different_rates_are_named(tmp_path):
    runs = [_simulate(tmp_path, 25.0, "slow"), _simulate(tmp_path, 50.0, "fast")]
    assert cli.capture_rate(runs[:1]) == 25.0
    with pytest.raises(SystemExit, match=r"different rates: 25 Hz: .*slow; 50 Hz: .*fast"):
        cli.capture_rate(runs)
