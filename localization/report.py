"""report.md and its figures from the metrics of `localization.evaluate` (one table + one figure each).

Every figure is written twice: PNG at 200 dpi for the report and PDF (vector) beside it for a paper.
"""

from __future__ import annotations

from itertools import cycle
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

COLUMNS = (("mean_error_m", "mean [m]"), ("median_error_m", "median [m]"), ("p90_error_m", "p90 [m]"),
           ("rmse_m", "RMSE [m]"), ("mse_m2", "MSE [m²]"), ("r2", "R²"), ("train_wall_s", "train [s]"))
DPI = 200
# Colour-blind-safe colours (Okabe-Ito) with a line style each, so curves differ in print and in grey.
STYLES = [("#0072B2", "-"), ("#D55E00", "--"), ("#009E73", "-."), ("#CC79A7", ":"), ("#E69F00", "-"),
          ("#56B4E9", "--"), ("#000000", "-."), ("#F0E442", ":")]
EXACT_M = 1e-3  # an error below this is a hit on the exact training position


def _row(name: str, summary: dict, chosen: bool) -> str:
    cells = []
    for key, _ in COLUMNS:
        m, sd = summary["mean"].get(key), summary["std"].get(key, 0.0)
        digits = 0 if key == "train_wall_s" else 3
        cells.append("" if m is None else f"{m:.{digits}f} ± {sd:.{digits}f}" if len(summary["seeds"]) > 1
                     else f"{m:.{digits}f}")
    axis = summary.get("mae_axis_m")
    axis_s = "" if axis is None else " / ".join(f"{v:.2f}" for v in axis)
    tail = f" {'; '.join(summary.get('chosen', []))} |" if chosen else ""
    return f"| {name} | " + " | ".join(cells) + f" | {axis_s} | {summary['n']} |" + tail


def table(rows: dict[str, dict], first: str) -> str:
    rows = {k: v for k, v in rows.items() if isinstance(v, dict) and "mean" in v}
    chosen = any(v.get("chosen") for v in rows.values())
    head = (f"| {first} | " + " | ".join(label for _, label in COLUMNS) + " | MAE x / y / z [m] | test samples |"
            + (" chosen on validation |" if chosen else ""))
    sep = "|" + "---|" * (len(COLUMNS) + 3 + chosen)
    return "\n".join([head, sep] + [_row(k, v, chosen) for k, v in rows.items()])


