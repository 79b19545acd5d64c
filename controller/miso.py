"""The two-drug (MISO) controller contract and registry: one BIS in, a propofol and a remifentanil rate out.

A MISO controller is built as `cls(n_patients, dt_s, target_bis=..., **parameters)` and offers:
- `step(obs, *, propofol_pump=True, remifentanil_pump=True) -> controller.miso_pid.MisoCommand`: one sample
  (`obs` a `controller.base.Observation`; the pump flags say which pumps are there, per patient or for all);
- `parameters() -> dict`: the constructor's keyword arguments (`cls(n, dt, **c.parameters())` is equal);
- `set_target_bis(bis)`, `export_state() -> State | None` (N = 1) and `import_state(state)`.
Rates: propofol mg/s, remifentanil ug/s. The registry names them for the trial, the network and audit.
"""
from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from controller.base import ControllerError, Observation, State
from controller.miso_mpc import MisoMPC
from controller.miso_pid import MisoCommand, MisoPID


class MisoController(Protocol):
    """What a two-drug controller offers (module docstring)."""

    n: int
    dt_s: float
    target_bis: float

    def step(self, obs: Observation, *, propofol_pump: bool | np.ndarray = True,
             remifentanil_pump: bool | np.ndarray = True) -> MisoCommand: ...

    def parameters(self) -> dict[str, Any]: ...

    def set_target_bis(self, bis: float) -> None: ...

    def export_state(self) -> State | None: ...

    def import_state(self, state: Any) -> None: ...


MISO_CONTROLLERS: dict[str, type[Any]] = {"miso-pid": MisoPID, "miso-mpc": MisoMPC}


class UnknownMisoController(ControllerError):
    def __init__(self, name: str) -> None:
        super().__init__(f"unknown two-drug controller {name!r}; known: {', '.join(sorted(MISO_CONTROLLERS))}")


def make_miso(name: str, n_patients: int, dt_s: float, **params: Any) -> MisoController:
    """The registered two-drug controller `name` for N patients at `dt_s` with the given keyword arguments."""
    try:
        cls = MISO_CONTROLLERS[name]
    except KeyError:
        raise UnknownMisoController(name) from None
    ctrl: MisoController = cls(n_patients, dt_s, **params)
    return ctrl
