"""What both controller nodes (`controller.node`, one drug; `controller.miso_node`, two) wire the same way:
alarms (none raised once the case has ended), clinical events, the history queryable's chunks, the bound
patient's case-end, the run loop, and the invalid mark of a BIS sample. Their pure parts (discovery, the input
gate, lockstep pairing, the lease, the mode machine) are shared by import; this is the shared wiring."""
from __future__ import annotations

import logging
import time
from typing import Any

import msgspec

from controller import modes
from controller.discovery import Discovery
from mcps.core import keys
from mcps.core.messages import BisMeasurement, CaseEvent, Message, controller_history_chunks, now_us
from mcps.core.net import Node

log = logging.getLogger("mcps.controller")

END_LINGER_S = 3.0  # wall s a controller (and a pump) answers queries after its case ended, then exits


class ControllerWiring:
    """The base of both controller nodes: what they build in their own `__init__` is declared here."""

    cfg: Any  # the node's config: its `dev_id` names the controller
    node: Node
    discovery: Discovery
    events_key: str
    taken: list[tuple[float, int, float, bool, float]]  # the history: (t_s, step, bis, valid, delivered mg/s)
    taken_stamps_us: list[int]  # stamps of the first and the latest state published
    case_ended_at: float | None  # monotonic time the bound patient's case-end arrived

    def tick(self) -> float:
        raise NotImplementedError

    def _alarm(self, a: modes.AlarmChange | None, t_s: float, count: int = 1) -> None:
        if a is not None and a.active and self.case_ended_at is not None:
            log.info("case ended: not raising %s (%s)", a.condition, a.text)
            return
        if a is not None:
            self.node.raise_alarm(self.cfg.dev_id + a.suffix, a.priority, a.condition, a.text, t_s, active=a.active,
                                  count=count)

    def _event(self, kind: str, text: str, t_s: float, step: int, value: float = 0.0, detail: str = "") -> None:
        """A clinical event of the controller's (CaseEvent on its case-event key)."""
        self.node.publish(self.events_key, CaseEvent, t_s=max(0.0, t_s), step=step, kind=kind, text=text[:2000],
                          value=value, detail=detail[:64])

    def _history(self) -> list[Message]:
        return [*controller_history_chunks(self.cfg.dev_id, list(self.taken),
                                           (self.taken_stamps_us[0], self.taken_stamps_us[1]), now_us())]

    def _on_case_event(self, key: str, ev: CaseEvent) -> None:
        """The case-end of its patient (bound, on its own key): the case is over (stops after `END_LINGER_S`)."""
        dev = keys.parse(key)[2]
        if ev.kind != "case-end" or ev.source != dev or dev != self.discovery.source("patient"):
            return
        if self.case_ended_at is None:
            log.info("case ended (%s): stopping in %g s", ev.text, END_LINGER_S)
            self.case_ended_at = time.monotonic()

    def run(self) -> None:
        try:
            self.node.run_until_stopped(self.tick)
        finally:
            self.node.close()


def invalid_sample(m: BisMeasurement) -> BisMeasurement:
    """The sample marked invalid: a control step on the model (or the law's hold) alone, its value recorded but
    not used."""
    return msgspec.structs.replace(m, valid=False)
