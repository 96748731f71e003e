"""Logs as Espressif's tools write them, made from random CSI: for importer tests and bench/bench_import.py.

`desktop_lines`: esp-radar lines as Espressif's desktop tool saves them (wall-clock `timestamp` text, `taget`
unknown, data written `"[v, v, ...]"`); `write_session`: one such file per sensor and position plus the
manifest (file, sensor, x, y, z, session) that `localize import esp-csi --manifest` reads.
"""

from __future__ import annotations

import csv
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from collector.csi.columns import HEADERS
from collector.csi.frame import ESP_RADAR

_START = datetime(2025, 8, 26, 9, 30, 16, 322000)


def desktop_lines(n: int, seed: int = 0, rate_hz: float = 50.0, start_s: float = 0.0) -> list[str]:
    """n data lines (no header) of the desktop tool's 30-column format, frames `1 / rate_hz` apart."""
    rng = np.random.default_rng(seed)
    values = rng.integers(-60, 61, (min(n, 64), 104))
    texts = [", ".join(map(str, v.tolist())) for v in values]
    out = []
    for k in range(n):
        t = _START + timedelta(seconds=start_s + k / rate_hz)
        stamp = t.strftime("%Y-%m-%d %H:%M:%S.%f")[:-3]
        local = (1_000_000 + round(k * 1e6 / rate_hz)) % 2**32
        out.append(f"CSI_DATA,{k},{stamp},0,unknown,1a:00:00:00:00:01,{-55 - k % 5},11,1,0,0,0,1,0,0,0,0,-96,0,6,0,"
                   f"{local},0,68,0,{56 + k % 3},{-52 - k % 7},104,0,\"[{texts[k % len(texts)]}]\"")
    return out


def write_desktop_file(path: Path, n: int, seed: int = 0, start_s: float = 0.0) -> Path:
    path.write_text(HEADERS[ESP_RADAR] + "\n" + "\n".join(desktop_lines(n, seed, start_s=start_s)) + "\n")
    return path


def write_session(folder: Path, xs: list[float], ys: list[float], zs: list[float], sensors: int = 3,
                  frames: int = 20, session: int = 0) -> Path:
    """One desktop-tool file per (position, sensor) under `folder`, and `folder/manifest.csv` naming them."""
    folder.mkdir(parents=True, exist_ok=True)
    manifest = folder / "manifest.csv"
    with open(manifest, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["file", "sensor", "x", "y", "z", "session"])
        k = 0
        for z in zs:
            for y in ys:
                for x in xs:
                    for s in range(1, sensors + 1):
                        name = f"p{k:04d}_s{s}.csv"
                        write_desktop_file(folder / name, frames, seed=k * 7 + s, start_s=k * 10.0)
                        w.writerow([name, s, x, y, z, session])
                    k += 1
    return manifest
