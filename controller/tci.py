"""Manual target-controlled infusion: the anaesthetist sets the effect-site target, no BIS feedback."""
from __future__ import annotations

from typing import Any

import numpy as np

from controller.base import (
    BaseController,
    Command,
    ControllerError,
    ControllerSetup,
    Handover,
    Modes,
    Observation,
    State,
    Unsupported,
    register,
)


class TciState(State, frozen=True, tag="tci/1"):
    """One patient's TCI state: the internal Schnider model (ug/mL, Ce last) and the effect-site target."""

    model_x_ug_per_ml: tuple[float, float, float, float]
    target_ce_ug_per_ml: float


@register("tci")
class TargetControlledInfusion(BaseController):
    state_type = TciState

    def __init__(self, setup: ControllerSetup, target_ce_ug_per_ml: float = 4.0) -> None:
        super().__init__(setup)
        self.set_target_ce(target_ce_ug_per_ml)

    def parameters(self) -> dict[str, Any]:
        return {"target_ce_ug_per_ml": self.target_ce}

    def set_target_ce(self, ce_ug_per_ml: float) -> None:
        if not (0 <= ce_ug_per_ml <= 15):
            raise ControllerError(f"target Ce must be in [0, 15] ug/mL, got {ce_ug_per_ml!r}")
        self.target_ce = float(ce_ug_per_ml)

    def set_target_bis(self, bis: float) -> None:
        raise Unsupported(self.name, "a BIS target", "TCI has no BIS feedback; set an effect-site target instead")

    def step(self, obs: Observation) -> Command:
        self.law.advance(obs.delivered_mg_per_s)
        n = len(obs.bis)
        if self.e0 is None and np.all(obs.bis_valid):
            self.e0 = np.array(obs.bis, dtype=float)
        target = np.full(n, self.target_ce)
        rate = self.law.rate_for(target)
        self.last_rate = rate
        return Command(rate, target, self.law.ce_ug_per_ml.copy(), np.zeros(n), Modes.TCI)

    def export_state(self) -> TciState | None:
        if len(self.setup.patients) != 1:
            return None
        x = self.law.x[0]
        return TciState((float(x[0]), float(x[1]), float(x[2]), float(x[3])), self.target_ce)

    def import_state(self, state: State) -> None:
        st = self._own(state, TciState)
        self.law.x = np.array([st.model_x_ug_per_ml])
        self.target_ce = st.target_ce_ug_per_ml

    def take_over(self, h: Handover) -> None:
        """Bumpless: keep the old internal model and hold its current model effect-site concentration."""
        self.law.x = h.model_x_ug_per_ml.copy()
        self.e0 = h.e0_bis
        self.last_rate = h.last_rate_mg_per_s.copy()
        self.set_target_ce(float(np.clip(h.model_x_ug_per_ml[0, 3], 0.0, 15.0)))
