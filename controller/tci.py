"""Manual target-controlled infusion: the anaesthetist sets the effect-site target, no BIS feedback."""
from __future__ import annotations

import numpy as np

from controller.base import Command, ControllerSetup, Observation, register
from controller.targeting import EffectSiteTargeting


@register("tci")
class TargetControlledInfusion:
    def __init__(self, setup: ControllerSetup, target_ce_ug_per_ml: float = 4.0) -> None:
        self.setup = setup
        self.law = EffectSiteTargeting(setup.patients, setup.dt_s, setup.max_rate_mg_per_s)
        self.set_target_ce(target_ce_ug_per_ml)

    def parameters(self) -> dict[str, float | str]:
        return {"algorithm": self.name, "target_ce_ug_per_ml": self.target_ce}

    def set_target_ce(self, ce: float) -> None:
        if not (0 <= ce <= 15):
            raise ValueError(f"target Ce must be in [0, 15] ug/mL, got {ce!r}")
        self.target_ce = float(ce)

    def set_target_bis(self, bis: float) -> None:
        raise ValueError("TCI has no BIS target; set an effect-site target instead")

    def step(self, obs: Observation) -> Command:
        self.law.advance(obs.delivered_mg_per_s)
        n = len(obs.bis)
        target = np.full(n, self.target_ce)
        rate = self.law.rate_for(target)
        return Command(rate, target, self.law.ce_ug_per_ml.copy(), np.zeros(n), "tci")
