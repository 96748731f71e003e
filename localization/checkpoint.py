"""Checkpoints of trained SiS / single-task models: one file, verified before anything in it is used.

Layout: one header line `ciuav-localization-checkpoint 2 sha256=<64 hex>` then the torch.save payload
(plain types and tensors only, read back with weights_only=True). The hash covers every payload byte, so a
file damaged anywhere (a bad sector, an interrupted copy, 5 KB overwritten) is refused with a clear error
instead of loading weights that put the drone 25-41 m away. The settings the user's data will be prepared
with (`meta`: preprocess, sensor ids, subcarriers, rate) are validated on load as well. Files are written
atomically (temp file, fsync, rename) and readable by others (0644), like any model file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

from collector.atomic import atomic_write
from localization.models.factory import make_model, parse_kind
from localization.models.memory import SPACES
from localization.signal import Preprocess
from localization.train import TrainConfig, Trained

CHECKPOINT_FORMAT = "ciuav-localization-checkpoint"
CHECKPOINT_VERSION = 2  # 1: a bare torch file without a content hash (refused: retrain)
FILE_MODE = 0o644


class CheckpointError(RuntimeError):
    """A checkpoint file is unreadable, damaged, or does not match the model it claims to hold."""


def _header(digest: str) -> bytes:
    return f"{CHECKPOINT_FORMAT} {CHECKPOINT_VERSION} sha256={digest}\n".encode()


def write_payload(payload: dict, path: str | os.PathLike) -> Path:
    """Hash-prefixed torch payload into `path`, atomically, mode 0644."""
    path = Path(path)
    buffer = io.BytesIO()
    torch.save(payload, buffer)
    body = buffer.getvalue()
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(handle) -> None:
        handle.write(_header(hashlib.sha256(body).hexdigest()))
        handle.write(body)
        os.fchmod(handle.fileno(), FILE_MODE)  # readable by others, whatever the umask

    atomic_write(path, write)
    return path


def read_payload(path: str | os.PathLike) -> dict:
    """The verified payload of a checkpoint file; CheckpointError naming the file on any defect."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f"{path}: cannot read the checkpoint ({exc.strerror or exc})") from exc
    head, sep, body = raw.partition(b"\n")
    words = head[:200].decode("ascii", "replace").split(" ")
    if not sep or len(words) != 3 or words[0] != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a {CHECKPOINT_FORMAT} file (a checkpoint from before version "
                              f"{CHECKPOINT_VERSION} must be retrained)")
    if words[1] != str(CHECKPOINT_VERSION):
        raise CheckpointError(f"{path}: version {words[1][:20]!r}, this code reads {CHECKPOINT_VERSION}")
    digest = words[2].removeprefix("sha256=")
    if hashlib.sha256(body).hexdigest() != digest:
        raise CheckpointError(f"{path}: damaged checkpoint: its content does not match the sha256 in its "
                              f"header ({len(body)} bytes); copy it again or retrain")
    try:
        payload = torch.load(io.BytesIO(body), map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a payload it cannot read
        raise CheckpointError(f"{path}: unreadable checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict):
        raise CheckpointError(f"{path}: payload is {type(payload).__name__}, expected a dict")
    return payload


def save_checkpoint(trained: Trained, path: str | os.PathLike) -> Path:
    """State dict, settings (plain types), provenance and the SiS fingerprint memory, in one verified file."""
    memory = None
    if trained.memory:
        memory = {k: (torch.from_numpy(np.ascontiguousarray(v)) if isinstance(v, np.ndarray) else v)
                  for k, v in trained.memory.items()}
    payload = {
        "kind": trained.kind, "model_settings": dict(trained.model.settings),
        "config": dataclasses.asdict(trained.config), "state_dict": trained.model.state_dict(),
        "history": trained.history, "best_epoch": trained.best_epoch, "best_step": trained.best_step,
        "steps_run": trained.steps_run, "wall_time_s": trained.wall_time_s, "n_train": trained.n_train,
        "meta": trained.meta, "memory": memory,
    }
    return write_payload(payload, path)


def _check_meta(meta: Any) -> dict:
    """The data settings a checkpoint's users prepare their data with: each must be usable."""
    if not isinstance(meta, dict):
        raise ValueError(f"meta must be a dict, got {type(meta).__name__}")
    pre = meta.get("preprocess", {})
    if not isinstance(pre, dict):
        raise ValueError(f"meta.preprocess must be a dict of Preprocess settings, got {pre!r:.80}")
    known = {f.name for f in dataclasses.fields(Preprocess)}
    unknown = sorted(set(pre) - known)
    if unknown:
        raise ValueError(f"meta.preprocess: unknown setting(s) {unknown} (known: {sorted(known)})")
    try:
        Preprocess(**pre)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"meta.preprocess: {exc}") from None
    for key in ("sensor_ids", "subcarriers"):
        v = meta.get(key, [])
        if not isinstance(v, (list, tuple)) or not all(isinstance(i, int) and not isinstance(i, bool) for i in v):
            raise ValueError(f"meta.{key} must be a list of integers, got {v!r:.80}")
    rate = meta.get("rate_hz", 50.0)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
        raise ValueError(f"meta.rate_hz must be a positive number, got {rate!r:.40}")
    return dict(meta)


def _memory(raw: Any, model) -> dict | None:
    if raw is None:
        return None
    if not isinstance(raw, dict) or raw.get("space") not in SPACES[1:]:
        raise ValueError(f"memory must be None or a dict with space in {SPACES[1:]}")
    X, mask, y = (np.asarray(raw[k].numpy()) for k in ("X", "mask", "y"))
    if X.ndim != 3 or X.shape[1:] != (model.n_sensors, model.f) or mask.shape != X.shape[:2] or y.shape != (len(X), 3):
        raise ValueError(f"memory arrays do not fit the model: X {X.shape}, mask {mask.shape}, y {y.shape}")
    k, t, rho = int(raw["k"]), float(raw["t"]), float(raw.get("rho", math.inf))  # no rho: written before the ratio test
    if k < 1 or not t >= 0 or not rho > 0:
        raise ValueError(f"memory k must be >= 1, t >= 0 and rho > 0, got {k}, {t}, {rho}")
    return {"space": raw["space"], "k": k, "t": t, "rho": rho, "X": X.astype(np.float32), "mask": mask.astype(bool),
            "y": y.astype(np.float32)}


def load_checkpoint(path: str | os.PathLike) -> Trained:
    """Load a checkpoint written by save_checkpoint; any defect raises CheckpointError naming the file."""
    payload = read_payload(path)
    try:
        kind = payload["kind"]
        settings = payload["model_settings"]
        family, backbone = parse_kind(kind)
        model = make_model(kind, settings["n_sensors"], settings["f"], settings["f_h"], settings["hidden"],
                           settings.get("fusion", "mean"))
        if settings.get("backbone") != backbone:
            raise ValueError(f"model_settings backbone {settings.get('backbone')!r} does not match kind {kind!r}")
        model.load_state_dict(payload["state_dict"], strict=True)
        config = TrainConfig(**payload["config"])
        meta = _check_meta(payload.get("meta", {}))
        memory = _memory(payload.get("memory"), model) if family == "sis" else None
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError) as exc:
        raise CheckpointError(f"{path}: mismatched checkpoint ({type(exc).__name__}: {exc})") from exc
    model.eval()
    return Trained(kind=kind, model=model, config=config, history=list(payload.get("history", [])),
                   best_epoch=int(payload.get("best_epoch", 0)), best_step=int(payload.get("best_step", 0)),
                   steps_run=int(payload.get("steps_run", 0)), wall_time_s=float(payload.get("wall_time_s", 0.0)),
                   n_train=int(payload.get("n_train", 0)), meta=meta, memory=memory)
