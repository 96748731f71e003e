"""report.md and its PNG figures from the metrics of `localization.evaluate` (one table + one figure each)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

COLUMNS = (("mean_error_m", "mean [m]"), ("median_error_m", "median [m]"), ("p90_error_m", "p90 [m]"),
           ("rmse_m", "RMSE [m]"), ("mse_m2", "MSE [m²]"), ("r2", "R²"), ("train_wall_s", "train [s]"))


def _row(name: str, summary: dict) -> str:
    cells = []
    for key, _ in COLUMNS:
        m, sd = summary["mean"].get(key), summary["std"].get(key, 0.0)
        digits = 0 if key == "train_wall_s" else 3
        cells.append("" if m is None else f"{m:.{digits}f} ± {sd:.{digits}f}" if len(summary["seeds"]) > 1
                     else f"{m:.{digits}f}")
    axis = summary.get("mae_axis_m")
    axis_s = "" if axis is None else " / ".join(f"{v:.2f}" for v in axis)
    return f"| {name} | " + " | ".join(cells) + f" | {axis_s} | {summary['n']} |"


def table(rows: dict[str, dict], first: str) -> str:
    head = f"| {first} | " + " | ".join(label for _, label in COLUMNS) + " | MAE x / y / z [m] | test samples |"
    sep = "|" + "---|" * (len(COLUMNS) + 3)
    return "\n".join([head, sep] + [_row(k, v) for k, v in rows.items() if isinstance(v, dict) and "mean" in v])


def _cdf_figure(curves: dict, title: str, path: Path) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, (x, p) in curves.items():
        ax.plot(x, p, label=name)
    ax.set_xlabel("3-D error [m]")
    ax.set_ylabel("CDF")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _bar_figure(rows: dict[str, dict], title: str, path: Path, xlabel: str) -> None:
    names = [k for k, v in rows.items() if isinstance(v, dict) and "mean" in v]
    means = [rows[k]["mean"]["mean_error_m"] for k in names]
    stds = [rows[k]["std"]["mean_error_m"] for k in names]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.bar(names, means, yerr=stds, capsize=4, color="#4c78a8")
    ax.set_ylabel("mean 3-D error [m]")
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _sensor_figure(one: dict, per: dict, path: Path) -> None:
    names = list(one)
    x = range(len(names))
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.bar([i - 0.2 for i in x], [one[k]["mean"]["mean_error_m"] for k in names], 0.4, label="one SiS model")
    ax.bar([i + 0.2 for i in x], [per[k]["mean"]["mean_error_m"] for k in names], 0.4, label="trained per config")
    ax.set_xticks(list(x), names)
    ax.set_ylabel("mean 3-D error [m]")
    ax.set_xlabel("sensors present")
    ax.set_title("Sensor configurations")
    ax.legend(fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def render(metrics: dict, curves: dict, out: Path) -> None:
    ex = metrics["experiments"]
    d = metrics["data"]
    lines = ["# CiUAV localization report", "",
             f"Data: {d['note']}. Sensors {d['sensor_ids']}. DAC applied: {d['dac'] or 'none'}"
             + (f" ({d['dac_note']})" if d.get("dac_note") else "") + ".",
             (d["side_note"] + "." if d.get("side_note") else ""),
             f"Training runs: {', '.join(d['train_runs'])}" + (f"; test runs: {', '.join(d['test_runs'])}"
                                                               if d["test_runs"] else "") + ".",
             "Subsampling: the paper trained on N = 10,000 samples; by default each model here trains on at most "
             "10,000 (experiments 2-5 on the smaller cap above) and is scored on at most 10,000 test samples, drawn at "
             "random with a fixed seed. `localize evaluate --full` uses every sample.",
             f"Seeds: {metrics['seeds']} for experiment 1, {metrics['side_seeds']} for experiments 2-5 "
             f"(model {metrics.get('side_model', 'sis-mobilenet')}). "
             f"Wall time: {metrics['wall_s']:.0f} s. Models are early-stopped on a validation split cut from the "
             "training data; the test set is used only for these numbers. Errors are 3-D Euclidean, metres; "
             "`mse_m2` is the paper's \"LMSE\", `rmse_m` its \"MAE\".", ""]
    if "models" in ex:
        _cdf_figure(curves.get("models", {}), "Error CDF per model", out / "cdf_models.png")
        lines += ["## 1. Models", "", table(ex["models"], "model"), "", "![CDF](cdf_models.png)", ""]
        w = ex["models"].get("sis-mobilenet", {}).get("sensor_weights")
        if w:
            lines += ["Sensor importance (SiS-MobileNet weights w_s): "
                      + ", ".join(f"sensor {s}: {v:.3f}" for s, v in zip(d["sensor_ids"], w, strict=False)), ""]
    if "ablation" in ex:
        side = metrics.get("side_model", "sis-mobilenet")
        _bar_figure(ex["ablation"], f"Ablation ({side})", out / "ablation.png", "preprocessing")
        lines += ["## 2. Ablation: DAC and Hampel", "",
                  "`dac`: dynamic AGC compensation (absolute form). `hampel`: the paper's \"Hampel filtering and "
                  "outlier handling\": Hampel over time per subcarrier and whole-frame outliers (bursts, clipped, "
                  "invalid frames) dropped. `none` feeds the amplitudes as received.", "",
                  table(ex["ablation"], "preprocessing"), "",
                  "![ablation](ablation.png)", ""]
    if "train_share" in ex:
        side = metrics.get("side_model", "sis-mobilenet")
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
    (out / "report.md").write_text("\n".join(lines))
