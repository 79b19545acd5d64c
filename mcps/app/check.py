"""`mcps check device` and `mcps check pump`: the conformance kit a device's maker runs against a live room.

`check device --room R --kind K --id X` watches one device as the controller would meet it: its liveliness
token, its DeviceInfo (decoded with the project's decoder; identity, schema versions and the controller's
compatibility rules of `controller.discovery`), then a sample of the messages it publishes, each decoded
with `mcps.core.messages.decode` and held to the protocol's rules: the sender's own id as `source`; `seq`
per key increasing by exactly 1 (from 0 when the kit saw the first one), never repeated; `stamp_us` in
microseconds since the Unix epoch and near the kit's own clock; `t_s` and `step` never going back, `step`
as PROTOCOL.md's section 4 says each kind fills it in on its clock (`step_rule`).

`check pump --room R --id P` acts as a controller (liveliness tokens of its own ids) and drives a pump
through the command gate's cases, one command each, reading the PumpAnswer to each: a valid rate command
accepted; another controller refused while the kit holds the lease; a repeated, an older and a too-far
sequence number refused; stale (wall clock: old and future stamps; lockstep: a later and a delivered step)
and millisecond stamps refused, and in lockstep the command that delivered the last step re-sent and
answered again; a rate and a bolus above the DeviceInfo's limits refused (the gate never clips);
undecodable commands answered with the decoder's reason; a `source` that is not the `controller_id`
refused; a controller without a token refused; finally a `stop` and a `release`, leaving the pump stopped
and free. A lockstep pump's current step is the length of its delivery history (its history queryable).
It drives only a pump no controller holds (wall clock: read from its status; lockstep: the first command
is refused for the lease and the kit stops there). A signed pump (`mcps pump --keys`) takes up to three
`--signing-key` files, and the kit checks that an unsigned command and one changed after signing are refused.

Both print a table, one row per check with its reason, and exit 1 when any check fails (2 on a usage or
configuration error, as every command).
"""
from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Optional

import typer
import zenoh

from mcps.app.cli_options import RoomOpt, fail, zenoh_options
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import (
    MESSAGE_TYPES,
    DeliveryHistory,
    DeviceInfo,
    Message,
    MessageError,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    decode,
    encode,
    now_us,
    schema_versions,
)
from mcps.core.net import DEFAULT_DT_S, ZenohOptions, open_session, token_seen
from mcps.core.signing import SigningKey

if TYPE_CHECKING:  # the controller package (and its compiled maths) is imported when a check runs, not by every
    # `mcps` command that registers this one
    from controller.discovery import LoopNeeds

Status = Literal["pass", "fail", "warn"]

# What each kind of device publishes on its own key space (the kit samples these; a `fault` and the pump's
# `command` are others' inputs to it), and the signal the sample size counts.
PUBLISHES: dict[str, tuple[str, ...]] = {
    "patient": ("state", "alarm"),
    "monitor": ("bis", "alarm"),
    "pump": ("status", "answer", "alarm"),
    "controller": ("state", "alarm", "config"),
    "recorder": ("event", "alarm"),
}
PRIMARY = {"patient": "state", "monitor": "bis", "pump": "status", "controller": "state", "recorder": "event"}
DATA_SIGNALS = {"state", "bis", "status", "answer"}  # messages with the t_s/step rules (alarms may re-publish
# an acknowledgement at t_s 0; DeviceInfo has no case time)
STAMP_EPOCH_MIN_US = 10**15  # 2001-09-09 in us since the epoch: an earlier stamp is in another unit
_TYPES: dict[str, type[Message]] = {t.__name__: t for t in MESSAGE_TYPES}


class UnknownPumpStep(McpsError, RuntimeError):
    """A lockstep pump whose current step the kit cannot tell (no valid reply from its history queryable)."""

    def __init__(self, key: str) -> None:
        self.key = key
        super().__init__(f"no valid delivery history on {key}: the kit cannot tell the lockstep pump's step")


# -- the table ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Row:
    check: str
    status: Status
    reason: str = ""


