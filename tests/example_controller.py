"""A controller plug-in written only against the contract (controller.base): a proportional law on BIS."""
from __future__ import annotations

import numpy as np

from controller.base import BaseController, Command, ControllerSetup, Modes, Observation, State, register


class ProportionalState(State, frozen=True, tag="proportional/1"):
    last_rate_mg_per_s: float


@register("proportional")
class Proportional(BaseController):
    """rate = gain * (BIS - target), clipped to the pump; holds the last rate while BIS is invalid."""

    state_type = ProportionalState
    target_bis: float

    def __init__(self, setup: ControllerSetup, target_bis: float = 50.0, gain_mg_per_s_per_bis: float = 0.02) -> None:
        super().__init__(setup)
        self.target_bis, self.gain = float(target_bis), float(gain_mg_per_s_per_bis)

    def parameters(self) -> dict[str, float]:
        return {"target_bis": self.target_bis, "gain_mg_per_s_per_bis": self.gain}

    def set_target_bis(self, bis: float) -> None:
        self.target_bis = float(bis)

    def step(self, obs: Observation) -> Command:
        self.law.advance(obs.delivered_mg_per_s)  # the internal model, for a bumpless switch to another law
        u = np.clip(self.gain * (obs.bis - self.target_bis), 0.0, self.setup.max_rate_mg_per_s)
        self.last_rate = np.where(obs.bis_valid, u, self.last_rate)
        n = len(u)
        return Command(self.last_rate, np.full(n, np.nan), self.law.ce_ug_per_ml.copy(), np.zeros(n),
                       Modes.CLOSED_LOOP if np.all(obs.bis_valid) else Modes.HOLD_LAST_RATE)

    def export_state(self) -> ProportionalState:
        return ProportionalState(float(self.last_rate[0]))

    def import_state(self, state: State) -> None:
        self.last_rate = np.array([self._own(state, ProportionalState).last_rate_mg_per_s])
