"""The pump's command gate: it never trusts a command blindly. Pure logic, no I/O.

Checks, in order: action, control lease (one controller at a time, renewed by every accepted
command, expiring after `lease_s` of silence), monotonic sequence numbers per controller, staleness
(a command older than its time-to-live, or, on the sim clock, for another step), and the drug
library's hard limits (rate, bolus, rolling one-hour dose). Out-of-limit commands are refused with
their reason, never clipped. A watchdog takes the pump to a safe state when the lease holder falls
silent: hold the last rate for `hold_s`, then the fallback rate (0 = stop).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

from devices.pump.model import DrugLibraryEntry


@dataclass(frozen=True)
class SafetyConfig:
    lease_s: float = 5.0
    watchdog_s: float = 3.0
    hold_s: float = 10.0
    fallback_rate_ml_per_h: float = 0.0

    def __post_init__(self) -> None:
        if not (self.lease_s > 0 and self.watchdog_s > 0 and self.hold_s >= 0 and self.fallback_rate_ml_per_h >= 0):
            raise ValueError("lease and watchdog times must be positive, hold and fallback non-negative")


@dataclass(frozen=True)
class Decision:
    accepted: bool
    reason: str = ""
    alarm: str = ""  # condition to raise when refused for a safety reason


@dataclass
class CommandGate:
    drug: DrugLibraryEntry
    cfg: SafetyConfig = field(default_factory=SafetyConfig)
    lease_holder: str = ""
    lease_renewed_s: float = -1e18
    last_seq: dict[str, int] = field(default_factory=dict)
    _dose_window: deque = field(default_factory=deque)  # (t_s, mg)
    _dose_sum: float = 0.0
    dose_limited: bool = False

    def lease_valid(self, now_s: float) -> bool:
        return bool(self.lease_holder) and now_s - self.lease_renewed_s <= self.cfg.lease_s

    def release(self, controller: str) -> bool:
        if controller == self.lease_holder:
            self.lease_holder = ""
            return True
        return False

    def expire(self) -> None:
        self.lease_holder = ""

    def check(self, *, controller: str, seq: int, action: str, rate_ml_per_h: float, bolus_ml: float,
              age_s: float, ttl_s: float, now_s: float, step_ok: bool = True,
              pending_bolus_ml: float = 0.0) -> Decision:
        if action not in ("rate", "bolus", "stop", "release"):
            return Decision(False, f"unknown action {action!r}")
        if self.lease_valid(now_s) and controller != self.lease_holder:
            return Decision(False, f"control lease held by {self.lease_holder}", "command-without-lease")
        if action == "release" and controller != self.lease_holder:
            return Decision(False, "only the lease holder can release the lease", "command-without-lease")
        ttl_s = min(ttl_s, self.cfg.watchdog_s)  # a command may not outlive the watchdog
        if age_s < -1.0:
            return Decision(False, f"command stamped {-age_s:.3f} s in the future", "stale-command")
        last = self.last_seq.get(controller)
        if last is not None and seq <= last:
            return Decision(False, f"sequence {seq} not after {last}", "command-out-of-sequence")
        if age_s > ttl_s or not step_ok:
            return Decision(False, f"stale command ({age_s:.3f} s old, ttl {ttl_s} s)" if step_ok
                            else "stale command (for another step)", "stale-command")
        if action == "rate" and rate_ml_per_h > self.drug.max_rate_ml_per_h:
            return Decision(False, f"rate {rate_ml_per_h:.1f} mL/h exceeds the drug library maximum "
                                   f"{self.drug.max_rate_ml_per_h:.1f} mL/h", "rate-limit")
        if self.dose_limited and (action == "bolus" or (action == "rate" and rate_ml_per_h > 0)):
            return Decision(False, "maximum dose per hour reached: infusion stopped", "dose-limit")
        if action == "bolus" and bolus_ml + pending_bolus_ml > self.drug.max_bolus_ml:
            return Decision(False, f"bolus {bolus_ml:.1f} mL (+{pending_bolus_ml:.1f} mL pending) exceeds the drug "
                                   f"library maximum {self.drug.max_bolus_ml:.1f} mL", "bolus-limit")
        conc = self.drug.concentration_mg_per_ml
        if action == "bolus" and self._dose_sum + (bolus_ml + pending_bolus_ml) * conc > self.drug.max_dose_mg_per_h:
            return Decision(False, "bolus would exceed the maximum dose per hour", "dose-limit")
        self.last_seq[controller] = seq
        if action == "release":
            self.release(controller)
        else:
            self.lease_holder, self.lease_renewed_s = controller, now_s
        return Decision(True)

    def record_delivery(self, now_s: float, mg: float) -> bool:
        """Track the rolling one-hour dose; False when it has reached the drug library maximum."""
        self._dose_window.append((now_s, mg))
        self._dose_sum += mg
        while self._dose_window and self._dose_window[0][0] <= now_s - 3600.0:
            self._dose_sum -= self._dose_window.popleft()[1]
        # sticky until the rolling hour has room again (10 % below the limit)
        if self._dose_sum >= self.drug.max_dose_mg_per_h:
            self.dose_limited = True
        elif self._dose_sum < 0.9 * self.drug.max_dose_mg_per_h:
            self.dose_limited = False
        return not self.dose_limited

    @property
    def dose_last_hour_mg(self) -> float:
        return self._dose_sum


@dataclass
class Watchdog:
    """Supervision of the lease holder: running -> safe-hold (last rate) -> fallback."""

    cfg: SafetyConfig
    state: str = "running"
    since_s: float = 0.0

    def update(self, now_s: float, last_valid_s: float, holder_present: bool, supervised: bool) -> str:
        """supervised: a controller has held the lease; returns the new state."""
        if not supervised:
            self.state = "running"
            return self.state
        silent = (now_s - last_valid_s > self.cfg.watchdog_s) or not holder_present
        if not silent:
            self.state = "running"
        elif self.state == "running":
            self.state, self.since_s = "safe-hold", now_s
        elif self.state == "safe-hold" and now_s - self.since_s >= self.cfg.hold_s:
            self.state = "fallback"
        return self.state
