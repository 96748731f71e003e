"""`localize evaluate`: the paper's experiments on recorded sessions, one report folder.

Experiments (each one table and one figure in `report.md`):
1. models: CDF of errors for SiS with each backbone against single-task, LocLite, SSLUL and kNN;
2. ablation: none / DAC / Hampel / both;
3. training share: 25, 50, 75, 100 % of the training samples;
4. sensors: {3}, {1}, {1,3}, {1,2,3}, as one SiS model evaluated with sensors missing and as
   models trained per configuration;
5. held-out points: positions never seen in training (the paper does not test this);
6. small data: a 1,000-sample set in the authors' npy format from the simulated world (localization.smalldata),
   imported as a user would, test from a separate capture; k-fold CV chooses, then every model refits.
Every choice (training length, kNN's k and distance, SiS's memory blend) is made on a validation split cut
from the training data only (across sessions where there are several); the test set is touched once, for
the numbers. Experiments 2-5 train `side_model` (SiS-ResNet by default: on a
CPU it trains 2.5x faster than SiS-MobileNet, whose depthwise convolutions are slow there, at the same accuracy).
By default the training set is subsampled to the paper's N = 10,000 samples and the test set to 10,000, and
experiments 2-5 train on at most 5,000 (`--full` uses everything).
"""

from __future__ import annotations

import json
import tempfile
import time
from concurrent.futures import Future
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from localization import zoo
from localization.dataset import Dataset, DatasetSettings, load_dataset
from localization.metrics import cdf, errors, localization_metrics
from localization.signal import Preprocess
from localization.smalldata import SmallSetSpec, import_small_set
from localization.splits import Split, by_points, cv_folds, default_split, subsample, validation_split
from localization.train import TrainConfig
from localization.workers import Runner, default_jobs

EXPERIMENTS = ("models", "ablation", "train_share", "sensors", "held_out_points", "small_data")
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
    train_config: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=16, patience_steps=800,
                                                                          progress=False))
    side_seeds: int = 2  # seeds for experiments 2-5 (the headline experiment 1 uses `seeds`)
    side_max_train: int | None = 5_000  # experiments 2-5 train on at most this many samples
    side_model: str = "sis-resnet"  # the SiS of experiments 2-5
    baseline_kwargs: dict = field(default_factory=dict)  # e.g. {"loclite": {"epochs": 20}}
    jobs: int = 1  # worker processes for the trainings (`localize evaluate` uses one per core)
    # Experiment 6: a small authors'-format set from the simulated world (localization.smalldata)
    small_spec: SmallSetSpec = field(default_factory=SmallSetSpec)
    small_models: tuple[str, ...] = ("sis-resnet", "loclite", "sslul", "knn", "knn1")  # single-task: time
    cv_folds: int = 3  # folds of the small-set cross-validation


@dataclass
class Data:
    train: Dataset
    val: Dataset
    test: Dataset
    note: str
    folds: list[np.ndarray] | None = None  # small sets: CV folds over `train` (which then holds every row)


def _used(data: Data) -> dict:
    """The runs and sessions each side of the split really used (a session split cuts one folder list)."""
    def side(ds: Dataset) -> tuple[list[str], list[int]]:
        return sorted({ds.run_dirs[i] for i in np.unique(ds.run)}), sorted(int(v) for v in np.unique(ds.session))
    (tr_runs, tr_sessions), (te_runs, te_sessions) = side(data.train), side(data.test)
    return {"used_train_runs": tr_runs, "train_sessions": tr_sessions, "used_test_runs": te_runs,
            "test_sessions": te_sessions}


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


def _fit(model, train: Dataset, data: Data, seed: int) -> None:
    """Fit on `train`: by k-fold CV over train + validation for small sets (models that choose), else with the
    validation split; sessions go along so cross-session choices are validated across sessions."""
    if data.folds is not None:
        pool = train
        if isinstance(model, (zoo.NeuralModel, zoo.KnnChosen)):
            model.fit(pool.X, pool.mask, pool.y, seed=seed, groups=pool.session, folds=data.folds)
        else:  # the faithful baselines take one validation fold for their early stopping
            held = data.folds[0]
            inside = np.setdiff1d(np.arange(len(pool)), held)
            model.fit(pool.X[inside], pool.mask[inside], pool.y[inside], pool.X[held], pool.mask[held],
                      pool.y[held], seed=seed)
        return
    extra = {}
    if isinstance(model, (zoo.NeuralModel, zoo.KnnChosen)):
        extra = {"groups": train.session, "val_groups": data.val.session}
    model.fit(train.X, train.mask, train.y, data.val.X, data.val.mask, data.val.y, seed=seed, **extra)