@dataclass
class Table:
    """The kit's result: one row per check, in the order run."""

    title: str
    rows: list[Row] = field(default_factory=list)

    def add(self, check: str, ok: bool, reason: str = "", *, warn_only: bool = False) -> bool:
        self.rows.append(Row(check, "pass" if ok else ("warn" if warn_only else "fail"), reason))
        return ok

    def extend(self, rows: Iterable[Row]) -> None:
        self.rows.extend(rows)

    @property
    def failed(self) -> list[Row]:
        return [r for r in self.rows if r.status == "fail"]

    def render(self) -> str:
        w = max([len(r.check) for r in self.rows] + [5])
        lines = [self.title, f"{'check':<{w}}  result  reason", f"{'-' * w}  ------  ------"]
        lines += [f"{r.check:<{w}}  {r.status.upper():<6}  {r.reason}".rstrip() for r in self.rows]
        n, warned = len(self.failed), sum(r.status == "warn" for r in self.rows)
        advice = f" ({warned} warning{'s' if warned > 1 else ''})" if warned else ""
        lines.append(f"{len(self.rows)} checks, {n} failed{advice}" if n else
                     f"{len(self.rows)} checks{advice}, all passed")
        return "\n".join(lines)


# -- pure checks --------------------------------------------------------------------------------
def stamp_unit(stamp_us: int) -> str:
    """What unit a stamp that is not us since the epoch is probably in."""
    for unit, scale in (("seconds", 10**6), ("milliseconds", 10**3)):
        if abs(stamp_us * scale - now_us()) < 10**6 * 86400 * 365 * 30:
            return unit
    return "an unknown unit"


def check_stamp(stamp_us: int, received_us: int, tolerance_s: float) -> str:
    """'' when `stamp_us` is us since the Unix epoch within `tolerance_s` of when it arrived, else why not."""
    if stamp_us < STAMP_EPOCH_MIN_US:
        return f"stamp_us {stamp_us} is not microseconds since the Unix epoch (before 2001-09-09: {stamp_unit(stamp_us)}?)"
    off_s = (stamp_us - received_us) / 1e6
    if abs(off_s) > tolerance_s:
        return f"stamp_us {stamp_us} is {off_s:+.3f} s from the kit's clock at arrival (tolerance {tolerance_s:g} s)"
    return ""


def step_rule(kind: str, clock: str, step: int) -> str:
    """'' when a data message's `step` is what PROTOCOL.md (section 4, "Time") says a `kind` puts there on
    `clock`, else why not: in both clocks the patient numbers its periods from 0, the monitor copies its
    patient's step, the pump numbers its delivery periods from 0 (its answers carry the command's step,
    judged by the caller), and a controller copies its BIS sample's step (-1 when it steps without one)."""
    if step >= 0 or kind == "controller" and clock == "wall":
        return ""
    if clock == "sim":
        return "a sim-clock message carries the case's step (from 0)"
    if kind == "pump":
        return "a pump's statuses carry the step of the delivery period they report (from 0)"
    return (f"a wall-clock {kind}'s messages carry the case's step (the patient's period count, from 0"
            f"{'; the monitor copies it' if kind == 'monitor' else ''})")


def check_info(info: DeviceInfo, room: str, kind: str, dev: str, needs: LoopNeeds) -> list[Row]:
    """The DeviceInfo rules a controller applies before it binds a device (identity, schema versions,
    `controller.discovery.check_compatible`)."""
    from controller.discovery import SPEAKS, Incompatible, check_compatible
    t = Table("")
    who = []
    for name, got, want in (("kind", info.kind, kind), ("source", info.source, dev), ("room", info.room, room)):
        if got != want:
            who.append(f"{name} {got!r} on the key of {kind} {dev} in room {room}")
    t.add("info identity", not who, "; ".join(who) or f"{info.kind} {info.source} in room {info.room}")
    ours = schema_versions()
    problems = []
    if not info.schema_versions:
        problems.append("schema_versions is empty: name every message type it speaks with its version")
    differ = [f"{n} v{v} (the kit speaks v{ours[n]})" for n, v in sorted(info.schema_versions.items())
              if n in ours and ours[n] != v]
    if differ:
        problems.append("other versions: " + ", ".join(differ))
    # what it must list: the controller's rule for the kinds it binds (below); for the others, its main signal's type
    own = keys.message_type_name(f"{keys.PREFIX}/{room}/{kind}/{dev}/{PRIMARY.get(kind, '')}")
    missing = [own] if kind not in SPEAKS and own is not None and own not in info.schema_versions else []
    if info.schema_versions and missing:
        problems.append(f"does not list what it publishes: {', '.join(missing)}")
    t.add("info schema versions", not problems, "; ".join(problems) or
          ", ".join(f"{n}/{v}" for n, v in sorted(info.schema_versions.items())))
    unknown = sorted(set(info.schema_versions) - set(ours))
    if unknown:  # a newer peer's types: a controller compares only the ones it knows (PROTOCOL.md, "Schema versions")
        t.add("info message types known", False, f"{', '.join(unknown)} unknown to the kit (it knows "
              f"{', '.join(sorted(ours))}): ignored by a controller", warn_only=True)
    try:
        check_compatible(info, needs)
        t.add("controller compatibility", True, f"clock {info.clock}, sample time {info.dt_s:g} s" +
              (f", {info.drug} {info.concentration_mg_per_ml:g} mg/mL, max {info.max_rate_ml_per_h:g} mL/h"
               if info.kind == "pump" else ""))
    except Incompatible as e:
        t.add("controller compatibility", False, e.reason)
    if kind == "monitor":
        patient = info.detail.get("patient", "")
        t.add("monitor announces its patient", bool(patient), f"detail patient={patient}" if patient else
              "no detail 'patient': a controller binds it only when told --monitor", warn_only=True)
    return t.rows


