"""`localize evaluate`, `train`, `predict` end to end on a small simulated set (tiny training budgets)."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from collector.grid_file import load_grid
from collector.sim.direct import simulate_run
from localization import cli
from localization.evaluate import EXPERIMENTS, EvalSettings, run_experiments, write_report
from localization.smalldata import SmallSetSpec
from localization.train import TrainConfig

ROOT = Path(__file__).resolve().parents[1]
METRICS = ("mean_error_m", "median_error_m", "p80_error_m", "p90_error_m", "rmse_m", "mse_m2", "mae_axis_m", "r2")


@pytest.fixture(scope="module")
def sessions(tmp_path_factory):
    out = tmp_path_factory.mktemp("rec")
    grid = load_grid(ROOT / "grids" / "quick.yaml")
    return [simulate_run(grid, out, session=s, seed=2, frames=40, name=f"s{s}") for s in range(3)]


SMALL = SmallSetSpec(n_train=150, n_test=30, train_positions=60, test_seen=24, nx=4, ny=4)


def tiny() -> EvalSettings:
    return EvalSettings(models=("sis-mobilenet", "single-task", "loclite", "sslul", "knn"), seeds=2,
                        max_train=600, max_test=300, side_max_train=300, jobs=2,  # through the worker pool
                        train_config=TrainConfig(epochs=2, min_steps=0, patience_steps=None, progress=False,
                                                 batch_size=128),
                        small_spec=SMALL, small_models=("sis-resnet", "loclite", "knn", "knn1"),
                        baseline_kwargs={"loclite": {"epochs": 3, "max_gp_points": 200, "gp_hyper_points": 100},
                                         "sslul": {"pretrain_epochs": 2, "finetune_epochs": 2}})


def test_every_experiment_writes_report_and_metrics(sessions, tmp_path):
    results = run_experiments(sessions[:2], sessions[2:], tiny(), log=lambda m: None)
    report = write_report(results, tmp_path / "report")
    metrics = json.loads((tmp_path / "report" / "metrics.json").read_text())
    ex = metrics["experiments"]
    assert set(ex) == set(EXPERIMENTS)
    for name in ("sis-mobilenet", "single-task", "loclite", "sslul", "knn"):
        row = ex["models"][name]
        assert row["seeds"] == [0, 1] and row["n"] == 300
        assert all(k in row["mean"] or k == "mae_axis_m" for k in METRICS) and len(row["mae_axis_m"]) == 3
        assert all(np.isfinite(row["mean"][k]) for k in ("mean_error_m", "rmse_m"))
        assert row["mean"]["mse_m2"] == pytest.approx(np.mean([r["rmse_m"] ** 2 for r in row["per_seed"]]))
    assert len(ex["models"]["sis-mobilenet"]["sensor_weights"]) == 3
    assert set(ex["ablation"]) == {"none", "dac", "hampel", "both"}
    assert set(ex["train_share"]) == {"25%", "50%", "75%", "100%"}
    assert set(ex["sensors"]["one_model"]) == {"{3}", "{1}", "{1,3}", "{1,2,3}"}
    assert set(ex["sensors"]["per_config"]) == set(ex["sensors"]["one_model"])
    assert {metrics["side_model"], "knn"} <= set(ex["held_out_points"]) and metrics["side_model"] == "sis-resnet"
    assert ex["train_share"]["25%"]["per_seed"][0]["n_train"] < ex["train_share"]["100%"]["per_seed"][0]["n_train"]
    assert metrics["data"]["test_runs"] and metrics["data"]["dac"] == ["absolute"]
    small = ex["small_data"]
    assert {"sis-resnet", "loclite", "knn", "knn1"} <= set(small) and small["knn1"]["n"] == 30
    assert "3-fold CV" in small["sis-resnet"]["chosen"][0] and "memory" in small["sis-resnet"]["chosen"][0]
    assert small["knn"]["chosen"][0].startswith("k=") and "24 at positions seen" in small["note"]
    assert small["sis-resnet"]["per_seed"][0]["n_train"] == 150  # refitted on every training sample
    assert "leave-one-session-out" in ex["models"]["knn"]["chosen"][0]
    assert metrics["data"]["train_sessions"] == [0, 1] and metrics["data"]["test_sessions"] == [2]
    text = report.read_text()
    for section in ("## 1. Models", "## 2. Ablation", "## 3. Training share", "## 4. Sensor", "## 5. Held-out",
                    "## 6. Small data", "chosen on validation", "Trained on session(s) 0, 1"):
        assert section in text
    for fig in ("cdf_models", "models", "ablation", "train_share", "sensors", "held_out_points", "small_data"):
        assert (tmp_path / "report" / f"{fig}.png").stat().st_size > 1000
        assert (tmp_path / "report" / f"{fig}.pdf").read_bytes().startswith(b"%PDF")


def test_evaluate_without_recordings_is_a_clear_message(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match="no recordings under"):
        cli.main(["evaluate"])


def test_unknown_model_fails_before_training(sessions, capsys):
    assert cli.main(["evaluate", "--train", str(sessions[0]), "--models", "svm"]) == 2
    assert "unknown model 'svm'" in capsys.readouterr().err


def test_cli_default_runs_train_and_predict(sessions, tmp_path, monkeypatch, capsys):
    """No --train: the runs under ./recordings/ (session split); then a checkpoint and predictions."""
    rec = tmp_path / "recordings"
    rec.mkdir()
    for s in sessions[:2]:
        (rec / s.name).symlink_to(s)
    monkeypatch.chdir(tmp_path)
    assert cli.main(["evaluate", "--models", "knn", "--seeds", "1", "--experiments", "models",
                     "--max-train", "400", "--max-test", "200", "--out", "rep"]) == 0
    m = json.loads((tmp_path / "rep" / "metrics.json").read_text())
    assert "session split" in m["data"]["note"] and m["experiments"]["models"]["knn"]["n"] == 200
    model = tmp_path / "m.pt"
    # As a user runs it: in a fresh process (in this one, after the worker-pool tests, it ran for minutes).
    done = subprocess.run([str(Path(sys.executable).parent / "localize"), "train", "--model", "auto", "--epochs", "1",
                           "--out", str(model)], cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    said = done.stdout
    assert all(f"sis-{b}: validation mean error" in said for b in ("mobilenet", "resnet", "inception"))
    assert "(lowest validation mean error of sis-mobilenet, sis-resnet, sis-inception)" in said
    out = tmp_path / "p.csv"
    assert cli.main(["predict", "--model", str(model), "--runs", str(sessions[2]), "--out", str(out)]) == 0
    lines = (tmp_path / "p.csv").read_text().splitlines()
    assert lines[0].startswith("run,session,point_id") and len(lines) > 100
    with pytest.raises(SystemExit, match="only neural models"):
        cli.main(["train", "--model", "knn", "--out", str(model)])