def small_data(s: EvalSettings, workdir: Path) -> Data:
    """Experiment 6's data: the simulated small set written as the authors' npy files and imported."""
    train_run, test_run = import_small_set(workdir, s.small_spec)
    tr, te = load_dataset([train_run]), load_dataset([test_run])
    folds = cv_folds(tr, np.arange(len(tr)), s.cv_folds)
    seen = {tuple(np.round(p, 3)) for p in tr.y.tolist()}
    n_seen = sum(tuple(np.round(p, 3)) in seen for p in te.y.tolist())
    note = (f"{len(tr)} training samples at {len(seen)} positions, {len(te)} test samples from a separate capture "
            f"({n_seen} at positions seen in training), no gains; choices by {len(folds)}-fold CV, then refit")
    return Data(tr, tr.subset(np.arange(0)), te, note, folds=folds)


def fit_and_score(name: str, data: Data, seed: int, s: EvalSettings, train: Dataset | None = None,
                  test_mask: np.ndarray | None = None, keep_model: bool = False,
                  config: TrainConfig | None = None) -> dict:
    train = train if train is not None else data.train
    model = zoo.make(name, config or s.train_config, **s.baseline_kwargs.get(name, {}))
    t0 = time.perf_counter()
    _fit(model, train, data, seed)
    fit_s = time.perf_counter() - t0
    mask = data.test.mask if test_mask is None else test_mask
    X = np.where(mask[:, :, None], data.test.X, 0.0).astype(np.float32)
    rows = mask.any(axis=1)
    t0 = time.perf_counter()
    pred = model.predict(X[rows], mask[rows])
    m = localization_metrics(data.test.y[rows], pred)
    m.update(seed=seed, train_wall_s=round(fit_s, 2), predict_wall_s=round(time.perf_counter() - t0, 3),
             n_train=len(train))
    if getattr(model, "chosen", ""):
        m["chosen"] = model.chosen
    w = getattr(model, "sensor_weights", lambda: None)()
    if w is not None:
        m["sensor_weights"] = [float(v) for v in np.asarray(w).ravel()]
    m["_errors"] = errors(data.test.y[rows], pred)
    if keep_model:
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
    chosen = [r["chosen"] for r in runs if r.get("chosen")]
    if chosen:
        out["chosen"] = list(dict.fromkeys(chosen))
    if "sensor_weights" in runs[0]:
        out["sensor_weights"] = np.mean([r["sensor_weights"] for r in runs], axis=0).tolist()
    return out


def run_experiments(train_runs: list[Path], test_runs: list[Path] | None, s: EvalSettings,
                    log=print) -> dict:
    """Every selected experiment; all trainings are queued first and run on `s.jobs` workers."""
    runner = Runner(fit_and_score, s.jobs)
    try:
        with tempfile.TemporaryDirectory(prefix="ciuav-small-") as workdir:
            return _run_experiments(train_runs, test_runs, s, log, runner, Path(workdir))
    finally:
        runner.close()


