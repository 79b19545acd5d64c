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
        self.e0: np.ndarray | None = None
        self.last_rate = np.zeros(len(setup.patients))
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
        if self.e0 is None and np.all(obs.bis_valid):
            self.e0 = np.array(obs.bis, dtype=float)
        target = np.full(n, self.target_ce)
        rate = self.law.rate_for(target)
        self.last_rate = rate
        return Command(rate, target, self.law.ce_ug_per_ml.copy(), np.zeros(n), "tci")

    def warm_start(self, delivered_mg_per_s: np.ndarray, e0_bis: float | None = None) -> None:
        """Join a case under way: the internal model from the pump's delivered history."""
        self.law.replay(delivered_mg_per_s)
        if e0_bis is not None:
            self.e0 = np.full(len(self.setup.patients), float(e0_bis))

    def export_state(self) -> list[float]:
        return [*self.law.x[0]]

    def import_state(self, st: list[float]) -> None:
        if len(st) == 4:
            self.law.x = np.array([st])

    def take_over_from(self, old) -> None:
        """Bumpless: keep the old internal model and hold its current model effect-site concentration."""
        self.law.x = old.law.x.copy()
        self.e0 = getattr(old, "e0", None)
        self.set_target_ce(float(np.clip(old.law.ce_ug_per_ml[0], 0.0, 15.0)))