def _save(fig, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    fig.savefig(path.with_suffix(".pdf"))
    plt.close(fig)


def _cdf_figure(curves: dict, title: str, path: Path) -> None:
    """CDFs over an x-range that shows their body (to the largest 97th percentile); a curve that jumps at
    0 m (hits on the exact training position) says by how much in its legend entry."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    right = max((float(np.percentile(x, 97)) for x, _ in curves.values() if len(x)), default=1.0)
    jumps = []
    for (name, (x, p)), (colour, style) in zip(curves.items(), cycle(STYLES)):
        exact = float(np.mean(np.asarray(x) < EXACT_M)) if len(x) else 0.0
        label = name + (f" ({exact:.0%} at 0 m)" if exact >= 0.01 else "")
        if exact >= 0.01:
            jumps.append(name)
        ax.plot(np.r_[0.0, x], np.r_[0.0, p], color=colour, linestyle=style, linewidth=1.6, label=label)
    ax.set_xlim(0.0, 1.05 * right)
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel("3-D error [m]")
    ax.set_ylabel("share of test samples with error <= x")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    if jumps:
        ax.text(0.02, 0.97, "a jump at 0 m: retrieval hit the exact training position", transform=ax.transAxes,
                fontsize=7, va="top", color="#444444")
    _save(fig, path)


def _bar_figure(rows: dict[str, dict], title: str, path: Path, xlabel: str) -> None:
    names = [k for k, v in rows.items() if isinstance(v, dict) and "mean" in v]
    means = [rows[k]["mean"]["mean_error_m"] for k in names]
    stds = [rows[k]["std"]["mean_error_m"] for k in names]
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    ax.bar(names, means, yerr=stds, capsize=4, color=STYLES[0][0], error_kw={"elinewidth": 1.2})
    ax.set_ylabel("mean 3-D error [m] (± std over seeds)")
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    if len(names) > 5:
        ax.tick_params(axis="x", labelrotation=25)
    _save(fig, path)


def _sensor_figure(one: dict, per: dict, path: Path) -> None:
    names = list(one)
    x = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for shift, rows, label, (colour, _) in ((-0.2, one, "one SiS model", STYLES[0]),
                                            (0.2, per, "trained per config", STYLES[1])):
        ax.bar(x + shift, [rows[k]["mean"]["mean_error_m"] for k in names], 0.4, label=label, color=colour,
               yerr=[rows[k]["std"]["mean_error_m"] for k in names], capsize=3)
    ax.set_xticks(list(x), names)
    ax.set_ylabel("mean 3-D error [m] (± std over seeds)")
    ax.set_xlabel("sensors present")
    ax.set_title("Sensor configurations")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    _save(fig, path)


def _data_lines(metrics: dict) -> list[str]:
    d = metrics["data"]
    lines = [f"Data: {d['note']}. Sensors {d['sensor_ids']}. DAC applied: {d['dac'] or 'none'}"
             + (f" ({d['dac_note']})" if d.get("dac_note") else "") + ".",
             (d["side_note"] + "." if d.get("side_note") else "")]
    if "train_sessions" in d:
        lines.append(f"Trained on session(s) {', '.join(map(str, d['train_sessions']))} "
                     f"(runs {', '.join(d['used_train_runs'])}); tested on session(s) "
                     f"{', '.join(map(str, d['test_sessions']))} (runs {', '.join(d['used_test_runs'])}).")
    else:
        lines.append(f"Training runs: {', '.join(d['train_runs'])}"
                     + (f"; test runs: {', '.join(d['test_runs'])}" if d["test_runs"] else "") + ".")
    return lines


def render(metrics: dict, curves: dict, out: Path) -> None:
    ex = metrics["experiments"]
    d = metrics["data"]
    lines = ["# CiUAV localization report", "", *_data_lines(metrics),
             "Subsampling: the paper trained on N = 10,000 samples; by default each model here trains on at most "
             "10,000 (experiments 2-5 on the smaller cap above) and is scored on at most 10,000 test samples, drawn at "
             "random with a fixed seed. `localize evaluate --full` uses every sample.",
             f"Seeds: {metrics['seeds']} for experiment 1, {metrics['side_seeds']} for experiments 2-6 "
             f"(model {metrics.get('side_model', 'sis-mobilenet')}). "
             f"Wall time: {metrics['wall_s']:.0f} s. Every choice (training length, kNN's k and distance, SiS's "
             "fingerprint memory) is made on validation data cut from the training data (the \"chosen\" column); "
             "the test set is used only for these numbers. Errors are 3-D Euclidean, metres; "
             "`mse_m2` is the paper's \"LMSE\", `rmse_m` its \"MAE\".", ""]
    if "models" in ex:
        _cdf_figure(curves.get("models", {}), "Error CDF per model", out / "cdf_models.png")
        _bar_figure(ex["models"], "Mean error per model", out / "models.png", "model")
        lines += ["## 1. Models", "", table(ex["models"], "model"), "", "![CDF](cdf_models.png)",
                  "![mean error](models.png)", ""]
        w = ex["models"].get("sis-mobilenet", {}).get("sensor_weights")
        if w:
            lines += ["Sensor importance (SiS-MobileNet weights w_s): "
                      + ", ".join(f"sensor {s}: {v:.3f}" for s, v in zip(d["sensor_ids"], w, strict=False)), ""]
    side = metrics.get("side_model", "sis-mobilenet")
    if "ablation" in ex:
        _bar_figure(ex["ablation"], f"Ablation ({side})", out / "ablation.png", "preprocessing")
        lines += ["## 2. Ablation: DAC and Hampel", "",
                  "`dac`: dynamic AGC compensation (absolute form). `hampel`: the paper's \"Hampel filtering and "
                  "outlier handling\": Hampel over time per subcarrier and whole-frame outliers (bursts, clipped, "
                  "invalid frames) dropped. `none` feeds the amplitudes as received.", "",
                  table(ex["ablation"], "preprocessing"), "",
                  "![ablation](ablation.png)", ""]
    if "train_share" in ex:
        _bar_figure(ex["train_share"], f"Training share ({side})", out / "train_share.png", "share of training")
        lines += ["## 3. Training share", "", table(ex["train_share"], "share"), "", "![share](train_share.png)", ""]
    if "sensors" in ex:
        one, per = ex["sensors"]["one_model"], ex["sensors"]["per_config"]
        _sensor_figure(one, per, out / "sensors.png")
        lines += ["## 4. Sensor configurations", "", "One SiS model, evaluated with the other sensors missing:", "",
                  table(one, "sensors"), "", "A model trained for each configuration:", "", table(per, "sensors"), "",
                  "![sensors](sensors.png)", ""]
    if "held_out_points" in ex:
        h = ex["held_out_points"]
        _cdf_figure(curves.get("held_out_points", {}), "Held-out points", out / "held_out_points.png")
        lines += ["## 5. Held-out points (not in the paper)", "", h.get("note", ""), "",
                  table(h, "model"), "", "![held out](held_out_points.png)", ""]
    if "small_data" in ex:
        sd = ex["small_data"]
        _cdf_figure(curves.get("small_data", {}), "Small data (authors' format, simulated)", out / "small_data.png")
        lines += ["## 6. Small data (not in the paper)", "",
                  "A set shaped like the small real one we tried (docs/small-data.md), made from the simulated world, "
                  "written in the authors' npy format and imported with `localize import npy`: " + sd.get("note", "")
                  + ". `knn1` is plain 1-NN on standardised amplitudes, the reference.", "",
                  table(sd, "model"), "", "![small data](small_data.png)", ""]
    (out / "report.md").write_text("\n".join(lines))