@dataclass(frozen=True)
class Sample:
    """One message as it arrived: its key, bytes and the kit's wall clock at arrival (ns)."""

    key: str
    payload: bytes
    received_us: int


def _first(problems: list[str]) -> str:
    return problems[0] + (f" (and {len(problems) - 1} more)" if len(problems) > 1 else "")


def check_messages(samples: list[Sample], dev: str, clock: str, tolerance_s: float) -> list[Row]:
    """The per-message rules over a sample of a device's messages, in arrival order."""
    t = Table("")
    decoded: list[tuple[Sample, Message]] = []
    bad: list[str] = []
    for s in samples:
        name = keys.message_type_name(s.key)
        if name is None:
            bad.append(f"{s.key}: no message type travels on this key")
            continue
        try:
            decoded.append((s, decode(s.payload, _TYPES[name], s.key)))
        except MessageError as e:
            bad.append(str(e))
    t.add("messages decode", not bad, _first(bad) if bad else f"{len(decoded)} of {len(samples)} decoded")
    foreign = [f"{m.source!r} on {s.key}" for s, m in decoded if m.source != dev]
    t.add("source is the device id", not foreign, _first(foreign) if foreign else f"every message from {dev}")
    seq_problems: list[str] = []
    last: dict[str, int] = {}
    starts: list[str] = []
    for s, m in decoded:
        prev = last.get(s.key)
        if prev is None:
            starts.append(f"{keys.parse(s.key)[3]} from {m.seq}")
        elif m.seq == prev:
            seq_problems.append(f"seq {m.seq} repeated on {s.key}")
        elif m.seq < prev:
            seq_problems.append(f"seq went back from {prev} to {m.seq} on {s.key}")
        elif m.seq != prev + 1:
            seq_problems.append(f"seq jumped from {prev} to {m.seq} on {s.key} (+1 per message)")
        last[s.key] = m.seq if prev is None else max(prev, m.seq)
    t.add("sequence", not seq_problems, _first(seq_problems) if seq_problems else
          "+1 per message per key (" + ", ".join(starts) + ")")
    stamps = [f"{why} on {s.key}" for s, m in decoded if (why := check_stamp(m.stamp_us, s.received_us, tolerance_s))]
    t.add("stamp", not stamps, _first(stamps) if stamps else "us since the Unix epoch, near the kit's clock")
    times: list[str] = []
    last_t: dict[str, tuple[float, int]] = {}
    for s, m in decoded:
        t_raw = getattr(m, "t_s", None)
        if keys.parse(s.key)[3] not in DATA_SIGNALS or t_raw is None:
            continue
        t_s, step = float(t_raw), int(getattr(m, "step", -1))
        # a pump's answer carries the command's step (-1: a command it could not decode, or, on the wall
        # clock, a controller's decision about no BIS sample)
        answer = isinstance(m, PumpAnswer)
        undecodable = isinstance(m, PumpAnswer) and m.reason.startswith("undecodable command")
        ok = answer and (step >= 0 or undecodable or clock == "wall")
        why = "" if ok else step_rule(keys.parse(s.key)[1], clock, step)
        if why:
            times.append(f"step {step} on {s.key}: {why}")
        prev_t = last_t.get(s.key)
        if prev_t is not None:
            if t_s < prev_t[0]:
                times.append(f"t_s went back from {prev_t[0]:g} to {t_s:g} on {s.key}")
            if step >= 0 and step < prev_t[1] and not answer:
                times.append(f"step went back from {prev_t[1]} to {step} on {s.key}")
        last_t[s.key] = (t_s, max(step, prev_t[1]) if prev_t is not None else step)
    t.add("t_s and step", not times, _first(times) if times else
          "t_s and step never back, steps as section 4 of PROTOCOL.md says")
    return t.rows


