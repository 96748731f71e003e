"""Drone adapters behind one interface (`base.Drone`), picked by name: `make_drone("sim", ...)`.

Adapters are imported only when asked for, so the simulator never needs djitellopy and the real
drone never needs the simulated world.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from collector.drone.base import CameraFrame, Drone, DroneError, DroneProfile, DroneState

DroneFactory = Callable[..., Drone]
_REGISTRY: dict[str, DroneFactory] = {}


def register_drone(kind: str, factory: DroneFactory) -> None:
    """Make `make_drone(kind, **kwargs)` call `factory(**kwargs)`."""
    _REGISTRY[kind] = factory


def _sim(**kwargs: Any) -> Drone:
    from collector.drone.sim import SimTello

    return SimTello(**kwargs)


def _tello(**kwargs: Any) -> Drone:
    from collector.drone.tello import TelloDrone

    return TelloDrone(**kwargs)


register_drone("sim", _sim)
register_drone("tello", _tello)


def make_drone(kind: str, **kwargs: Any) -> Drone:
    """A drone adapter by name ("sim", "tello"); keyword arguments go to its constructor."""
    try:
        factory = _REGISTRY[kind]
    except KeyError:
        raise DroneError(f"unknown drone kind {kind!r}; known: {', '.join(sorted(_REGISTRY))}") from None
    return factory(**kwargs)


__all__ = ["CameraFrame", "Drone", "DroneError", "DroneProfile", "DroneState", "make_drone", "register_drone"]