def _run_experiments(train_runs: list[Path], test_runs: list[Path] | None, s: EvalSettings, log,
                     runner: Runner, workdir: Path) -> dict:
    t_start = time.perf_counter()
    results: dict = {"experiments": {}, "seeds": list(range(s.seeds)), "side_seeds": list(range(s.side_seeds)),
                     "train_config": asdict(s.train_config), "jobs": s.jobs,
                     "side_model": s.side_model}
    base = prepare(train_runs, test_runs, Preprocess(), s)
    if len(base.train) == 0 or len(base.test) == 0:
        raise ValueError(f"no samples to train or test on ({base.note})")
    results["data"] = {"note": base.note, "n_train": len(base.train), "n_val": len(base.val),
                       "n_test": len(base.test), "sensor_ids": list(base.train.sensor_ids),
                       "dac": base.train.info.get("dac_applied"), "dac_note": base.train.info.get("dac_note", ""),
                       "train_runs": [str(p) for p in train_runs], "test_runs": [str(p) for p in test_runs or []],
                       **_used(base)}
    log(f"data: {base.note}")
    curves: dict = {}
    side = range(s.side_seeds)
    exp = s.experiments.__contains__

    def side_data(data: Data) -> Data:
        """Experiments 2-5 train on at most `side_max_train` samples (same test set)."""
        idx = _cap(np.arange(len(data.train)), s.side_max_train, 1)
        return Data(data.train.subset(idx), data.val, data.test, data.note)

    side_base = side_data(base)
    if len(side_base.train) < len(base.train):
        results["data"]["side_note"] = (f"experiments 2-5 train on {len(side_base.train)} of the "
                                        f"{len(base.train)} training samples")

    # Queue every training first (so the workers never wait on the bookkeeping), then collect in order.
    jobs: dict[tuple, Future] = {}
    if exp("models"):
        for name in s.models:
            for seed in range(s.seeds):
                jobs["models", name, seed] = runner.submit(name, base, seed, s)
    needs_ref = exp("ablation") or exp("train_share") or exp("sensors")
    for seed in side if needs_ref else ():  # the side experiments' reference SiS, trained once per seed
        jobs["ref", seed] = runner.submit(s.side_model, side_base, seed, s, keep_model=exp("sensors"))
    if exp("ablation"):
        for variant in ("none", "dac", "hampel"):
            data = side_data(prepare(train_runs, test_runs, Preprocess.ablation(variant), s))
            for seed in side:
                jobs["ablation", variant, seed] = runner.submit(s.side_model, data, seed, s)
    if exp("train_share"):
        for share in SHARES[:-1]:
            for seed in side:
                idx = subsample(np.arange(len(side_base.train)), share, seed)
                jobs["train_share", share, seed] = runner.submit(s.side_model, side_base, seed, s,
                                                                 train=side_base.train.subset(idx))
    configs = [c for c in SENSOR_CONFIGS if set(c) <= set(base.train.sensor_ids)] if exp("sensors") else []
    test_masks = {}
    for cfg in configs:
        keep = np.array([sid in cfg for sid in base.train.sensor_ids])
        test_masks[cfg] = base.test.mask & keep[None, :]
        if set(cfg) == set(base.train.sensor_ids):
            continue  # trained for every sensor: that is the reference run
        data_cfg = Data(side_base.train.with_sensors(cfg), base.val.with_sensors(cfg), base.test, base.note)
        for seed in side:
            jobs["sensors", cfg, seed] = runner.submit(s.side_model, data_cfg, seed, s, test_mask=test_masks[cfg])
    if exp("held_out_points"):
        pool = list(train_runs) + list(test_runs or [])
        held = side_data(prepare(pool, None, Preprocess(), s, split="points"))
        for name in (s.side_model, "knn"):
            for seed in side:
                jobs["held_out_points", name, seed] = runner.submit(name, held, seed, s)

    if exp("small_data"):
        small = small_data(s, workdir)
        for name in s.small_models:
            for seed in side:
                jobs["small_data", name, seed] = runner.submit(name, small, seed, s)

    def collect(key: tuple, seeds) -> list[dict]:
        return [jobs[(*key, seed)].result() for seed in seeds]

    if exp("models"):
        table = {}
        for name in s.models:
            runs = collect(("models", name), range(s.seeds))
            table[name] = summarise(runs)
            curves.setdefault("models", {})[name] = np.concatenate([r["_errors"] for r in runs])
            log(f"[models] {name}: mean error {table[name]['mean']['mean_error_m']:.3f} m "
                f"(+- {table[name]['std']['mean_error_m']:.3f}) over seeds {list(range(s.seeds))}")
        results["experiments"]["models"] = table

    if exp("ablation"):
        table = {}
        for variant in ("none", "dac", "hampel", "both"):
            runs = collect(("ref",) if variant == "both" else ("ablation", variant), side)
            table[variant] = summarise(runs)
            curves.setdefault("ablation", {})[variant] = np.concatenate([r["_errors"] for r in runs])
            log(f"[ablation] {variant}: mean error {table[variant]['mean']['mean_error_m']:.3f} m")
        results["experiments"]["ablation"] = table

    if exp("train_share"):
        table = {}
        for share in SHARES:
            key = f"{int(share * 100)}%"
            table[key] = summarise(collect(("ref",) if share == 1.0 else ("train_share", share), side))
            log(f"[train_share] {share:.0%}: mean error {table[key]['mean']['mean_error_m']:.3f} m")
        results["experiments"]["train_share"] = table

    if exp("sensors"):
        one, per = {}, {}
        for cfg in configs:
            key = "{" + ",".join(map(str, cfg)) + "}"
            one[key] = summarise([_score_existing(r["_model"], base, test_masks[cfg], r["seed"])
                                  for r in collect(("ref",), side)])
            per[key] = summarise(collect(("sensors", cfg) if ("sensors", cfg, 0) in jobs else ("ref",), side))
            log(f"[sensors] {key}: one model {one[key]['mean']['mean_error_m']:.3f} m, "
                f"trained for it {per[key]['mean']['mean_error_m']:.3f} m")
        results["experiments"]["sensors"] = {"one_model": one, "per_config": per}

    def model_table(experiment: str, names, note: str) -> None:
        """One row per model of an experiment, its error curve for the CDF, and the split's note."""
        table = {}
        for name in names:
            runs = collect((experiment, name), side)
            table[name] = summarise(runs)
            curves.setdefault(experiment, {})[name] = np.concatenate([r["_errors"] for r in runs])
            log(f"[{experiment}] {name}: mean error {table[name]['mean']['mean_error_m']:.3f} m")
        table["note"] = note
        results["experiments"][experiment] = table

    if exp("held_out_points"):
        model_table("held_out_points", (s.side_model, "knn"), held.note)
    if exp("small_data"):
        model_table("small_data", s.small_models, small.note)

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


__all__ = ["EvalSettings", "default_jobs", "run_experiments", "write_report", "prepare"]
