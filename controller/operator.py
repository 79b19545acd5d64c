"""Operator commands to the controller (pure): what a command asks for, or why it is refused.

`decide` checks a command against the loop's situation and returns one action (the node carries it
out) or a `Refused` with its reason; nothing here touches the network. Operator input never stops the
loop: a refused command is logged, published as an alarm the sender sees, and changes nothing.
(`ack-alarm` is handled by the node scaffold.)

Role and clinical ranges (`ClinicalLimits`): a command is taken only from a configured operator id
(`--operator`, default `operator1`) that sent it on its own key (in the secured deployment the access
control lets only the operator identity put on operator keys, mcps.app.secure); a target BIS must lie
in [40, 60], a target Ce in [0.5, 8] ug/mL, a bolus at most 20 mg and at most 3 boluses in any 10
minutes of case time (all configurable).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from mcps.core.errors import McpsError
from mcps.core.messages import OperatorCommand
from mcps.core.pkpd import ml_per_h_to_mg_per_s


class LimitsError(McpsError, ValueError):
    """Clinical limits that cannot be used."""

    def __init__(self, what: str) -> None:
        super().__init__(f"operator limits: {what}")


@dataclass(frozen=True, kw_only=True)
class ClinicalLimits:
    """Who may command the controller and within which clinical ranges (units in the names)."""

    operators: tuple[str, ...] = ("operator1",)
    target_bis_min: float = 40.0
    target_bis_max: float = 60.0
    target_ce_min_ug_per_ml: float = 0.5
    target_ce_max_ug_per_ml: float = 8.0
    max_bolus_mg: float = 20.0
    max_boluses: int = 3
    bolus_window_s: float = 600.0

    def __post_init__(self) -> None:
        if not self.operators:
            raise LimitsError("at least one operator id is needed")
        if not (0 <= self.target_bis_min <= self.target_bis_max <= 100):
            raise LimitsError(f"target BIS range {self.target_bis_min}-{self.target_bis_max} not within 0-100")
        if not (0 <= self.target_ce_min_ug_per_ml <= self.target_ce_max_ug_per_ml):
            raise LimitsError("target Ce range must be ordered and non-negative")
        if not (self.max_bolus_mg >= 0 and self.max_boluses >= 0 and self.bolus_window_s > 0):
            raise LimitsError("bolus size and count must be >= 0 and the window > 0")


def sender_refusal(op: OperatorCommand, key_id: str, limits: ClinicalLimits) -> str:
    """Why a command does not come from an operator (its source not configured, or not on its own key)."""
    if op.source not in limits.operators:
        return f"{op.source!r} is not an operator of this controller ({', '.join(limits.operators)})"
    if key_id != op.source:
        return f"sent by {op.source!r} on the key of {key_id!r}"
    return ""


@dataclass(frozen=True)
class Situation:
    """What the decision depends on: controller built, pump present (ready), standing by, the pump's
    concentration, the last commanded rate and the algorithms that can be switched to."""

    built: bool
    ready: bool
    standby: bool
    concentration_mg_per_ml: float
    last_rate_ml_per_h: float
    algorithms: tuple[str, ...]
    t_s: float = 0.0  # case time now
    bolus_times_s: tuple[float, ...] = ()  # case times of the boluses given


@dataclass(frozen=True)
class SetTargetBis:
    bis: float


@dataclass(frozen=True)
class SetTargetCe:
    ce_ug_per_ml: float


@dataclass(frozen=True)
class Pause:
    """Hold the rate commanded at the pause."""

    rate_mg_per_s: float


@dataclass(frozen=True)
class Resume:
    pass


@dataclass(frozen=True)
class Bolus:
    bolus_ml: float


@dataclass(frozen=True)
class Switch:
    algorithm: str


@dataclass(frozen=True)
class Ignore:
    """Not the controller's to act on (alarm acknowledgement: the scaffold does it)."""


@dataclass(frozen=True)
class Refused:
    action: str
    reason: str


Action = SetTargetBis | SetTargetCe | Pause | Resume | Bolus | Switch | Ignore | Refused


def recent_boluses(times_s: Sequence[float], t_s: float, window_s: float) -> int:
    return sum(t_s - window_s < b <= t_s for b in times_s)


def decide(op: OperatorCommand, s: Situation, limits: ClinicalLimits | None = None) -> Action:
    """The action an operator command asks for in this situation, or why it is refused (the sender's role
    is checked first, by `sender_refusal`)."""
    lim = limits or ClinicalLimits()
    a = op.action
    if a == "ack-alarm":
        return Ignore()
    if a == "resume":
        return Resume()
    if a == "switch-algorithm":
        if op.algorithm not in s.algorithms:
            return Refused(a, f"unknown algorithm {op.algorithm!r}; available: {', '.join(s.algorithms)}")
        return Switch(op.algorithm)
    if not s.built:
        return Refused(a, "no closed loop yet: the controller is waiting for its devices")
    if a == "set-target-bis":
        if not lim.target_bis_min <= op.value <= lim.target_bis_max:
            return Refused(a, f"target BIS {op.value:g} outside the clinical range "
                              f"{lim.target_bis_min:g}-{lim.target_bis_max:g}")
        return SetTargetBis(op.value)
    if a == "set-target-ce":
        if not lim.target_ce_min_ug_per_ml <= op.value <= lim.target_ce_max_ug_per_ml:
            return Refused(a, f"target Ce {op.value:g} ug/mL outside the clinical range "
                              f"{lim.target_ce_min_ug_per_ml:g}-{lim.target_ce_max_ug_per_ml:g} ug/mL")
        return SetTargetCe(op.value)
    if a == "pause":
        return Pause(float(ml_per_h_to_mg_per_s(s.last_rate_ml_per_h, s.concentration_mg_per_ml)))
    if a == "bolus":
        if s.standby:
            return Refused(a, "standing by: another controller holds the pump")
        if not s.ready:
            return Refused(a, "no pump to give it")
        if op.value > lim.max_bolus_mg:
            return Refused(a, f"bolus of {op.value:g} mg above the clinical limit of {lim.max_bolus_mg:g} mg")
        n = recent_boluses(s.bolus_times_s, s.t_s, lim.bolus_window_s)
        if n >= lim.max_boluses:
            return Refused(a, f"{n} boluses in the last {lim.bolus_window_s / 60:g} min: at most {lim.max_boluses}")
        return Bolus(op.value / s.concentration_mg_per_ml)
    return Refused(a, "not an operator command the controller knows")
