"""Who commands the pump (pure): the pump's lease holder as its status reports it, and whether this
controller stands by. A holder counts only while its liveliness token is there, so a controller that
dies hands the loop to the standby at once (the pump releases the lease on the same token)."""
from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class Lease:
    own_id: str
    holder: str = ""  # the other controller holding the pump's lease ("" : none, or we hold it)
    standby: bool = False
    controllers_alive: set[str] = field(default_factory=set)  # other controllers of the room

    def presence(self, dev: str, alive: bool) -> bool:
        """Another controller's liveliness; True when it was the holder and has gone (take over)."""
        if dev == self.own_id:
            return False
        if alive:
            self.controllers_alive.add(dev)
            return False
        self.controllers_alive.discard(dev)
        if dev == self.holder:
            self.holder = ""
            self.standby = False
            return True
        return False

    def on_status(self, lease_holder: str) -> None:
        """The pump's report of its lease holder."""
        self.holder = lease_holder if lease_holder in self.controllers_alive else ""
        self.standby = bool(self.holder) and self.holder != self.own_id

    def tracks(self, source: str, algorithm: str, own_algorithm: str) -> bool:
        """Whether a peer's published state is the active controller's, to track while standing by."""
        return self.standby and source == self.holder and algorithm == own_algorithm
