"""The seed paper's model-based controller (Fig. 5).

target BIS -> inverse Hill (Eq. 5, Table 2 average PD, measured E0) -> target Ce; measured BIS ->
F1 -> inverse Hill -> apparent Ce; innovation i = F2(apparent Ce - model Ce) corrects the model's
target (target - i), so a persistent PD mismatch is removed (zero steady-state error); the
deviation d = (target - i) - model Ce becomes an infusion by effect-site targeting.

Filter time constants are in seconds: with seconds the Eq. 8 worst-case degradation of our Fig. 6
sweep crosses 30 % near the paper's Tf2 = 9.79 (README, `mcps figures`), in minutes it never does.
"""
from __future__ import annotations

import numpy as np

from controller.base import Command, ControllerSetup, Observation, register
from controller.filters import SecondOrderLowPass
from controller.targeting import EffectSiteTargeting
from devices.patient.model import inverse_hill

# Table 2 of the seed paper (from its reference [18]).
AVERAGE_PD = {"emax_bis": 87.5, "gamma": 2.69, "ce50_ug_per_ml": 4.92}


@register("model-based")
class ModelBasedController:
    def __init__(self, setup: ControllerSetup, target_bis: float = 50.0, tf1_s: float = 0.1,
                 tf2_s: float = 9.7871, ce_max_ug_per_ml: float = 10.0) -> None:
        if not (0 < target_bis < 100):
            raise ValueError(f"target BIS must be in (0, 100), got {target_bis!r}")
        self.setup = setup
        n = len(setup.patients)
        self.target_bis = float(target_bis)
        self.tf1_s, self.tf2_s, self.ce_max = float(tf1_s), float(tf2_s), float(ce_max_ug_per_ml)
        self.law = EffectSiteTargeting(setup.patients, setup.dt_s, setup.max_rate_mg_per_s)
        self.f1 = SecondOrderLowPass(self.tf1_s, setup.dt_s, n)
        self.f2 = SecondOrderLowPass(self.tf2_s, setup.dt_s, n)
        self.e0 = None  # measured baseline, from the first valid BIS
        self.innovation = np.zeros(n)
        self._last_target = np.zeros(n)
        self._started = False

    def parameters(self) -> dict[str, float | str]:
        return {"algorithm": self.name, "target_bis": self.target_bis, "tf1_s": self.tf1_s,
                "tf2_s": self.tf2_s, "ce_max_ug_per_ml": self.ce_max, **AVERAGE_PD}

    def set_target_bis(self, bis: float) -> None:
        if not (0 < bis < 100):
            raise ValueError(f"target BIS must be in (0, 100), got {bis!r}")
        self.target_bis = float(bis)

    def _inv(self, bis: np.ndarray) -> np.ndarray:
        return inverse_hill(bis, AVERAGE_PD["ce50_ug_per_ml"], AVERAGE_PD["gamma"], self.e0,
                            AVERAGE_PD["emax_bis"], self.ce_max)

    def step(self, obs: Observation) -> Command:
        self.law.advance(obs.delivered_mg_per_s)
        valid = np.asarray(obs.bis_valid, dtype=bool)
        if self.e0 is None:
            if not valid.all():
                return self._hold(obs, "waiting-for-bis")
            self.e0 = np.array(obs.bis, dtype=float)
            self.f1.reset(self.e0)
        y = self.f1.step(np.where(valid, obs.bis, self.f1.x2))
        apparent = self._inv(y)
        raw = apparent - self.law.ce_ug_per_ml
        # BIS invalid: freeze the innovation and keep targeting on the model (open loop)
        i_now = self.f2.step(np.where(valid, raw, self.innovation))
        self.innovation = np.where(valid, i_now, self.innovation)
        ce_target = self._inv(np.full_like(y, self.target_bis))
        target = np.clip(ce_target - self.innovation, 0.0, self.ce_max)
        self._last_target = target
        rate = self.law.rate_for(target)
        mode = "closed-loop" if valid.all() else "open-loop-fallback"
        return Command(rate, target, self.law.ce_ug_per_ml.copy(), self.innovation.copy(), mode)

    def _hold(self, obs: Observation, mode: str) -> Command:
        z = np.zeros(len(obs.bis))
        return Command(z, self._last_target, self.law.ce_ug_per_ml.copy(), self.innovation.copy(), mode)
