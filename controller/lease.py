"""Who commands the pump (pure): the pump's lease holder as its status reports it, and whether this
controller stands by. A holder counts until its liveliness token is seen to go, so a controller that
dies hands the loop to the standby at once (the pump releases the lease on the same token), and a
controller that has not yet heard the pump's report of its holder does not command (wall clock).

A standby imports only the holder's states (the holder the pump's status names, while alive); at the
takeover the imported model is checked against the pump's delivery history (`state_disagreement`):
a state that was not made from what this pump delivered (a poisoned state on the holder's key) is
dropped and the model is rebuilt from the history instead."""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field


@dataclass
class Lease:
    own_id: str
    holder: str = ""  # the other controller holding the pump's lease ("" : none, or we hold it)
    standby: bool = False
    controllers_alive: set[str] = field(default_factory=set)  # other controllers of the room
    gone: set[str] = field(default_factory=set)  # controllers whose token disappeared (and has not come back)
    status_seen: bool = False  # the pump has reported its lease holder at least once

    def presence(self, dev: str, alive: bool) -> bool:
        """Another controller's liveliness; True when it was the holder and has gone (take over)."""
        if dev == self.own_id:
            return False
        if alive:
            self.controllers_alive.add(dev)
            self.gone.discard(dev)
            return False
        self.controllers_alive.discard(dev)
        self.gone.add(dev)
        if dev == self.holder:
            self.holder = ""
            self.standby = False
            return True
        return False

    def on_status(self, lease_holder: str) -> None:
        """The pump's report of its lease holder. Another holder is believed unless its token is known to
        have gone (the pump may not have noticed yet): its presence need not have reached us yet, and a
        controller that commanded meanwhile would fight the holder for the pump."""
        self.status_seen = True
        self.holder = lease_holder if lease_holder and lease_holder != self.own_id and lease_holder not in self.gone else ""
        self.standby = bool(self.holder)

    def tracks(self, source: str, algorithm: str, own_algorithm: str) -> bool:
        """Whether a peer's published state is the active controller's, to track while standing by."""
        return self.standby and source == self.holder and algorithm == own_algorithm


# How far an imported state's internal model may lie from the model rebuilt from the pump's delivery history
# (ug/mL, per compartment: absolute + relative to the rebuilt value). The two are not taken at the same
# instant: the holder's last state may be a sample behind the history, and one sample at the pump's
# largest rate (3.33 mg/s into a V1 of about 4 L) moves the central compartment by about 0.8 ug/mL; the
# effect site moves by far less. A state that disagrees by more was not made from this pump's delivery.
STATE_TOLERANCE_UG_PER_ML = 1.0
STATE_TOLERANCE_REL = 0.25


def state_disagreement(imported_x_ug_per_ml: Sequence[float], replayed_x_ug_per_ml: Sequence[float],
                       abs_tol_ug_per_ml: float = STATE_TOLERANCE_UG_PER_ML,
                       rel_tol: float = STATE_TOLERANCE_REL) -> str:
    """Why an imported internal model (compartment concentrations, Ce last) cannot be the one the pump's
    delivery history gives (the model replayed through it), or "" when it agrees within the tolerance."""
    if len(imported_x_ug_per_ml) != len(replayed_x_ug_per_ml):
        return f"{len(imported_x_ug_per_ml)} compartments, the replayed model has {len(replayed_x_ug_per_ml)}"
    for i, (a, b) in enumerate(zip(imported_x_ug_per_ml, replayed_x_ug_per_ml)):
        if not (abs(a - b) <= abs_tol_ug_per_ml + rel_tol * abs(b)):  # also refuses NaN
            return (f"compartment {i + 1} at {a:.3g} ug/mL, the pump's delivery history gives {b:.3g} ug/mL "
                    f"(tolerance {abs_tol_ug_per_ml:g} + {rel_tol:.0%})")
    return ""
