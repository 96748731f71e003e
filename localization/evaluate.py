"""`localize evaluate`: the paper's experiments on recorded sessions, one report folder.

Experiments (each one table and one figure in `report.md`):
1. models: CDF of errors for SiS with each backbone against single-task, LocLite, SSLUL and kNN;
2. ablation: none / DAC / Hampel / both (SiS-MobileNet);
3. training share: 25, 50, 75, 100 % of the training samples;
4. sensors: {3}, {1}, {1,3}, {1,2,3}, as one SiS model evaluated with sensors missing and as
   models trained per configuration;
5. held-out points: positions never seen in training (the paper does not test this).
Models are selected (early stopping) on a validation split cut from the training data only; the
test set is touched once, for the numbers. By default the training set is subsampled to the
paper's N = 10,000 samples and the test set to 10,000 (`--full` uses everything).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from localization.dataset import Dataset, DatasetSettings, load_dataset
from localization.metrics import cdf, errors, localization_metrics
from localization.models import zoo
from localization.signal import Preprocess
from localization.splits import Split, by_points, default_split, subsample, validation_split
from localization.train import TrainConfig

EXPERIMENTS = ("models", "ablation", "train_share", "sensors", "held_out_points")
SENSOR_CONFIGS = ((3,), (1,), (1, 3), (1, 2, 3))
SHARES = (0.25, 0.5, 0.75, 1.0)
HEADLINE = ("mean_error_m", "median_error_m", "p90_error_m", "rmse_m", "r2")


@dataclass
class EvalSettings:
    models: tuple[str, ...] = zoo.ALL_MODELS
    seeds: int = 3
    experiments: tuple[str, ...] = EXPERIMENTS
    max_train: int | None = 10_000
    max_test: int | None = 10_000
    # The fast preset, shortened for the many trainings of a report (early stopping still decides).
    train_config: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=12, patience=4, progress=False))
    side_seeds: int = 1  # seeds for experiments 2-5 (the headline experiment 1 uses `seeds`)
    side_max_train: int | None = 5_000  # experiments 2-5 train on at most this many samples
    baseline_kwargs: dict = field(default_factory=dict)  # e.g. {"loclite": {"epochs": 20}}


@dataclass
class Data:
    train: Dataset
    val: Dataset
    test: Dataset
    note: str


def _cap(idx: np.ndarray, n: int | None, seed: int) -> np.ndarray:
    return idx if n is None or len(idx) <= n else subsample(idx, n / len(idx), seed)


def prepare(train_runs: list[Path], test_runs: list[Path] | None, preprocess: Preprocess,
            s: EvalSettings, split: str = "default") -> Data:
    """Datasets for one preprocessing variant: explicit test runs, or the default split of train_runs."""
    ds_settings = DatasetSettings(preprocess=preprocess)
    if test_runs:
        tr = load_dataset(train_runs, ds_settings)
        te = load_dataset(test_runs, ds_settings)
        train_idx, val_idx = validation_split(tr, np.arange(len(tr)))
        sp = Split(train_idx, val_idx, np.arange(len(te)), "runs", "given --train / --test runs")
        train, val, test = tr.subset(sp.train), tr.subset(sp.val), te
    else:
        ds = load_dataset(train_runs, ds_settings)
        sp = by_points(ds) if split == "points" else default_split(ds)
        train, val, test = ds.subset(sp.train), ds.subset(sp.val), ds.subset(sp.test)
    n_tr, n_te = len(train), len(test)
    train = train.subset(_cap(np.arange(n_tr), s.max_train, 0))
    val = val.subset(_cap(np.arange(len(val)), s.max_train and s.max_train // 4, 0))
    test = test.subset(_cap(np.arange(n_te), s.max_test, 0))
    note = (f"{sp.kind} split ({sp.note}); train {len(train)} of {n_tr} samples, validation {len(val)}, "
            f"test {len(test)} of {n_te}")
    return Data(train, val, test, note)


def fit_and_score(name: str, data: Data, seed: int, s: EvalSettings, train: Dataset | None = None,
                  test_mask: np.ndarray | None = None) -> dict:
    train = train if train is not None else data.train
    model = zoo.make(name, s.train_config, **s.baseline_kwargs.get(name, {}))
    t0 = time.perf_counter()
    model.fit(train.X, train.mask, train.y, data.val.X, data.val.mask, data.val.y, seed=seed)
    fit_s = time.perf_counter() - t0
    mask = data.test.mask if test_mask is None else test_mask
    X = np.where(mask[:, :, None], data.test.X, 0.0).astype(np.float32)
    rows = mask.any(axis=1)
    t0 = time.perf_counter()
    pred = model.predict(X[rows], mask[rows])
    m = localization_metrics(data.test.y[rows], pred)
    m.update(seed=seed, train_wall_s=round(fit_s, 2), predict_wall_s=round(time.perf_counter() - t0, 3),
             n_train=len(train))
    w = getattr(model, "sensor_weights", lambda: None)()
    if w is not None:
        m["sensor_weights"] = [float(v) for v in np.asarray(w).ravel()]
    m["_errors"] = errors(data.test.y[rows], pred)
    m["_model"] = model
    return m


def summarise(runs: list[dict]) -> dict:
    """Per-seed metrics -> mean and std of every scalar metric, plus the per-seed rows."""
    keys = [k for k, v in runs[0].items() if isinstance(v, (int, float)) and not k.startswith("_")]
    out = {"seeds": [r["seed"] for r in runs], "n": runs[0]["n"],
           "mean": {k: float(np.mean([r[k] for r in runs])) for k in keys},
           "std": {k: float(np.std([r[k] for r in runs])) for k in keys},
           "mae_axis_m": np.mean([r["mae_axis_m"] for r in runs], axis=0).tolist(),
           "per_seed": [{k: v for k, v in r.items() if not k.startswith("_")} for r in runs]}
    if "sensor_weights" in runs[0]:
        out["sensor_weights"] = np.mean([r["sensor_weights"] for r in runs], axis=0).tolist()
    return out


def run_experiments(train_runs: list[Path], test_runs: list[Path] | None, s: EvalSettings,
                    log=print) -> dict:
    t_start = time.perf_counter()
    results: dict = {"experiments": {}, "seeds": list(range(s.seeds)), "side_seeds": list(range(s.side_seeds))}
    base = prepare(train_runs, test_runs, Preprocess(), s)
    if len(base.train) == 0 or len(base.test) == 0:
        raise ValueError(f"no samples to train or test on ({base.note})")
    results["data"] = {"note": base.note, "n_train": len(base.train), "n_val": len(base.val),
                       "n_test": len(base.test), "sensor_ids": list(base.train.sensor_ids),
                       "dac": base.train.info.get("dac_applied"), "dac_note": base.train.info.get("dac_note", ""),
                       "train_runs": [str(p) for p in train_runs], "test_runs": [str(p) for p in test_runs or []]}
    log(f"data: {base.note}")
    curves: dict = {}
    side = range(s.side_seeds)

    def exp(name: str) -> bool:
        return name in s.experiments

    if exp("models"):
        table = {}
        for name in s.models:
            runs = [fit_and_score(name, base, seed, s) for seed in range(s.seeds)]
            table[name] = summarise(runs)
            curves.setdefault("models", {})[name] = np.concatenate([r["_errors"] for r in runs])
            log(f"[models] {name}: mean error {table[name]['mean']['mean_error_m']:.3f} m "
                f"(+- {table[name]['std']['mean_error_m']:.3f}) over seeds {list(range(s.seeds))}")
        results["experiments"]["models"] = table

    def side_data(data: Data) -> Data:
        """Experiments 2-5 train on at most `side_max_train` samples (same test set)."""
        idx = _cap(np.arange(len(data.train)), s.side_max_train, 1)
        return Data(data.train.subset(idx), data.val, data.test, data.note)

    side_base = side_data(base)
    if len(side_base.train) < len(base.train):
        results["data"]["side_note"] = (f"experiments 2-5 train on {len(side_base.train)} of the "
                                        f"{len(base.train)} training samples")
    side_ref: dict[int, dict] = {}

    def sis(seed: int, data: Data | None = None, **kw) -> dict:
        """SiS-MobileNet for the side experiments; the reference run (no arguments) is trained once per seed."""
        if data is None and not kw and seed in side_ref:
            return side_ref[seed]
        r = fit_and_score("sis-mobilenet", data or side_base, seed, s, **kw)
        if data is None and not kw:
            side_ref[seed] = r
        return r

    if exp("ablation"):
        table = {}
        for variant in ("none", "dac", "hampel", "both"):
            data = None if variant == "both" else side_data(
                prepare(train_runs, test_runs, Preprocess.ablation(variant), s))
            runs = [sis(seed, data) for seed in side]
            table[variant] = summarise(runs)
            curves.setdefault("ablation", {})[variant] = np.concatenate([r["_errors"] for r in runs])
            log(f"[ablation] {variant}: mean error {table[variant]['mean']['mean_error_m']:.3f} m")
        results["experiments"]["ablation"] = table

    if exp("train_share"):
        table = {}
        for share in SHARES:
            runs = []
            for seed in side:
                if share == 1.0:
                    runs.append(sis(seed))
                else:
                    idx = subsample(np.arange(len(side_base.train)), share, seed)
                    runs.append(sis(seed, train=side_base.train.subset(idx)))
            table[f"{int(share * 100)}%"] = summarise(runs)
            log(f"[train_share] {share:.0%}: mean error {table[f'{int(share * 100)}%']['mean']['mean_error_m']:.3f} m")
        results["experiments"]["train_share"] = table

    if exp("sensors"):
        ids = base.train.sensor_ids
        one, per = {}, {}
        for cfg in SENSOR_CONFIGS:
            if not set(cfg) <= set(ids):
                continue
            key = "{" + ",".join(map(str, cfg)) + "}"
            keep = np.array([sid in cfg for sid in ids])
            test_mask = base.test.mask & keep[None, :]
            runs = []
            for seed in side:
                ref = sis(seed)
                r = _score_existing(ref["_model"], base, test_mask, seed)
                runs.append(r)
            one[key] = summarise(runs)
            train_cfg = side_base.train.with_sensors(cfg)
            data_cfg = Data(train_cfg, base.val.with_sensors(cfg), base.test, base.note)
            per[key] = summarise([fit_and_score("sis-mobilenet", data_cfg, seed, s, test_mask=test_mask)
                                  for seed in side])
            log(f"[sensors] {key}: one model {one[key]['mean']['mean_error_m']:.3f} m, "
                f"trained for it {per[key]['mean']['mean_error_m']:.3f} m")
        results["experiments"]["sensors"] = {"one_model": one, "per_config": per}

    if exp("held_out_points"):
        if test_runs:
            pool = list(train_runs) + list(test_runs)
        else:
            pool = list(train_runs)
        data = side_data(prepare(pool, None, Preprocess(), s, split="points"))
        table = {}
        for name in ("sis-mobilenet", "knn"):
            runs = [fit_and_score(name, data, seed, s) for seed in side]
            table[name] = summarise(runs)
            curves.setdefault("held_out_points", {})[name] = np.concatenate([r["_errors"] for r in runs])
            log(f"[held_out_points] {name}: mean error {table[name]['mean']['mean_error_m']:.3f} m")
        table["note"] = data.note
        results["experiments"]["held_out_points"] = table

    results["wall_s"] = round(time.perf_counter() - t_start, 1)
    results["_curves"] = curves
    return results


def _score_existing(model, data: Data, test_mask: np.ndarray, seed: int) -> dict:
    rows = test_mask.any(axis=1)
    X = np.where(test_mask[:, :, None], data.test.X, 0.0).astype(np.float32)
    pred = model.predict(X[rows], test_mask[rows])
    m = localization_metrics(data.test.y[rows], pred)
    m.update(seed=seed)
    return m


def write_report(results: dict, out: Path) -> Path:
    """report.md, metrics.json and PNG figures into `out`."""
    from localization.report import render

    out.mkdir(parents=True, exist_ok=True)
    curves = results.pop("_curves", {})
    clean = json.loads(json.dumps(results, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    tmp = out / "metrics.json.tmp"
    tmp.write_text(json.dumps(clean, indent=2))
    tmp.replace(out / "metrics.json")
    render(clean, {k: {n: cdf(e) for n, e in v.items()} for k, v in curves.items()}, out)
    return out / "report.md"


__all__ = ["EvalSettings", "run_experiments", "write_report", "prepare", "replace"]
