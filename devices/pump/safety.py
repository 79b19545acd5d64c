"""The pump's command gate: it never trusts a command blindly. Pure logic, no I/O.

Checks, in order:

1. identity (signed mode, the gate has a `Verifier`): the command's Ed25519 signature must verify
   against the key provisioned for its `controller_id` (`mcps.core.signing`). A command that does not
   verify is refused before anything else and changes no state; one that claims the lease holder's
   identity raises the high-priority condition "command-identity" (other ids: medium);
2. the action;
3. the control lease: one controller at a time, renewed by every accepted command, expiring after
   `lease_s` of silence. It passes only to whom it should: when its holder dies (its liveliness token
   disappears, the watchdog reaches its fallback, or the lease runs out) the lease goes at once only to
   that holder (a new incarnation of it) or to a designated standby (`SafetyConfig.standby_controllers`);
   any other controller only after `takeover_grace_s`, and then with the high-priority condition
   "lease-takeover" active for as long as it holds the lease. Never to the first claimant. A lease
   released by its holder (or never held) is free for any controller;
4. staleness: a command stamped more than 1 s in the future, older than its time-to-live (capped at
   the watchdog time), or, on the sim clock, for another step;
5. the drug library's fixed limits (rate, bolus including what is still pending);
6. sequence numbers, per controller: strictly after the last accepted one and at most
   `MAX_SEQ_STEP` after it (the first command of a controller: below `MAX_SEQ_STEP`). A command
   refused up to here never changes `last_seq`, so a made-up sequence number never locks out the real
   holder. When a controller's liveliness token (re)appears (`new_incarnation`) its numbering may
   restart: the first command that reaches this check afterwards restarts it if its number is below
   `MAX_SEQ_STEP`, else the old numbering goes on (a link flap, or a token declared by anyone with the
   holder's id, does not lock out the holder);
7. the rolling one-hour dose. An in-order command of the holder refused here does use up its sequence
   number (a controller refused for a long dose-limited spell is not then locked out by its own count).

Out-of-limit commands are refused with their reason, never clipped. A watchdog takes the pump to a
safe state when the lease holder falls silent: hold the last rate for `hold_s`, then the fallback
rate (0 = stop).

Alarms (IEC 60601-1-8 priorities) are latched in an `AlarmLatch`: a condition is raised once, counts
its occurrences while active, and is published again only when it escalates or clears, so a flood of
refused commands costs a bounded number of alarm messages. A condition clears only by itself: a
refused-command condition after `alarm_clear_s` without an occurrence, the watchdog's when the lease
holder is back, the dose limit when the hour has room, the takeover when that holder's lease ends;
never by another party's command.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Literal

from devices.pump.model import DrugLibraryEntry, PumpError
from mcps.core.messages import PumpCommand
from mcps.core.signing import Verifier

MAX_SEQ_STEP = 1000  # a command's sequence number may run at most this far ahead of the last accepted one

Priority = Literal["low", "medium", "high"]
RANK: dict[str, int] = {"": 0, "low": 1, "medium": 2, "high": 3}

# the priority of each condition the gate and the watchdog raise (the node adds its own device faults)
MIN_STAMP_US = 10**15  # 2001-09-09 in us since the epoch: a smaller stamp is seconds or milliseconds

PRIORITY: dict[str, Priority] = {
    "command-identity": "medium",           # high when it claims the lease holder's identity
    "command-malformed": "medium",          # undecodable, source not its controller, stamp in another unit
    "command-without-token": "medium",      # its controller has no liveliness token
    "command-without-lease": "medium",
    "command-out-of-sequence": "low",       # a duplicate or late command: it happens without an attacker
    "command-sequence-jump": "medium",      # high when it claims the lease holder's identity
    "stale-command": "medium",
    "rate-limit": "medium",
    "bolus-limit": "medium",
    "dose-limit": "high",
    "lease-takeover": "high",
    "controller-silent": "high",
    "syringe-empty": "high",                # device faults the pump node raises itself
    "occlusion": "high",
}


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    """Lease, watchdog and lease-passing times in case seconds; rates in mL/h.

    standby_controllers: the controllers that may take the lease at once when its holder dies;
    takeover_grace_s: how long any other controller must wait after the holder's death;
    alarm_clear_s: a refused-command alarm clears after this long without another occurrence."""

    lease_s: float = 5.0
    watchdog_s: float = 3.0
    hold_s: float = 10.0
    fallback_rate_ml_per_h: float = 0.0
    standby_controllers: tuple[str, ...] = ()
    takeover_grace_s: float = 10.0
    alarm_clear_s: float = 5.0

    def __post_init__(self) -> None:
        if not (self.lease_s > 0 and self.watchdog_s > 0 and self.hold_s >= 0 and self.fallback_rate_ml_per_h >= 0):
            raise PumpError("lease and watchdog times must be positive, hold and fallback non-negative")
        if not (self.takeover_grace_s >= 0 and self.alarm_clear_s > 0):
            raise PumpError(f"takeover grace must be non-negative and alarm clearing time positive, got "
                            f"{self.takeover_grace_s!r} and {self.alarm_clear_s!r}")
        if not isinstance(self.standby_controllers, tuple) or not all(
                isinstance(c, str) and c for c in self.standby_controllers):
            raise PumpError(f"standby controllers must be a tuple of controller ids, got {self.standby_controllers!r}")


@dataclass(frozen=True)
class Decision:
    accepted: bool
    reason: str = ""
    alarm: str = ""  # the condition this command raised or counted ("" for none)
    priority: Priority | Literal[""] = ""  # that condition's priority for this command
    # the command passed identity, lease and freshness: it is its sender's command for now, refused (if at
    # all) for what it asks (library limits, sequence, dose); always True when accepted
    attributed: bool = False


# -- alarms -------------------------------------------------------------------------------------
@dataclass
class ActiveAlarm:
    priority: Priority
    text: str
    count: int
    raised_s: float
    last_s: float
    transient: bool  # cleared by quiet (an event condition), else only by an explicit clear


@dataclass(frozen=True)
class AlarmChange:
    """What the node publishes: a condition raised, escalated or cleared, with its occurrence count."""

    condition: str
    priority: Priority
    text: str
    active: bool
    count: int
    t_s: float


@dataclass
class AlarmLatch:
    """Active alarm conditions, each raised once until it clears, with a count of occurrences.

    `occur` raises a condition (or counts another occurrence of an active one); `clear` ends it;
    `update` ends transient conditions without an occurrence for `clear_s`. Every raise, escalation
    and clear is queued as an `AlarmChange` for `drain`; nothing else is."""

    clear_s: float
    active: dict[str, ActiveAlarm] = field(default_factory=dict)
    _changes: deque[AlarmChange] = field(default_factory=lambda: deque(maxlen=1024))

    def occur(self, condition: str, priority: Priority, text: str, now_s: float, transient: bool = True) -> bool:
        """True when this raised the condition or escalated its priority (a change to publish)."""
        a = self.active.get(condition)
        if a is None:
            self.active[condition] = ActiveAlarm(priority, text, 1, now_s, now_s, transient)
            self._changes.append(AlarmChange(condition, priority, text, True, 1, now_s))
            return True
        a.count += 1
        a.last_s = max(a.last_s, now_s)
        a.transient = a.transient and transient
        if RANK[priority] > RANK[a.priority]:
            a.priority, a.text = priority, text
            self._changes.append(AlarmChange(condition, priority, text, True, a.count, now_s))
            return True
        return False

    def clear(self, condition: str, now_s: float, text: str = "") -> bool:
        """End an active condition; True when it was active."""
        a = self.active.pop(condition, None)
        if a is None:
            return False
        self._changes.append(AlarmChange(condition, a.priority, text or f"{condition} cleared", False, a.count, now_s))
        return True

    def update(self, now_s: float) -> None:
        if not self.active:  # (every command and every tick: usually nothing is active)
            return
        for condition, a in list(self.active.items()):
            if a.transient and now_s - a.last_s >= self.clear_s:
                self.clear(condition, now_s, f"{condition}: no occurrence for {self.clear_s:g} s "
                                             f"({a.count} in all)")

    def is_active(self, condition: str) -> bool:
        return condition in self.active

    def count(self, condition: str) -> int:
        a = self.active.get(condition)
        return a.count if a is not None else 0

    def drain(self) -> list[AlarmChange]:
        """The changes since the last drain, oldest first."""
        if not self._changes:
            return []
        out = list(self._changes)
        self._changes.clear()
        return out


# -- the gate -----------------------------------------------------------------------------------
@dataclass
class CommandGate:
    drug: DrugLibraryEntry
    cfg: SafetyConfig = field(default_factory=SafetyConfig)
    verifier: Verifier | None = None  # signed mode: every command's signature must verify
    lease_holder: str = ""
    lease_renewed_s: float = -1e18
    last_seq: dict[str, int] = field(default_factory=dict)
    _dose_window: deque = field(default_factory=deque)  # (t_s, mg)
    _dose_sum: float = 0.0
    dose_limited: bool = False
    alarms: AlarmLatch = field(init=False)  # built from cfg (alarm_clear_s)
    restartable: set[str] = field(default_factory=set)  # controllers whose token (re)appeared: see new_incarnation
    previous_holder: str = ""  # the holder whose lease ended by its death (not by release)
    vacated_s: float = 0.0  # when that lease ended
    takeover_by: str = ""  # a controller that took a dead holder's lease after the grace period

    def __post_init__(self) -> None:
        self.alarms = AlarmLatch(self.cfg.alarm_clear_s)

    @property
    def signed(self) -> bool:
        return self.verifier is not None

    def lease_valid(self, now_s: float) -> bool:
        return bool(self.lease_holder) and now_s - self.lease_renewed_s <= self.cfg.lease_s

    def release(self, controller: str) -> bool:
        """The holder hands the lease back: it is free for any controller."""
        if controller == self.lease_holder:
            self.lease_holder, self.previous_holder = "", ""
            self._end_takeover(self.lease_renewed_s)
            return True
        return False

    def expire(self, now_s: float | None = None) -> None:
        """The holder is dead (its token disappeared, or the watchdog reached its fallback): the lease now
        passes only to that holder or a designated standby until the grace period is over, counted from
        `now_s` (without it, from when the lease would have run out: never earlier than the death)."""
        if not self.lease_holder:
            return
        ran_out_s = self.lease_renewed_s + self.cfg.lease_s
        self.previous_holder = self.lease_holder
        self.vacated_s = ran_out_s if now_s is None else min(now_s, ran_out_s)
        self.lease_holder = ""
        if self.previous_holder == self.takeover_by:  # the controller that took over is gone: so is the condition
            self._end_takeover(self.vacated_s)

    def new_incarnation(self, controller: str) -> None:
        """A controller's token (re)appeared: a new incarnation may number its commands from 0 again. Its
        last sequence number is kept: the first command of it that reaches the sequence check restarts the
        numbering only if its number is below MAX_SEQ_STEP, else the old numbering goes on."""
        if controller in self.last_seq:
            self.restartable.add(controller)

    def vacancy(self, now_s: float) -> tuple[str, float] | None:
        """(dead holder, since when) while the lease is vacant after a holder's death; None while it is
        held, or free (never held, or released)."""
        if self.lease_holder:
            if self.lease_valid(now_s):
                return None
            return self.lease_holder, self.lease_renewed_s + self.cfg.lease_s  # ran out: the holder fell silent
        if self.previous_holder:
            return self.previous_holder, self.vacated_s
        return None

    def claimed_holder(self) -> str:
        """Whose identity a forger would most want: the holder, or the one whose lease is vacant."""
        return self.lease_holder or self.previous_holder

    def _refuse(self, now_s: float, reason: str, condition: str = "", priority: Priority | None = None,
                attributed: bool = False) -> Decision:
        if not condition:
            return Decision(False, reason, attributed=attributed)
        p: Priority = priority or PRIORITY[condition]
        self.alarms.occur(condition, p, reason, now_s)
        return Decision(False, reason, condition, p, attributed)

    def check_command(self, cmd: PumpCommand, *, age_s: float, now_s: float, step_ok: bool = True,
                      pending_bolus_ml: float = 0.0, token_alive: bool = True) -> Decision:
        """The whole check of one received command: its form (source, stamp unit), its signature (signed
        mode), its sender's liveliness token (`token_alive`), then lease, staleness, limits (`_check`)."""
        self.alarms.update(now_s)
        if cmd.source != cmd.controller_id:
            return self._refuse(now_s, f"source {cmd.source} is not the command's controller_id {cmd.controller_id}",
                                "command-malformed")
        if cmd.stamp_us < MIN_STAMP_US:
            return self._refuse(now_s, f"stamp_us {cmd.stamp_us} is not microseconds since the Unix epoch (before "
                                       f"2001-09-09; seconds or milliseconds?)", "command-malformed")
        if self.verifier is not None:
            why = self.verifier.verify(cmd)
            if why is not None:
                claims = cmd.controller_id == self.claimed_holder()
                return self._refuse(now_s, f"command identity refused ({cmd.controller_id}): {why}",
                                    "command-identity", "high" if claims else "medium")
        if not token_alive:
            return self._refuse(now_s, f"controller {cmd.controller_id} has no liveliness token",
                                "command-without-token")
        return self._check(controller=cmd.controller_id, seq=cmd.seq, action=cmd.action,
                           rate_ml_per_h=cmd.rate_ml_per_h, bolus_ml=cmd.bolus_ml, age_s=age_s, ttl_s=cmd.ttl_s,
                           now_s=now_s, step_ok=step_ok, pending_bolus_ml=pending_bolus_ml)

    def check(self, *, controller: str, seq: int, action: str, rate_ml_per_h: float, bolus_ml: float,
              age_s: float, ttl_s: float, now_s: float, step_ok: bool = True,
              pending_bolus_ml: float = 0.0) -> Decision:
        """The check of a command given by its fields (unsigned mode only: signed mode needs the command)."""
        self.alarms.update(now_s)
        if self.verifier is not None:
            return self._refuse(now_s, "signed mode: the command itself is needed to check its signature",
                                "command-identity")
        return self._check(controller=controller, seq=seq, action=action, rate_ml_per_h=rate_ml_per_h,
                           bolus_ml=bolus_ml, age_s=age_s, ttl_s=ttl_s, now_s=now_s, step_ok=step_ok,
                           pending_bolus_ml=pending_bolus_ml)

    def _check(self, *, controller: str, seq: int, action: str, rate_ml_per_h: float, bolus_ml: float,
               age_s: float, ttl_s: float, now_s: float, step_ok: bool, pending_bolus_ml: float) -> Decision:
        if action not in ("rate", "bolus", "stop", "release"):
            return Decision(False, f"unknown action {action!r}")
        # the lease
        takeover = False
        if self.lease_valid(now_s):
            if controller != self.lease_holder:
                return self._refuse(now_s, f"control lease held by {self.lease_holder}", "command-without-lease")
        else:
            vacant = self.vacancy(now_s)
            if vacant is not None and controller != vacant[0] and controller not in self.cfg.standby_controllers:
                dead, since_s = vacant
                if now_s < since_s + self.cfg.takeover_grace_s:
                    who = ", ".join((dead, *self.cfg.standby_controllers))
                    return self._refuse(now_s, f"control lease of {dead} vacant since t={since_s:.1f} s: only "
                                               f"{who} may take it before t={since_s + self.cfg.takeover_grace_s:.1f} s",
                                        "command-without-lease")
                takeover = action != "release"
        if action == "release" and controller != self.lease_holder:
            return self._refuse(now_s, "only the lease holder can release the lease", "command-without-lease")
        # staleness
        ttl_s = min(ttl_s, self.cfg.watchdog_s)  # a command may not outlive the watchdog
        if age_s < -1.0:
            return self._refuse(now_s, f"command stamped {-age_s:.3f} s in the future", "stale-command")
        if age_s > ttl_s or not step_ok:
            return self._refuse(now_s, f"stale command ({age_s:.3f} s old, ttl {ttl_s} s)" if step_ok
                                else "stale command (for another step)", "stale-command")
        # the drug library's fixed limits
        if action == "rate" and rate_ml_per_h > self.drug.max_rate_ml_per_h:
            return self._refuse(now_s, f"rate {rate_ml_per_h:.1f} mL/h exceeds the drug library maximum "
                                       f"{self.drug.max_rate_ml_per_h:.1f} mL/h", "rate-limit", attributed=True)
        if action == "bolus" and bolus_ml + pending_bolus_ml > self.drug.max_bolus_ml:
            return self._refuse(now_s, f"bolus {bolus_ml:.1f} mL (+{pending_bolus_ml:.1f} mL pending) exceeds the "
                                       f"drug library maximum {self.drug.max_bolus_ml:.1f} mL", "bolus-limit",
                                attributed=True)
        # sequence: strictly after the last accepted one, and not far ahead of it
        last = self.last_seq.get(controller)
        if controller in self.restartable:  # the first command since its token (re)appeared decides
            self.restartable.discard(controller)
            if seq < MAX_SEQ_STEP:
                last = None  # a new incarnation: numbered from 0 again
        if last is not None and seq <= last:
            return self._refuse(now_s, f"sequence {seq} not after {last}", "command-out-of-sequence", attributed=True)
        limit = (last if last is not None else -1) + MAX_SEQ_STEP
        if seq > limit:
            claims = controller == self.claimed_holder()
            where = f"more than {MAX_SEQ_STEP} after {last}" if last is not None else \
                f"too high for the first command of {controller} (at most {limit})"
            return self._refuse(now_s, f"sequence {seq} {where}", "command-sequence-jump",
                                "high" if claims else "medium", attributed=True)
        # the rolling hour: an in-order command of its sender, refused here, uses up its number
        conc = self.drug.concentration_mg_per_ml
        if self.dose_limited and (action == "bolus" or (action == "rate" and rate_ml_per_h > 0)):
            self.last_seq[controller] = seq
            return self._refuse(now_s, "maximum dose per hour reached: infusion stopped", "dose-limit", attributed=True)
        if action == "bolus" and self._dose_sum + (bolus_ml + pending_bolus_ml) * conc > self.drug.max_dose_mg_per_h:
            self.last_seq[controller] = seq
            return self._refuse(now_s, "bolus would exceed the maximum dose per hour", "dose-limit", attributed=True)
        # accepted
        self.last_seq[controller] = seq
        if action == "release":
            self.release(controller)
            return Decision(True, attributed=True)
        if controller != self.lease_holder or not self.lease_valid(now_s):
            self._grant(controller, now_s, takeover)
        self.lease_renewed_s = now_s
        if takeover:
            return Decision(True, "", "lease-takeover", "high", True)
        return Decision(True, attributed=True)

    def _grant(self, controller: str, now_s: float, takeover: bool) -> None:
        dead = self.previous_holder or self.lease_holder
        self.lease_holder, self.previous_holder = controller, ""
        if takeover:
            self.takeover_by = controller
            self.alarms.occur("lease-takeover", "high", f"{controller} took the control lease of {dead}, "
                              f"not as its designated standby", now_s, transient=False)
        elif controller != self.takeover_by:
            self._end_takeover(now_s)

    def _end_takeover(self, now_s: float) -> None:
        if self.takeover_by:
            self.alarms.clear("lease-takeover", now_s, f"control lease no longer held by {self.takeover_by}")
            self.takeover_by = ""

    def record_delivery(self, now_s: float, mg: float) -> bool:
        """Track the rolling one-hour dose; False when it has reached the drug library maximum."""
        self._dose_window.append((now_s, mg))
        self._dose_sum += mg
        while self._dose_window and self._dose_window[0][0] <= now_s - 3600.0:
            self._dose_sum -= self._dose_window.popleft()[1]
        # sticky until the rolling hour has room again (10 % below the limit)
        if self._dose_sum >= self.drug.max_dose_mg_per_h:
            if not self.dose_limited:
                self.alarms.occur("dose-limit", "high", "maximum dose per hour reached: infusion stopped", now_s,
                                  transient=False)
            self.dose_limited = True
        elif self._dose_sum < 0.9 * self.drug.max_dose_mg_per_h:
            if self.dose_limited:
                self.alarms.clear("dose-limit", now_s, "the rolling hour has room again")
            self.dose_limited = False
        return not self.dose_limited

    @property
    def dose_last_hour_mg(self) -> float:
        return self._dose_sum


