"""`localize`: train, evaluate and serve CSI localization models on CiUAV recordings.

    localize evaluate [--train RUN_DIR...] [--test RUN_DIR...] [--models NAME,...] [--seeds N] [--out REPORT_DIR]
    localize train [--train RUN_DIR...] [--model NAME|auto] --out MODEL_FILE
    localize predict --model MODEL_FILE --runs RUN_DIR... --out PREDICTIONS.csv
    localize live --model MODEL_FILE [--duration SECONDS]
    localize import npy --data D.npy --labels L.npy --out RUN_DIR
    localize import esp-csi FILE... --position X,Y,Z [--sensor ID] [--session N] --out RUN_DIR
    localize import esp-csi --manifest FILES.csv --out RUN_DIR   (columns file,sensor,x,y,z,session: a session)
    localize simulate --grid GRID.yaml --session N --out DIR   (a run straight from the simulated world)

Without --train, the runs under ./recordings/ are used.
"""

# Imports are per command: `localize import` and `simulate` never load torch (0.4 GB, 2 s, and native threads
# alive at exit) nor the model zoo; arguments are checked before the heavy libraries are loaded.

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

RECORDINGS = Path("recordings")
META_NAME = "meta.json"  # collector.recording.META_NAME, not imported here: it loads pyarrow
CV_BELOW = 3000  # samples: smaller training sets are validated by k-fold CV and refitted on everything


def find_runs(root: Path = RECORDINGS) -> list[Path]:
    """Run folders under root that hold at least one finished capture."""
    runs = []
    for meta in sorted(root.glob(f"*/{META_NAME}")):
        try:
            if json.loads(meta.read_text())["progress"]["done"]:
                runs.append(meta.parent)
        except (OSError, ValueError, KeyError, TypeError):
            logging.warning("skipping %s: unreadable meta.json", meta.parent)
    return runs