# -- the network side ---------------------------------------------------------------------------
class Collector:
    """Every sample on a key expression, as it arrives (bytes kept: the kit decodes them itself)."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.items: list[Sample] = []
        self._cv = threading.Condition()
        self._sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        s = Sample(str(sample.key_expr), sample.payload.to_bytes(), now_us())
        with self._cv:
            self.items.append(s)
            self._cv.notify_all()

    def wait(self, pred: Callable[[Sample], bool], timeout_s: float, count: int = 1, since: int = 0) -> list[Sample]:
        """Samples from index `since` matching `pred` once `count` have come or the time is up."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while True:
                hits = [s for s in self.items[since:] if pred(s)]
                left = deadline - time.monotonic()
                if len(hits) >= count or left <= 0:
                    return hits
                self._cv.wait(left)

    def __len__(self) -> int:
        with self._cv:
            return len(self.items)

    def snapshot(self) -> list[Sample]:
        with self._cv:
            return list(self.items)

    def close(self) -> None:
        self._sub.undeclare()


def _token_row(table: Table, session: zenoh.Session, token: str, timeout_s: float) -> bool:
    seen = token_seen(session, token, time.monotonic() + timeout_s)
    return table.add("liveliness token", seen, token if seen else f"no token on {token} within {timeout_s:g} s")