@dataclass
class Watchdog:
    """Supervision of the lease holder: running -> safe-hold (last rate) -> fallback.

    Raises "controller-silent" (high) on entering safe-hold and clears it only when supervision is
    restored (the holder's commands are accepted again); give it the gate's `alarms` to share one latch."""

    cfg: SafetyConfig
    state: str = "running"
    since_s: float = 0.0
    silent_holder: str = ""  # the holder whose silence raised controller-silent
    alarms: AlarmLatch = field(kw_only=True)  # the gate's latch (built from the same SafetyConfig)

    def update(self, now_s: float, last_valid_s: float, holder_present: bool, supervised: bool,
               holder: str = "") -> str:
        """supervised: a controller has held the lease; returns the new state."""
        self.alarms.update(now_s)
        if not supervised:
            self._running(now_s, "no controller supervises the pump")
            return self.state
        silent = (now_s - last_valid_s > self.cfg.watchdog_s) or not holder_present
        if not silent:
            self._running(now_s, self._back(holder))
        elif self.state == "running":
            self.state, self.since_s, self.silent_holder = "safe-hold", now_s, holder
            self.alarms.occur("controller-silent", "high", f"lease holder {holder or '?'} silent: holding the last "
                              f"rate for at most {self.cfg.hold_s:g} s", now_s, transient=False)
        elif self.state == "safe-hold" and now_s - self.since_s >= self.cfg.hold_s:
            self.state = "fallback"
        return self.state

    def restore(self, now_s: float, holder: str = "") -> None:
        """A command of the lease holder `holder` was accepted: supervision is restored."""
        self._running(now_s, self._back(holder))

    def _back(self, holder: str) -> str:
        """Why supervision is restored: the silent holder back, or another controller that took over."""
        if holder and self.silent_holder and holder != self.silent_holder:
            return f"controller {holder} took over from {self.silent_holder}: supervision restored"
        return f"lease holder {holder or self.silent_holder or '?'} back: supervision restored"

    def _running(self, now_s: float, why: str) -> None:
        self.state = "running"
        self.alarms.clear("controller-silent", now_s, why)
