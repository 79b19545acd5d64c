"""The controller plug-in interface and its registry.

Every controller is vectorised over a leading patient axis of length N (the in-process runner
drives many patients; the controller process uses N = 1) and is chosen by name.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, NamedTuple, Protocol

import numpy as np

from mcps.core.pkpd import PatientTraits


class ControllerError(ValueError):
    """A controller that cannot be built or run as asked."""


class UnknownController(ControllerError):
    def __init__(self, name: str) -> None:
        super().__init__(f"unknown controller {name!r}; available: {', '.join(available())}")


class Observation(NamedTuple):
    """What a controller sees at one sample: t_s, measured BIS, its validity, and the infusion the
    pump reports as delivered over the previous sample period (average mg/s). (A NamedTuple: built
    every sample, and immutable at a tenth of a frozen dataclass's construction cost.)"""

    t_s: float
    bis: np.ndarray
    bis_valid: np.ndarray
    delivered_mg_per_s: np.ndarray


class Command(NamedTuple):
    """A controller's decision: the infusion rate to ask for, and its internal signals for display."""

    rate_mg_per_s: np.ndarray
    target_ce_ug_per_ml: np.ndarray
    model_ce_ug_per_ml: np.ndarray
    innovation_ug_per_ml: np.ndarray
    mode: str = "closed-loop"


@dataclass(frozen=True)
class ControllerSetup:
    """What every controller is built from: the patients' demographics (for the internal PK model),
    the sample time and the pump's maximum rate."""

    patients: tuple[PatientTraits, ...]
    dt_s: float = 1.0
    max_rate_mg_per_s: float = 1200.0 * 10.0 / 3600.0

    def __post_init__(self) -> None:
        if not self.patients:
            raise ControllerError("a controller needs at least one patient")
        if not (self.dt_s > 0):
            raise ControllerError(f"sample time must be positive, got {self.dt_s!r}")
        if not (self.max_rate_mg_per_s > 0):
            raise ControllerError(f"maximum rate must be positive, got {self.max_rate_mg_per_s!r}")


class Controller(Protocol):
    name: ClassVar[str]

    def step(self, obs: Observation) -> Command: ...

    def set_target_bis(self, bis: float) -> None: ...

    def parameters(self) -> dict[str, float | str]: ...


_REGISTRY: dict[str, Callable[..., Controller]] = {}


def register(name: str):
    def deco(cls):
        cls.name = name
        _REGISTRY[name] = cls
        return cls
    return deco


def available() -> list[str]:
    _load_builtins()
    return sorted(_REGISTRY)


def create(name: str, setup: ControllerSetup, **params) -> Controller:
    """Build the controller registered under `name` (model-based, pid, tci)."""
    _load_builtins()
    try:
        cls = _REGISTRY[name]
    except KeyError:
        raise UnknownController(name) from None
    return cls(setup, **params)


def _load_builtins() -> None:
    from controller import model_based, pid, tci  # noqa: F401  (registration side effect)