def fetch_info(session: zenoh.Session, table: Table, room: str, kind: str, dev: str,
               timeout_s: float, stamp_tolerance_s: float = 5.0) -> DeviceInfo | None:
    """Query the device's info queryable: rows for the reply and its decoding; the info, or None."""
    key = keys.info(room, kind, dev)
    payload: bytes | None = None
    received_us = 0
    for r in session.get(key, timeout=timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
        if r.ok is not None and payload is None:
            payload, received_us = r.ok.payload.to_bytes(), now_us()
    if not table.add("info queryable", payload is not None, f"reply on {key}" if payload is not None else
                     f"no reply on {key} within {timeout_s:g} s"):
        return None
    assert payload is not None
    try:
        info = decode(payload, DeviceInfo, key)
    except MessageError as e:
        table.add("info decodes", False, e.reason)
        return None
    assert isinstance(info, DeviceInfo)
    table.add("info decodes", True, str(json.loads(payload).get("schema", "")))
    why = check_stamp(info.stamp_us, received_us, stamp_tolerance_s)
    table.add("info stamp", not why, why or "us since the Unix epoch, near the kit's clock")
    return info


@dataclass(frozen=True, kw_only=True)
class DeviceCheck:
    room: str
    kind: str
    dev: str
    clock: str | None = None  # the clock the controller would run (None: the device's own)
    dt_s: float = DEFAULT_DT_S
    samples: int = 5
    timeout_s: float = 20.0
    stamp_tolerance_s: float = 2.0


def check_device(cfg: DeviceCheck, net: ZenohOptions) -> Table:
    table = Table(f"mcps check device: {cfg.kind} {cfg.dev} in room {cfg.room}")
    session = open_session(net)
    try:
        token = keys.alive(cfg.room, cfg.kind, cfg.dev)  # checks room, kind and id
        inbox = Collector(session, f"{keys.PREFIX}/{cfg.room}/{cfg.kind}/{cfg.dev}/*")  # before the token: all of it
        if not _token_row(table, session, token, cfg.timeout_s):
            return table
        info = fetch_info(session, table, cfg.room, cfg.kind, cfg.dev, min(cfg.timeout_s, 5.0),
                          max(cfg.stamp_tolerance_s, 5.0))
        clock = info.clock if info is not None else (cfg.clock or "wall")  # the clock its messages follow
        if info is not None:
            from controller.discovery import LoopNeeds
            needs = LoopNeeds(clock=cfg.clock or info.clock, dt_s=cfg.dt_s)
            table.extend(check_info(info, cfg.room, cfg.kind, cfg.dev, needs))
        primary = PRIMARY.get(cfg.kind, "state")
        signals = PUBLISHES.get(cfg.kind, ())
        got = inbox.wait(lambda s: s.key.rsplit("/", 1)[1] == primary, cfg.timeout_s, cfg.samples)
        table.add("sample", len(got) >= cfg.samples, f"{len(got)} {primary} messages"
                  + ("" if len(got) >= cfg.samples else f" within {cfg.timeout_s:g} s, {cfg.samples} wanted"))
        inbox.close()
        mine = [s for s in inbox.snapshot() if s.key.rsplit("/", 1)[1] in signals]
        if mine:
            table.extend(check_messages(mine, cfg.dev, clock, cfg.stamp_tolerance_s))
        return table
    finally:
        session.close()


# -- check pump ---------------------------------------------------------------------------------
@dataclass(frozen=True, kw_only=True)
class PumpCheck:
    """What `check pump` drives and as whom. `signing_keys`: `<id>.key` files for a signed pump (`mcps pump
    --keys`): the kit commands as the first key's id, then as the second's (another controller) and the
    third's (one without a token); an id without a key is unsigned (that case is then not checked)."""

    room: str
    pump: str
    kit_id: str = "conformance-kit"
    timeout_s: float = 20.0
    answer_timeout_s: float = 5.0
    signing_keys: tuple[str, ...] = ()

    def controllers(self) -> tuple[tuple[str, str, str], dict[str, SigningKey]]:
        """The kit's three controller ids (itself, another, one without a token) and the signers it has."""
        signers = [SigningKey.load(p) for p in self.signing_keys[:3]]
        base = signers[0].key_id if signers else self.kit_id
        ids = [k.key_id for k in signers] + [base, f"{base}-other", f"{base}-tokenless"][len(signers):]
        for who in ids:
            keys.alive(self.room, "controller", who)  # valid ids
        return (ids[0], ids[1], ids[2]), {k.key_id: k for k in signers}


class PumpDriver:
    """The kit as a controller of one pump: its commands and the answers to them."""

    def __init__(self, session: zenoh.Session, cfg: PumpCheck, clock: str = "wall", dt_s: float = DEFAULT_DT_S,
                 signers: dict[str, SigningKey] | None = None) -> None:
        self.session, self.cfg, self.clock, self.dt_s = session, cfg, clock, dt_s
        self.signers = signers or {}
        self.key = keys.pump_command(cfg.room, cfg.pump)
        self.answers = Collector(session, keys.pump_answer(cfg.room, cfg.pump))
        self.status = Collector(session, keys.pump_status(cfg.room, cfg.pump))
        self.seq: dict[str, int] = {}

    def next_seq(self, controller: str) -> int:
        n = self.seq.get(controller, 0)
        self.seq[controller] = n + 1
        return n

    def step(self) -> int:
        """The pump's current step: wall clock -1; sim clock the length of its delivery history (the steps it has
        delivered), asked of its history queryable."""
        if self.clock != "sim":
            return -1
        key = keys.pump_history(self.cfg.room, self.cfg.pump)
        for r in self.session.get(key, timeout=self.cfg.answer_timeout_s, consolidation=zenoh.ConsolidationMode.NONE):
            if r.ok is not None:
                try:
                    h = decode(r.ok.payload.to_bytes(), DeliveryHistory, key)
                except MessageError:
                    continue
                if isinstance(h, DeliveryHistory) and h.total_steps >= 0:
                    return h.total_steps
        raise UnknownPumpStep(key)

    def command(self, controller: str, action: str = "rate", *, seq: int | None = None, **over: Any) -> dict:
        """A command's fields as JSON would carry them (a fresh valid command for the pump's current step unless
        `over` says otherwise)."""
        step = over.pop("step", None)
        step = self.step() if step is None else step
        fields: dict[str, Any] = dict(schema="mcps.PumpCommand/2", source=controller,
                                      seq=self.next_seq(controller) if seq is None else seq,
                                      stamp_us=now_us(), controller_id=controller,
                                      t_s=max(step, 0) * self.dt_s, step=step, action=action)
        fields.update(over)
        return fields

    def payload(self, fields: dict, sign: bool = True, tamper: dict | None = None) -> bytes:
        """The command as JSON: signed by its controller's key when the kit has it and the command decodes
        (`tamper`: fields changed after signing)."""
        signer = self.signers.get(fields["controller_id"]) if sign else None
        if signer is None:
            return json.dumps(fields | (tamper or {})).encode()
        try:
            cmd = decode(json.dumps(fields).encode(), PumpCommand, self.key)
        except MessageError:
            return json.dumps(fields | (tamper or {})).encode()  # nothing to sign: the pump cannot decode it either
        assert isinstance(cmd, PumpCommand)
        signed = json.loads(encode(signer.sign(cmd)))
        return json.dumps(signed | (tamper or {})).encode()

    def send(self, fields: dict, sign: bool = True, tamper: dict | None = None) -> PumpAnswer | str:
        """Put a command (as JSON, whatever its fields); the decoded answer naming it, or why there is none."""
        n = len(self.answers)
        self.session.put(self.key, self.payload(fields, sign, tamper))
        cid, seq = fields["controller_id"], fields["seq"]

        def names_it(s: Sample) -> bool:
            try:
                d = json.loads(s.payload)
            except ValueError:
                return False
            return isinstance(d, dict) and d.get("command_source") == cid and d.get("command_seq") == seq
        got = self.answers.wait(names_it, self.cfg.answer_timeout_s, since=n)
        if not got:
            return f"no PumpAnswer to command {seq} of {cid} within {self.cfg.answer_timeout_s:g} s (a silent refusal)"
        try:
            a = decode(got[0].payload, PumpAnswer, got[0].key)
        except MessageError as e:
            return f"its answer does not decode: {e.reason}"
        assert isinstance(a, PumpAnswer)
        return a

    def close(self) -> None:
        self.answers.close()
        self.status.close()


def _verdict(answer: PumpAnswer | str, accepted: bool, reason_has: str = "",
             applied: float | None = None) -> tuple[bool, str]:
    if isinstance(answer, str):
        return False, answer
    said = f"{'accepted' if answer.accepted else 'refused'}: {answer.reason}" if answer.reason else \
        ("accepted" if answer.accepted else "refused without a reason")
    said += f" (applied {answer.applied_rate_ml_per_h:g} mL/h)"
    if answer.accepted != accepted:
        return False, f"{said}; expected {'acceptance' if accepted else 'a refusal'}"
    if reason_has and reason_has not in answer.reason:
        return False, f"{said}; expected a reason with {reason_has!r}"
    if not accepted and not answer.reason:
        return False, f"{said}; a refusal names its reason"
    if applied is not None and abs(answer.applied_rate_ml_per_h - applied) > 1e-9:
        return False, f"{said}; expected the applied rate {applied:g} mL/h"
    return True, said


def check_pump(cfg: PumpCheck, net: ZenohOptions) -> Table:
    (a, b, c), signers = cfg.controllers()
    table = Table(f"mcps check pump: pump {cfg.pump} in room {cfg.room}, as controller {a}"
                  + (" (signed)" if signers else ""))
    session = open_session(net)
    tokens: list[Any] = []
    driver: PumpDriver | None = None
    try:
        token = keys.alive(cfg.room, "pump", cfg.pump)
        if not _token_row(table, session, token, cfg.timeout_s):
            return table
        info = fetch_info(session, table, cfg.room, "pump", cfg.pump, 5.0)
        if info is None:
            return table
        from controller.discovery import LoopNeeds
        table.extend(check_info(info, cfg.room, "pump", cfg.pump, LoopNeeds(clock=info.clock, dt_s=info.dt_s,
                                                                           drug=info.drug)))
        driver = PumpDriver(session, cfg, info.clock, info.dt_s, signers)
        if info.clock == "wall":
            got = driver.status.wait(lambda s: True, cfg.timeout_s)
            holder = _lease_holder(got[0]) if got else None
            if not table.add("pump free", holder in ("", a), f"no valid status within {cfg.timeout_s:g} s"
                             if holder is None else f"lease held by {holder}: the kit drives only a pump no "
                             "controller holds" if holder else "no lease holder"):
                return table
        # sim clock: a status only per delivered step; a held lease refuses the kit's first command instead
        for who in (a, b):
            tokens.append(session.liveliness().declare_token(keys.alive(cfg.room, "controller", who)))
        _drive(driver, table, info, a, b, c)
        return table
    finally:
        if driver is not None:
            driver.close()
        for t in tokens:
            t.undeclare()
        session.close()


def _drive(d: PumpDriver, table: Table, info: DeviceInfo, a: str, b: str, c: str) -> None:
    """The gate's cases in order; every one a row."""
    rate = min(1.0, info.max_rate_ml_per_h)
    # the pump may see a command before the kit's token: retry a token refusal for a while
    deadline = time.monotonic() + 5.0
    while True:
        first = d.send(d.command(a, rate_ml_per_h=rate))
        if isinstance(first, PumpAnswer) and not first.accepted and "liveliness token" in first.reason \
                and time.monotonic() < deadline:
            time.sleep(0.1)
            continue
        break
    ok, why = _verdict(first, True, applied=rate)
    if isinstance(first, PumpAnswer) and "identity" in first.reason:
        why += (f" (the pump does not trust {a}'s key)" if d.signers else
                " (a signed pump, started with --keys: give the kit --signing-key)")
    if not table.add("valid rate command accepted", ok, why):
        return
    last_ok = d.seq[a] - 1
    if d.signers:  # a signed pump: the signature first
        table.add("identity: an unsigned command refused", *_verdict(
            d.send(d.command(a, rate_ml_per_h=rate), sign=False), False, "command identity refused", applied=rate))
        table.add("identity: a command changed after signing refused", *_verdict(
            d.send(d.command(a, rate_ml_per_h=rate), tamper={"rate_ml_per_h": 2 * rate}), False,
            "command identity refused", applied=rate))

    def renew() -> None:  # keep the lease fresh before a case that needs it held
        nonlocal last_ok
        ans = d.send(d.command(a, rate_ml_per_h=rate))
        if isinstance(ans, PumpAnswer) and ans.accepted:
            last_ok = d.seq[a] - 1

    renew()
    if d.signers and b not in d.signers:
        table.add("lease: another controller refused", False, "not checked: a signed pump refuses an unsigned command "
                  "before its lease (give a second --signing-key)", warn_only=True)
    else:
        table.add("lease: another controller refused", *_verdict(d.send(d.command(b, rate_ml_per_h=rate)), False,
                                                                 "lease", applied=rate))
    renew()
    table.add("sequence: repeated refused", *_verdict(d.send(d.command(a, seq=last_ok, rate_ml_per_h=rate)), False,
                                                      "sequence", applied=rate))
    table.add("sequence: older refused", *_verdict(d.send(d.command(a, seq=max(last_ok - 1, 0), rate_ml_per_h=rate)),
                                                   False, "sequence", applied=rate))
    table.add("sequence: jump refused", *_verdict(d.send(d.command(a, seq=last_ok + 5000, rate_ml_per_h=rate)),
                                                  False, "sequence", applied=rate))
    renew()
    now = now_us()
    if d.clock == "wall":
        table.add("staleness: old stamp refused", *_verdict(d.send(d.command(a, stamp_us=now - 60 * 10**6,
                                                                             rate_ml_per_h=rate)), False, "stale",
                                                            applied=rate))
        table.add("staleness: future stamp refused", *_verdict(d.send(d.command(a, stamp_us=now + 60 * 10**6,
                                                                                rate_ml_per_h=rate)), False,
                                                               "future", applied=rate))
    else:  # lockstep: a command is current only for the pump's step
        k = d.step()
        table.add("staleness: a later step refused", *_verdict(d.send(d.command(a, step=k + 5, rate_ml_per_h=rate)),
                                                               False, "stale command", applied=rate))
        table.add("staleness: a delivered step refused", *_verdict(
            d.send(d.command(a, step=k - 1, rate_ml_per_h=rate)), False, "already delivered", applied=rate))
        resend = d.command(a, rate_ml_per_h=rate)
        d.send(resend)
        again = d.send(resend)  # the command that delivered the step just finished, sent again
        table.add("re-sent command answered again", *_verdict(again, True, applied=rate))
    table.add("staleness: millisecond stamp refused", *_verdict(
        d.send(d.command(a, stamp_us=now // 10**3, rate_ml_per_h=rate)), False, "not microseconds", applied=rate))
    renew()
    over = info.max_rate_ml_per_h + 100.0
    table.add("limits: rate above the maximum refused", *_verdict(d.send(d.command(a, rate_ml_per_h=over)), False,
                                                                  "exceeds", applied=rate))
    table.add("limits: bolus above the maximum refused", *_verdict(
        d.send(d.command(a, "bolus", bolus_ml=info.max_bolus_ml + 1.0)), False, "exceeds", applied=rate))
    renew()
    for case, over_fields in (("negative rate", {"rate_ml_per_h": -5.0}),
                              ("stamp as a float", {"stamp_us": float(now_us())}),
                              ("unknown field", {"dose_mg": 1.0}),
                              ("unknown schema version", {"schema": "mcps.PumpCommand/99"})):
        fields = d.command(a, **({"rate_ml_per_h": rate} | over_fields))
        table.add(f"decode error answered: {case}", *_verdict(d.send(fields), False, "undecodable command",
                                                              applied=rate))
    renew()
    table.add("source must be the controller_id", *_verdict(
        d.send(d.command(a, source=b, rate_ml_per_h=rate)), False, "is not the command's controller_id",
        applied=rate))
    stop = d.send(d.command(a, "stop"))
    table.add("stop accepted", *_verdict(stop, True, applied=0.0))
    released_at = len(d.status)  # sim clock: the release delivers a step, whose status shows the pump free
    release = d.send(d.command(a, "release"))
    table.add("release accepted", *_verdict(release, True, applied=0.0))
    # with the lease free, a controller without a token asks for nothing but a stop: refused for its token
    if d.signers and c not in d.signers:
        table.add("controller without a token refused", False, "not checked: a signed pump refuses an unsigned "
                  "command before it looks for the token (give a third --signing-key)", warn_only=True)
    else:
        tokenless = d.send(d.command(c, "stop"))
        table.add("controller without a token refused", *_verdict(tokenless, False, "liveliness token", applied=0.0))
        if isinstance(tokenless, PumpAnswer) and tokenless.accepted:
            d.send(d.command(c, "release"))  # it took the lease: hand it back
    left = d.status.wait(_stopped_and_free, 10.0, since=released_at)
    table.add("left stopped and free", bool(left), "status: rate 0 mL/h, no lease holder" if left else
              "no status with rate 0 and no lease holder within 10 s")
    answers = d.answers.snapshot()
    table.extend(Row(f"answers: {r.check}", r.status, r.reason)
                 for r in check_messages(answers, d.cfg.pump, d.clock, 2.0))


def _lease_holder(s: Sample) -> str | None:
    """The lease holder a status names (None: not a valid status)."""
    try:
        st = decode(s.payload, PumpStatus, s.key)
    except MessageError:
        return None
    return st.lease_holder if isinstance(st, PumpStatus) else None


def _stopped_and_free(s: Sample) -> bool:
    try:
        st = decode(s.payload, PumpStatus, s.key)
    except MessageError:
        return False
    return isinstance(st, PumpStatus) and st.rate_ml_per_h == 0.0 and st.lease_holder == ""


# -- the command line ---------------------------------------------------------------------------
app = typer.Typer(no_args_is_help=True, add_completion=False,
                  help="The conformance kit: hold a live device or pump to the protocol's rules.")


def _finish(table: Table) -> None:
    typer.echo(table.render())
    if table.failed:
        raise typer.Exit(1)


@app.command("device")
@zenoh_options
def device(
    room: str = RoomOpt,
    kind: str = typer.Option(..., "--kind", help=f"The device's kind: {', '.join(PRIMARY)}."),
    dev_id: str = typer.Option(..., "--id", help="The device's id."),
    samples: int = typer.Option(DeviceCheck.samples, "--samples", help="Messages of its main signal to check."),
    timeout_s: float = typer.Option(DeviceCheck.timeout_s, "--timeout-s", help="Wall seconds to wait for the token "
                                    "and for the sample."),
    clock: str = typer.Option("", "--clock", help="The controller's clock to check compatibility against (default: "
                              "the device's own)."),
    dt: float = typer.Option(DEFAULT_DT_S, "--dt", help="The controller's sample period in seconds."),
    stamp_tolerance_s: float = typer.Option(DeviceCheck.stamp_tolerance_s, "--stamp-tolerance-s",
                                            help="How far a stamp may be from the kit's clock."),
    *, net: ZenohOptions,
) -> None:
    """Check one device: token, DeviceInfo and the controller's rules, then a sample of its messages."""
    if kind not in PRIMARY:
        fail(f"--kind must be one of {', '.join(PRIMARY)}, got {kind!r}")
    if samples < 1 or not timeout_s > 0:
        fail("--samples must be at least 1 and --timeout-s positive")
    if clock not in ("", "wall", "sim"):
        fail(f"--clock must be wall or sim, got {clock!r}")
    _finish(check_device(DeviceCheck(room=room, kind=kind, dev=dev_id, clock=clock or None, dt_s=dt, samples=samples,
                                     timeout_s=timeout_s, stamp_tolerance_s=stamp_tolerance_s), net))


@app.command("pump")
@zenoh_options
def pump(
    room: str = RoomOpt,
    pump_id: str = typer.Option(..., "--id", help="The pump's id."),
    kit_id: str = typer.Option(PumpCheck.kit_id, "--as", help="The controller id the kit commands as (it also "
                               "uses <id>-other and <id>-tokenless)."),
    timeout_s: float = typer.Option(PumpCheck.timeout_s, "--timeout-s", help="Wall seconds to wait for the pump."),
    signing_key: Optional[list[str]] = typer.Option(
        None, "--signing-key", help="A signed pump (mcps pump --keys): <id>.key files whose <id>.pub it trusts; the kit "
        "commands as the first (instead of --as), the second is the other controller, the third the one without a "
        "token (repeatable, up to 3).", show_default="none: an unsigned pump"),
    *, net: ZenohOptions,
) -> None:
    """Drive a pump no controller holds (wall clock or lockstep) through the command gate's cases and check every
    answer."""
    if not timeout_s > 0:
        fail("--timeout-s must be positive")
    if len(signing_key or ()) > 3:
        fail("--signing-key: at most 3 (the kit, another controller, one without a token)")
    _finish(check_pump(PumpCheck(room=room, pump=pump_id, kit_id=kit_id, timeout_s=timeout_s,
                                 signing_keys=tuple(signing_key or ())), net))
