"""Model kinds by name: "sis-<backbone>" and "single-task-<backbone>" -> an untrained torch module.

Kept apart from training (localization.train) and from the report's model registry (localization.zoo), so
the models folder depends on nothing outside it.
"""

from __future__ import annotations

from localization.models.backbones import BACKBONES
from localization.models.sis import SingleTaskModel, SisModel

FAMILIES = ("sis", "single-task")


def parse_kind(kind: str) -> tuple[str, str]:
    """"sis-mobilenet" -> ("sis", "mobilenet"); "single-task-resnet" -> ("single-task", "resnet")."""
    for family in FAMILIES:
        prefix = family + "-"
        if kind.startswith(prefix) and kind[len(prefix):] in BACKBONES:
            return family, kind[len(prefix):]
    raise ValueError(f"unknown model kind {kind!r}; expected sis-<b> or single-task-<b>, b in {BACKBONES}")


def make_model(kind: str, n_sensors: int, f: int, f_h: int = 128, hidden: int = 128,
               fusion: str = "concat") -> SisModel | SingleTaskModel:
    """A freshly initialised model of `kind` for S = n_sensors sensors and f amplitudes per sensor."""
    family, backbone = parse_kind(kind)
    if family == "sis":
        return SisModel(backbone=backbone, n_sensors=n_sensors, f=f, f_h=f_h, hidden=hidden, fusion=fusion)
    return SingleTaskModel(backbone=backbone, n_sensors=n_sensors, f=f, f_h=f_h, hidden=hidden)