def capture_rate(runs: list[Path]) -> float:
    """The capture rate (Hz) the runs were recorded at (their grid's `capture.rate_hz`); one rate for all."""
    rates: dict[float, list[str]] = {}
    for run in runs:
        path = Path(run) / META_NAME
        try:
            rate = float(json.loads(path.read_text())["grid"]["capture"]["rate_hz"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SystemExit(f"localize: {path}: grid.capture.rate_hz unreadable ({type(e).__name__}: {e})") from None
        rates.setdefault(rate, []).append(str(run))
    if len(rates) != 1:
        raise SystemExit("localize: the runs were captured at different rates: "
                         + "; ".join(f"{r:g} Hz: {', '.join(v)}" for r, v in sorted(rates.items())))
    return next(iter(rates))


def _runs_or_default(runs: list[Path] | None, what: str) -> list[Path]:
    if runs:
        return runs
    found = find_runs()
    if not found:
        raise SystemExit(f"localize {what}: no recordings under ./{RECORDINGS}/: record some with "
                         f"`collect --grid grids/5x5.yaml --session N` (or `make evaluate`), or pass --train RUN_DIR")
    return found


def _check_runs(runs: list[Path], what: str) -> list[Path]:
    """Every path must be a run folder (one with meta.json): a clear one-line error otherwise."""
    for run in runs:
        if not run.is_dir():
            raise SystemExit(f"localize {what}: {run}: no such run folder")
        if not (run / META_NAME).is_file():
            raise SystemExit(f"localize {what}: {run}: not a run folder (no {META_NAME}; runs are made by "
                             "collect, localize simulate or localize import)")
    return runs


def cmd_evaluate(a: argparse.Namespace) -> int:
    from localization import zoo
    from localization.evaluate import EXPERIMENTS, EvalSettings, default_jobs, run_experiments, write_report
    from localization.train import TrainConfig

    models = tuple(m.strip() for m in a.models.split(",")) if a.models else zoo.ALL_MODELS
    for m in models:
        zoo.make(m)  # unknown names fail now, not after an hour of training
    exps = tuple(e.strip() for e in a.experiments.split(",")) if a.experiments else EvalSettings.experiments
    unknown = [e for e in exps if e not in EXPERIMENTS]
    if unknown:
        raise SystemExit(f"localize evaluate: --experiments: unknown {', '.join(unknown)}; known: "
                         f"{', '.join(EXPERIMENTS)}")
    train = _check_runs(_runs_or_default(a.train, "evaluate"), "evaluate")
    test = _check_runs(a.test, "evaluate") if a.test else None
    s = EvalSettings(models=models, seeds=a.seeds, experiments=exps,
                     max_train=None if a.full else a.max_train, max_test=None if a.full else a.max_test,
                     side_seeds=a.side_seeds, jobs=a.jobs or default_jobs())
    if a.paper:
        s.train_config = TrainConfig.paper(progress=False)
    if a.full:
        s.side_max_train = None
    t0 = time.perf_counter()
    results = run_experiments(train, test, s, log=lambda m: print(m, flush=True))
    report = write_report(results, a.out)
    print(f"report: {report} ({time.perf_counter() - t0:.0f} s)")
    return 0


def cmd_train(a: argparse.Namespace) -> int:
    from localization import zoo
    from localization.checkpoint import save_checkpoint
    from localization.dataset import DatasetSettings, load_dataset
    from localization.splits import cv_folds, validation_split
    from localization.train import TrainConfig

    candidates = _train_candidates(a.model)
    runs = _check_runs(_runs_or_default(a.train, "train"), "train")
    settings = DatasetSettings()
    ds = load_dataset(runs, settings)
    if len(ds) == 0:
        raise SystemExit(f"localize train: no samples in {', '.join(map(str, runs))}")
    cfg = TrainConfig.paper(seed=a.seed) if a.paper else TrainConfig(seed=a.seed, progress=sys.stderr.isatty())
    if a.epochs:
        cfg = replace(cfg, epochs=a.epochs, min_steps=0)
    if a.memory_unseen_share is not None:
        cfg = replace(cfg, memory_unseen_share=a.memory_unseen_share)
    small = len(ds) < CV_BELOW
    scored = []
    for kind in candidates:
        model = zoo.NeuralModel(kind, replace(cfg, refit=small))
        if small:  # k-fold CV chooses, then a refit on every sample
            model.fit(ds.X, ds.mask, ds.y, seed=a.seed, groups=ds.session, folds=cv_folds(ds, np.arange(len(ds))))
        else:
            tr, va = validation_split(ds, np.arange(len(ds)))
            model.fit(ds.X[tr], ds.mask[tr], ds.y[tr], ds.X[va], ds.mask[va], ds.y[va], seed=a.seed,
                      groups=ds.session[tr], val_groups=ds.session[va])
        scored.append((_validation_score(model.trained), kind, model))
        print(f"{kind}: validation mean error {scored[-1][0]:.3f} m; chosen: {model.chosen}", flush=True)
    score, kind, model = min(scored, key=lambda c: c[0])
    trained = model.trained
    trained.meta.update({"sensor_ids": list(ds.sensor_ids), "subcarriers": list(ds.subcarriers),
                         "preprocess": asdict(settings.preprocess), "train_runs": [str(r) for r in runs],
                         "rate_hz": capture_rate(runs), "chosen": model.chosen,
                         "validation_mean_error_m": score})
    path = save_checkpoint(trained, a.out)
    weights = trained.sensor_weights()
    why = f" (lowest validation mean error of {', '.join(candidates)})" if len(candidates) > 1 else ""
    print(f"model {kind}{why} trained on {trained.n_train} samples ({trained.wall_time_s:.0f} s), saved to {path}"
          + (f"; sensor weights {np.round(weights, 3).tolist()}" if weights is not None else ""))
    return 0


def _train_candidates(name: str) -> list[str]:
    from localization import zoo

    if name == "auto":
        return [k for k in zoo.NEURAL if k.startswith("sis-")]
    zoo.make(name)  # an unknown name lists the known ones
    kind = zoo.ALIASES.get(name, name)
    if kind not in zoo.NEURAL:
        raise SystemExit(f"localize train: --model {name!r}: only neural models can be saved "
                         f"({', '.join(zoo.NEURAL)}, or auto); `localize evaluate --models` runs the others")
    return [kind]


def _validation_score(trained) -> float:
    """The out-of-sample validation mean error the choices were made on (memory blend, else best epoch)."""
    choice = trained.meta.get("memory_choice")
    if choice:
        return float(choice["val_mean_error_m"])
    return float(min((h.get("val_mean_error_m", h["val_rmse_m"]) for h in trained.history), default=math.inf))


def cmd_predict(a: argparse.Namespace) -> int:
    from localization.checkpoint import load_checkpoint
    from localization.dataset import DatasetSettings, load_dataset
    from localization.metrics import localization_metrics
    from localization.signal import Preprocess

    trained = load_checkpoint(a.model)
    runs = _check_runs(a.runs, "predict")
    pre = Preprocess(**trained.meta.get("preprocess", {}))
    settings = DatasetSettings(preprocess=pre, sensors=tuple(trained.meta.get("sensor_ids", [])) or None)
    ds = load_dataset(runs, settings)
    if len(ds) == 0:
        raise SystemExit(f"localize predict: no samples in {', '.join(map(str, runs))}")
    pred = trained.predict(ds.X, ds.mask)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with open(a.out, "w") as f:
        f.write("run,session,point_id,t,x,y,z,label_x,label_y,label_z,sensors\n")
        for i in range(len(ds)):
            used = "+".join(str(s) for s, m in zip(ds.sensor_ids, ds.mask[i], strict=True) if m)
            f.write(f"{ds.run_dirs[ds.run[i]]},{ds.session[i]},{ds.point_id[i]},{ds.t[i]:.4f},"
                    f"{pred[i, 0]:.4f},{pred[i, 1]:.4f},{pred[i, 2]:.4f},"
                    f"{ds.y[i, 0]:.4f},{ds.y[i, 1]:.4f},{ds.y[i, 2]:.4f},{used}\n")
    m = localization_metrics(ds.y, pred)
    print(f"{len(ds)} positions written to {a.out}; against the labels: mean error {m['mean_error_m']:.3f} m, "
          f"median {m['median_error_m']:.3f} m")
    return 0


def cmd_live(a: argparse.Namespace) -> int:
    from localization.live import run_live

    stats = run_live(a.model, duration_s=a.duration, hardware=a.hardware, rerun_path=a.rerun, viewer=a.viewer,
                     seed=a.seed, session=a.session)
    print(json.dumps({"event": "summary", **stats.summary()}, default=str), file=sys.stderr)
    return 0


def cmd_import(a: argparse.Namespace) -> int:
    if a.source == "npy":
        from localization.importers import import_npy, imported_summary

        run = import_npy(a.data, a.labels, a.out, session=a.session)
        print(_import_summary(imported_summary(run), run))
        return 0
    return _import_esp_csi(a)


def _import_esp_csi(a: argparse.Namespace) -> int:
    from localization.import_grid import check_position, check_sensor

    usage = "localize import esp-csi: give FILE... with --position, or --manifest FILE.csv"
    if a.manifest is not None:
        if a.files or a.position is not None or a.sensor is not None:
            raise SystemExit(f"{usage} (not both: the manifest names each file's sensor and position)")
        from localization.import_esp import import_session, read_manifest
        from localization.importers import imported_summary

        run = import_session(read_manifest(a.manifest), a.out, rate_hz=a.rate, progress=sys.stderr.isatty())
        summary = imported_summary(run)
        frames = sum(sum(c.values()) for c in summary.values())
        print(f"{len(summary)} positions, {frames} frames imported into {run}")
        return 0
    if not a.files or a.position is None:
        raise SystemExit(usage)
    try:
        pos = tuple(float(v) for v in a.position.split(","))
        if len(pos) != 3:
            raise ValueError
    except ValueError:
        raise SystemExit(f"localize import esp-csi: --position must be X,Y,Z in metres, "
                         f"got {a.position!r}") from None
    pos = check_position(pos, "--position")  # bad arguments fail before the parser and pyarrow are loaded
    if a.sensor is not None:
        check_sensor(a.sensor, "--sensor")
    from localization.import_esp import import_esp_csi
    from localization.importers import imported_summary

    run = import_esp_csi(a.files, pos, a.out, sensor=a.sensor, session=a.session, rate_hz=a.rate)
    print(_import_summary(imported_summary(run), run))
    return 0


def _import_summary(counts: dict[int, dict[int, int]], run: Path) -> str:
    """One line: samples, points, sensors and frames per point (min / median / max)."""
    sensors = sorted({s for per in counts.values() for s in per})
    per_point = np.array([max(per.values()) for per in counts.values()] or [0])
    return (f"imported {int(per_point.sum())} samples at {len(counts)} points, sensors {sensors}, frames per point "
            f"and sensor min {per_point.min()} / median {np.median(per_point):g} / max {per_point.max()}: {run}")


def cmd_simulate(a: argparse.Namespace) -> int:
    from collector.grid_file import load_grid
    from collector.rig import simulate_session

    run = simulate_session(load_grid(a.grid), a.out, session=a.session, seed=a.seed, frames=a.frames, name=a.name)
    print(run)
    return 0


def _share(text: str) -> float:
    """A share in [0, 1] (argparse turns the error into one line naming the option)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"must be between 0 and 1, got {text}")
    return value


def parser(models_help: bool = True) -> argparse.ArgumentParser:
    """The command line; `models_help=False` leaves the model list out of evaluate's help (it needs torch)."""
    first, _, rest = __doc__.partition("\n")
    p = argparse.ArgumentParser(prog="localize", description=first.replace("`", ""),
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=rest.strip("\n"))
    sub = p.add_subparsers(dest="command", required=True)

    e = sub.add_parser("evaluate", help="run the paper's experiments and write a report folder")
    e.add_argument("--train", type=Path, nargs="+", help="training runs (default: every run under recordings/)")
    e.add_argument("--test", type=Path, nargs="+", help="test runs (default: session split of the training runs)")
    e.add_argument("--models", help=f"comma-separated (default: {_all_models() if models_help else 'all'})")
    e.add_argument("--experiments",
                   help="comma-separated subset of: models,ablation,train_share,sensors,held_out_points,small_data")
    e.add_argument("--seeds", type=int, default=3, help="seeds for the headline experiment (default 3)")
    e.add_argument("--side-seeds", type=int, default=2, help="seeds for experiments 2-5 (default 2)")
    e.add_argument("--max-train", type=int, default=10_000, help="subsample training to N samples (paper: 10,000)")
    e.add_argument("--max-test", type=int, default=10_000, help="subsample the test set to N samples")
    e.add_argument("--full", action="store_true", help="use every sample (no subsampling)")
    e.add_argument("--paper", action="store_true", help="the paper's training preset (Adam 1e-4, batch 32, 400 epochs)")
    e.add_argument("--jobs", type=int, help="trainings run side by side, one process each (default: one per core)")
    e.add_argument("--out", type=Path, default=Path("reports/latest"), help="report folder (default reports/latest)")
    e.set_defaults(func=cmd_evaluate)

    t = sub.add_parser("train", help="train one neural model and save a checkpoint")
    t.add_argument("--train", type=Path, nargs="+", help="training runs (default: every run under recordings/)")
    t.add_argument("--model", default="sis-mobilenet",
                   help="sis-mobilenet (default), sis-resnet, sis-inception, single-task-<backbone>, or auto "
                        "(every SiS backbone, the lowest validation error is kept)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--paper", action="store_true", help="the paper's training preset")
    t.add_argument("--epochs", type=int, help="override the preset's number of epochs")
    t.add_argument("--memory-unseen-share", type=_share, metavar="S",
                   help="SiS's memory: the share of queries at never-trained positions it plans for where the "
                        "training data repeats every position (default 2/3; 0 for tests that only revisit "
                        "trained positions; docs/small-data.md)")
    t.add_argument("--out", type=Path, required=True, help="checkpoint file (.pt)")
    t.set_defaults(func=cmd_train)

    pr = sub.add_parser("predict", help="positions for the frames of recorded runs")
    pr.add_argument("--model", type=Path, required=True)
    pr.add_argument("--runs", type=Path, nargs="+", required=True)
    pr.add_argument("--out", type=Path, required=True, help="CSV file")
    pr.set_defaults(func=cmd_predict)

    lv = sub.add_parser("live", help="localize the drone live from the sensors' CSI (simulated by default)")
    lv.add_argument("--model", type=Path, required=True)
    lv.add_argument("--duration", type=float, help="seconds (default: until Ctrl-C)")
    lv.add_argument("--hardware", type=Path, help="real sensors, see docs/hardware.example.yaml")
    lv.add_argument("--rerun", type=Path, help="also write positions to this .rrd file")
    lv.add_argument("--viewer", action="store_true", help="show positions in a live Rerun viewer")
    lv.add_argument("--seed", type=int, default=0)
    lv.add_argument("--session", type=int, default=0)
    lv.set_defaults(func=cmd_live)

    im = sub.add_parser("import", help="turn outside data into a CiUAV recording")
    isub = im.add_subparsers(dest="source", required=True)
    npy = isub.add_parser("npy", help="the CiUAV authors' published *_data.npy / *_label.npy")
    npy.add_argument("--data", type=Path, required=True)
    npy.add_argument("--labels", type=Path, required=True)
    npy.add_argument("--session", type=int, default=0)
    npy.add_argument("--out", type=Path, required=True, help="run folder to create")
    npy.set_defaults(func=cmd_import)
    esp = isub.add_parser("esp-csi", help="esp-csi / esp-radar / ESP32-CSI-Tool logs, one sensor and position per file")
    esp.add_argument("files", type=Path, nargs="*")
    esp.add_argument("--manifest", type=Path, help="CSV with columns file,sensor,x,y,z,session: a whole session")
    esp.add_argument("--position", help="X,Y,Z of the drone (metres, room frame)")
    esp.add_argument("--sensor", type=int, help="sensor id (default: 1, 2, 3 by file order)")
    esp.add_argument("--rate", type=float, help="frame rate in Hz for logs without a clock (default: the logs' "
                                                 "timestamps, else 50)")
    esp.add_argument("--session", type=int, default=0)
    esp.add_argument("--out", type=Path, required=True, help="run folder (created, or added to)")
    esp.set_defaults(func=cmd_import)

    sm = sub.add_parser("simulate", help="write a run straight from the simulated world (no flight)")
    sm.add_argument("--grid", type=Path, required=True)
    sm.add_argument("--session", type=int, default=0)
    sm.add_argument("--seed", type=int, default=0)
    sm.add_argument("--frames", type=int, help="frames per point and sensor (default: the grid's)")
    sm.add_argument("--name", help="run folder name")
    sm.add_argument("--out", type=Path, default=RECORDINGS)
    sm.set_defaults(func=cmd_simulate)
    return p


def _all_models() -> str:
    from localization import zoo

    return ",".join(zoo.ALL_MODELS)


def _errors() -> tuple[type[BaseException], ...]:
    """The errors reported in one line; a recording's or a checkpoint's only if its module was loaded (none of
    its errors can have been raised otherwise)."""
    loaded = [(sys.modules.get("collector.recording.meta"), "RecordingError"),
              (sys.modules.get("localization.checkpoint"), "CheckpointError")]
    return tuple(getattr(m, name) for m, name in loaded if m is not None) + (ValueError, OSError)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # Only evaluate's help lists the models; the other commands do not load the zoo to build the parser.
    args = parser(models_help=argv[:1] not in (["import"], ["simulate"])).parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    try:
        return args.func(args)
    except _errors() as e:  # OSError: a file or folder that cannot be read or written
        print(f"localize: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # `localize live ... | head`: the reader left, nothing to report
        return 0


if __name__ == "__main__":
    sys.exit(main())
