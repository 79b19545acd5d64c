"""Lockstep pairing (sim clock, pure): step k is decided on the BIS sample of step k and the delivery the
pump reported for step k - 1 (none before step 0), in step order, each step once.

A sample of the step just decided is a re-send (the monitor lost our answer or re-sent after 0.2 s):
the controller answers it with the same command again; anything older is ignored.

Both maps are fed from the network, so they are bounded: a sample or delivery is kept only for a step
within `WINDOW_STEPS` of the next one to decide (a delivery from step `k_next - 1` on, the one the next
decision needs). In lockstep the monitor and the pump wait for the controller's answer before their
next step, so a genuine sample is at most a step ahead and a genuine delivery at most one behind; 8
steps leave room for re-sends and reordering, and a step beyond it (e.g. 2**62) is ignored (AHEAD)
rather than kept for ever.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from enum import Enum

from mcps.core.messages import BisMeasurement


class Arrival(Enum):
    """What a BIS sample is to the pairing."""

    NEW = "new"  # waits for its pair (or is decided now)
    RESENT = "resent"  # the step just decided: answer with the same command
    STALE = "stale"  # older: ignore
    AHEAD = "ahead"  # beyond the window of steps kept: ignore


WINDOW_STEPS = 8  # how far beyond the next step to decide a sample or delivery is kept (see the docstring)


@dataclass
class LockstepPairing:
    k_next: int = 0  # the next step to decide
    bis_wait: dict[int, BisMeasurement] = field(default_factory=dict)
    delivered: dict[int, float] = field(default_factory=dict)  # step -> delivered mg/s reported by the pump

    def on_delivery(self, step: int, delivered_mg_per_s: float) -> Arrival:
        """Keep the pump's delivery of `step` if a decision still needs it (see the module docstring)."""
        if step < self.k_next - 1:
            return Arrival.STALE
        if step > self.k_next + WINDOW_STEPS:
            return Arrival.AHEAD
        self.delivered[step] = delivered_mg_per_s
        return Arrival.NEW

    def on_bis(self, m: BisMeasurement) -> Arrival:
        if m.step < self.k_next:
            return Arrival.RESENT if m.step == self.k_next - 1 else Arrival.STALE
        if m.step > self.k_next + WINDOW_STEPS:
            return Arrival.AHEAD
        self.bis_wait[m.step] = m
        return Arrival.NEW

    def ready(self) -> Iterator[tuple[BisMeasurement, float]]:
        """The steps that can be decided now, in order: (BIS sample, delivered mg/s over the step before).
        Each is consumed (the step counts as decided) as it is yielded."""
        while self.k_next in self.bis_wait and (self.k_next == 0 or self.k_next - 1 in self.delivered):
            k = self.k_next
            m = self.bis_wait.pop(k)
            d = 0.0 if k == 0 else self.delivered.pop(k - 1)
            self.k_next = k + 1
            yield m, d
