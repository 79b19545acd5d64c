"""Operator commands to the controller (pure): what a command asks for, or why it is refused.

`decide` checks a command against the loop's situation and returns one action (the node carries it
out) or a `Refused` with its reason; nothing here touches the network. Operator input never stops the
loop: a refused command is logged and changes nothing. (`ack-alarm` is handled by the node scaffold.)
"""
from __future__ import annotations

from dataclasses import dataclass

from mcps.core.messages import OperatorCommand
from mcps.core.pkpd import ml_per_h_to_mg_per_s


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


def decide(op: OperatorCommand, s: Situation) -> Action:
    """The action an operator command asks for in this situation, or why it is refused."""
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
        return SetTargetBis(op.value)
    if a == "set-target-ce":
        return SetTargetCe(op.value)
    if a == "pause":
        return Pause(float(ml_per_h_to_mg_per_s(s.last_rate_ml_per_h, s.concentration_mg_per_ml)))
    if a == "bolus":
        if s.standby:
            return Refused(a, "standing by: another controller holds the pump")
        if not s.ready:
            return Refused(a, "no pump to give it")
        return Bolus(op.value / s.concentration_mg_per_ml)
    return Refused(a, "not an operator command the controller knows")
