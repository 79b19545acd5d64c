"""Typed messages of the device network; `schemas/*.json` are generated from these (`mcps schemas`).

Every message carries its schema name and version in the `schema` tag, the sender's id, its own
sequence number (per publisher, from 0, for gap detection) and the sender's wall-clock time in integer
microseconds since the Unix epoch (`now_us()`: below 2^53, so every JSON parser reads it exactly).
Units are in the field names. Decoding validates types, ranges and unknown fields; a message that
fails is refused with `MessageError` and never acted on.
"""
from __future__ import annotations

import json
import re
import time
from typing import Annotated, Any, Final, Literal, TypeVar, Union, cast, get_args

import msgspec
from msgspec import UNSET, Meta, UnsetType

from mcps.core.errors import McpsError

SCHEMA_VERSION = 2  # v2: stamp_us (v1 stamped ns), every integer within +-(2^53 - 1); ControllerHistory is at 3,
# PatientState and ControllerState at 4 (two drugs), PumpStatus at 3 (its drug)

DEFAULT_TTL_S = 5.0  # a command's time-to-live unless its sender says otherwise

Clock = Literal["wall", "sim"]  # wall: real time (paced by --speed); sim: lockstep

Bis = Annotated[float, Meta(ge=0.0, le=100.0, description="Bispectral index, 0 (isoelectric) to 100 (awake)")]
Conc = Annotated[float, Meta(ge=0.0, le=1000.0, description="concentration in ug/mL (= mg/L)")]
RateMlH = Annotated[float, Meta(ge=0.0, le=100000.0, description="infusion rate in mL/h")]
RateMgS = Annotated[float, Meta(ge=0.0, le=1000.0, description="drug rate in mg/s")]
Volume = Annotated[float, Meta(ge=0.0, le=100000.0, description="volume in mL")]
Dose = Annotated[float, Meta(ge=0.0, le=1.0e7, description="drug mass in mg")]
ConcNg = Annotated[float, Meta(ge=0.0, le=1.0e6, description="concentration in ng/mL (= ug/L)")]
DrugName = Annotated[str, Meta(max_length=64, description="the drug's name in the pump's drug library")]
# drug names on the wire (PumpStatus.drug, DeviceInfo.drug): the two drugs a room's patient takes
PROPOFOL: Final = "propofol"
REMIFENTANIL: Final = "remifentanil"
TimeS = Annotated[float, Meta(ge=0.0, le=1.0e9, description="case time in seconds since the case started")]
Step = Annotated[int, Meta(ge=-1, le=1 << 40, description="simulation step index (sim clock); -1 when not stepped")]
# A pump's answer to every command after its patient's case has ended: normal at every end of case (the
# controller's decision on the case's last sample), so displays show it as information, not as a warning
CASE_ENDED_REASON = "the case has ended: the pump has stopped"
MAX_INT = (1 << 53) - 1  # every integer on the wire is within +-MAX_INT: exact in every JSON parser (IEEE doubles)
Seq = Annotated[int, Meta(ge=0, le=MAX_INT, description="the publisher's own message counter, from 0")]
StampUs = Annotated[int, Meta(ge=0, le=MAX_INT, description="sender's wall-clock time, us since the Unix epoch")]
Id = Annotated[str, Meta(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+(?!\n)$", description="identifier")]
Text = Annotated[str, Meta(max_length=2000)]
Signed = Annotated[float, Meta(ge=-1000.0, le=1000.0)]
Signature = Annotated[str, Meta(max_length=128, pattern=r"^[A-Za-z0-9+/=]*(?!\n)$", description=(
    "Ed25519 signature (base64) of this message encoded with an empty signature, by the key of its sender "
    "(controller_id of a PumpCommand, else source; mcps.core.signing); empty: unsigned"))]


# The controller's modes: one closed vocabulary (ControllerState.mode, and a controller's Command.mode).
Mode = Literal["waiting-for-devices", "waiting-for-bis", "closed-loop", "fallback", "hold-last-rate", "tci",
               "paused", "standby"]


class Modes:
    """Named constants of `Mode` (typed as its literals): code says `Modes.FALLBACK`, never "fallback"."""

    WAITING_FOR_DEVICES: Final = "waiting-for-devices"  # closed loop refused: a device missing or incompatible
    WAITING_FOR_BIS: Final = "waiting-for-bis"  # built, no valid BIS yet (no baseline): no infusion
    CLOSED_LOOP: Final = "closed-loop"  # BIS feedback
    FALLBACK: Final = "fallback"  # BIS invalid or absent: open loop on the internal model (alarm)
    HOLD_LAST_RATE: Final = "hold-last-rate"  # BIS invalid: an algorithm without a model holds its last rate
    TCI: Final = "tci"  # target-controlled infusion: effect-site target, no BIS feedback
    PAUSED: Final = "paused"  # operator pause: the rate at the pause is held
    STANDBY: Final = "standby"  # another controller holds the pump's lease: tracking it, not commanding
    ALL: Final[tuple[Mode, ...]] = get_args(Mode)


assert [v for k, v in vars(Modes).items() if k.isupper() and k != "ALL"] == list(Modes.ALL), \
    "Modes names every Mode, in order"


def now_us() -> int:
    """The wall clock as a message stamp: integer microseconds since the Unix epoch."""
    return time.time_ns() // 1000


class Message(msgspec.Struct, frozen=True, forbid_unknown_fields=True, tag_field="schema"):
    source: Id
    seq: Seq
    stamp_us: StampUs


def _tag(name: str, version: int = SCHEMA_VERSION) -> str:
    """`mcps.<Name>/<version>`: each message type carries its own schema version."""
    return f"mcps.{name}/{version}"


class DeviceInfo(Message, frozen=True, tag=_tag("DeviceInfo")):
    """Who a device is and what it can do; answered to queries on its info key."""

    kind: Literal["patient", "monitor", "pump", "controller", "recorder"]
    room: Id
    software_version: Annotated[str, Meta(max_length=64)]
    clock: Clock
    dt_s: Annotated[float, Meta(gt=0.0, le=3600.0, description="sample period in seconds")]
    schema_versions: dict[str, Annotated[int, Meta(ge=1, le=MAX_INT)]]
    drug: Annotated[str, Meta(max_length=64)] = ""
    concentration_mg_per_ml: Annotated[float, Meta(ge=0.0, le=1000.0)] = 0.0
    max_rate_ml_per_h: RateMlH = 0.0
    max_bolus_ml: Volume = 0.0
    detail: dict[str, str] = {}


# v3: stimulation_bis (the stimulation profile's BIS at this step); v4: remifentanil Cp and Ce
class PatientState(Message, frozen=True, tag=_tag("PatientState", 4)):
    """Simulation truth from the virtual patient (not a measurement): concentrations, the drug effect's BIS
    and the surgical stimulation added to it. A monitor measures clamp(bis_true + stimulation_bis + noise).
    A two-drug patient's bis_true is the propofol-remifentanil response surface's; a propofol-only patient's
    remifentanil concentrations are 0."""

    t_s: TimeS
    step: Step
    cp_ug_per_ml: Conc
    ce_ug_per_ml: Conc
    bis_true: Bis
    stimulation_bis: Annotated[float, Meta(ge=-100.0, le=100.0, description=(
        "BIS points the stimulation (disturbance) profile adds at this step; 0 without one"))] = 0.0
    cp_remifentanil_ng_per_ml: Annotated[ConcNg, Meta(description=(
        "remifentanil plasma concentration, ng/mL; 0 for a propofol-only patient"))] = 0.0
    ce_remifentanil_ng_per_ml: Annotated[ConcNg, Meta(description=(
        "remifentanil effect-site concentration, ng/mL; 0 for a propofol-only patient"))] = 0.0
    simulation_truth: bool = True
    end_of_case: bool = False


class BisMeasurement(Message, frozen=True, tag=_tag("BisMeasurement")):
    """A BIS monitor reading; `valid` is false on electrode-off or artefact (signal quality < 50 %)."""

    t_s: TimeS
    step: Step
    bis: Bis
    signal_quality_pct: Annotated[float, Meta(ge=0.0, le=100.0)]
    valid: bool
    signature: Signature = ""


class PumpCommand(Message, frozen=True, tag=_tag("PumpCommand")):
    """A controller's command to a pump: set a rate, give a bolus, or stop. Acknowledged by PumpAnswer."""

    controller_id: Id
    t_s: TimeS
    step: Step
    action: Literal["rate", "bolus", "stop", "release"]
    rate_ml_per_h: RateMlH = 0.0
    bolus_ml: Volume = 0.0
    ttl_s: Annotated[float, Meta(gt=0.0, le=3600.0, description=(
        "case seconds: refused once older than this on the pump's case clock (wall age x its --speed)"))] = DEFAULT_TTL_S
    signature: Signature = ""


class PumpAnswer(Message, frozen=True, tag=_tag("PumpAnswer")):
    """The pump's answer to one command: accepted with the applied rate, or refused with a reason."""

    command_source: Id
    command_seq: Seq
    t_s: TimeS
    step: Step
    accepted: bool
    applied_rate_ml_per_h: RateMlH
    reason: Text = ""


# v3: drug and concentration_mg_per_ml (every status carries its drug)
class PumpStatus(Message, frozen=True, tag=_tag("PumpStatus", 3)):
    """What the pump is delivering and has delivered; `delivered_mg_per_s` is the average over the step.
    Every status names the pump's drug and its concentration (its drug-library entry), so a patient or a
    controller can tell a propofol pump from a remifentanil one from any single status."""

    t_s: TimeS
    step: Step
    state: Literal["idle", "infusing", "safe-hold", "fallback", "stopped", "alarm"]
    rate_ml_per_h: RateMlH
    delivered_mg_per_s: RateMgS
    infused_ml: Volume
    infused_mg: Dose
    remaining_ml: Volume
    bolus_remaining_ml: Volume
    lease_holder: Annotated[str, Meta(max_length=64)]
    alarms: list[Annotated[str, Meta(max_length=64)]]
    drug: DrugName
    concentration_mg_per_ml: Annotated[float, Meta(gt=0.0, le=1000.0, description=(
        "the syringe's drug concentration, mg/mL (remifentanil 50 ug/mL is 0.05)"))]


# v2: typed mode, state as a tagged object; v3: stamp_us, bounded integers, absent values omitted (no null);
# v4: a two-drug controller's remifentanil request and the remifentanil delivery it saw
class ControllerState(Message, frozen=True, tag=_tag("ControllerState", 4)):
    """The controller's internal signals at one sample (seed Fig. 8) and the inputs it acted on
    (the BIS sample and the delivered infusion), so `mcps audit` can re-run it exactly. A value the
    controller does not have (no BIS target in TCI, no model, no state to publish) is left out of the
    message, never null (`UNSET` here; `none_if_unset` reads it). Only states that carry internal_state
    are signed. A two-drug (MISO) controller also gives its remifentanil request and the remifentanil delivery
    it acted on; a propofol-only controller leaves both out."""

    t_s: TimeS
    step: Step
    algorithm: Id
    mode: Mode
    requested_rate_mg_per_s: RateMgS
    target_bis: Annotated[float, Meta(ge=0.0, le=100.0, description="BIS target; absent when the algorithm has none (TCI)")] | UnsetType = UNSET
    target_ce_ug_per_ml: Annotated[float | UnsetType, Meta(description="model target Ce, ug/mL (absent: none)")] = UNSET
    model_ce_ug_per_ml: Annotated[float | UnsetType, Meta(description="internal-model Ce, ug/mL (absent: none)")] = UNSET
    innovation_ug_per_ml: Annotated[float | UnsetType, Meta(
        description="filtered innovation i(t), ug/mL (absent: none)")] = UNSET
    input_bis: Bis = 0.0
    input_bis_valid: bool = True
    input_bis_seq: Annotated[int, Meta(ge=-1, le=MAX_INT, description="seq of the BIS sample acted on (-1: none)")] = -1
    input_delivered_mg_per_s: RateMgS = 0.0
    requested_remifentanil_rate_mg_per_s: Annotated[float, Meta(ge=0.0, le=1000.0, description=(
        "a two-drug controller's remifentanil request, mg/s (ug/s / 1000); absent for a propofol-only one"))] \
        | UnsetType = UNSET
    input_remifentanil_delivered_mg_per_s: Annotated[float, Meta(ge=0.0, le=1000.0, description=(
        "the remifentanil pump's delivery over the step before, mg/s, as acted on; absent for a propofol-only "
        "controller"))] | UnsetType = UNSET
    loop_latency_us: Annotated[int, Meta(ge=-1, le=MAX_INT, description="previous cycle: BIS sent by the monitor to the pump's "
                                                           "answer received here, microseconds (-1: unknown)")] = -1
    internal_state: Annotated[dict[str, Any] | UnsetType, Meta(
        description="the algorithm's state after this sample (model, filters; named fields), for a standby's "
                    "takeover; absent when not published")] = UNSET
    state_schema: Annotated[str, Meta(max_length=64, description="tag of internal_state: '<algorithm>/<version>' "
                                                                 "(empty when there is none)")] = ""
    signature: Signature = ""


class Alarm(Message, frozen=True, tag=_tag("Alarm")):
    """An alarm condition (IEC 60601-1-8 priorities); active=false when it ends or is acknowledged."""

    t_s: TimeS
    alarm_id: Id
    priority: Literal["low", "medium", "high"]
    condition: Id
    text: Text
    active: bool = True
    acknowledged: bool = False
    count: Annotated[int, Meta(ge=0, le=MAX_INT, description=(
        "occurrences of the condition while active (alarms are latched: published when raised, "
        "escalated or cleared, not at every occurrence)"))] = 1


class OperatorCommand(Message, frozen=True, tag=_tag("OperatorCommand")):
    """The anaesthetist's hand: target BIS, manual bolus, pause/resume, algorithm switch, alarm ack."""

    action: Literal["set-target-bis", "bolus", "pause", "resume", "switch-algorithm", "ack-alarm", "set-target-ce"]
    value: Annotated[float, Meta(ge=0.0, le=1000.0)] = 0.0
    algorithm: Annotated[str, Meta(max_length=64)] = ""
    alarm_id: Annotated[str, Meta(max_length=64)] = ""
    signature: Signature = ""


class FaultInjection(Message, frozen=True, tag=_tag("FaultInjection")):
    """A simulated device fault for testing (never sent in a clinical deployment)."""

    fault: Literal["electrode-off", "artefact", "occlusion", "syringe-empty"]
    active: bool


CaseEventKind = Literal["case-start", "case-end", "mode-change", "target-change", "operator-command",
                        "fault-injection", "limit-reached", "limit-cleared"]


class CaseEvent(Message, frozen=True, tag=_tag("CaseEvent")):
    """A clinical event of the case, published by the device it happens to: the patient its start and end,
    the monitor and the pump each fault injected into them, the controller each change of mode and target,
    each operator command it accepts and each limit its law reaches or leaves (the target Ce at its cap)."""

    t_s: TimeS
    step: Step
    kind: Annotated[CaseEventKind, Meta(description=(
        "what happened: case-start, case-end (patient); fault-injection (monitor, pump); mode-change, "
        "target-change, operator-command, limit-reached, limit-cleared (controller)"))]
    text: Annotated[str, Meta(max_length=2000, description="what happened, for a person")]
    value: Annotated[float, Meta(ge=-1.0e6, le=1.0e6, description=(
        "the event's number: the new target (BIS or ug/mL), the bolus in mg, the limit's value; 0 when none"))] = 0.0
    detail: Annotated[str, Meta(max_length=64, description=(
        "a short id: the new mode, the command's action, the fault, the limit's name; empty when none"))] = ""


# Rates per DeliveryHistory message: at most 24 JSON bytes each, so a chunk stays well under MAX_PAYLOAD_BYTES
# (Zenoh's low-latency transport does not fragment: every message must fit one 64 KiB batch).
HISTORY_CHUNK_STEPS = 2000


class DeliveryHistory(Message, frozen=True, tag=_tag("DeliveryHistory")):
    """The pump's delivered infusion, one average rate per step from `first_step` (answers history queries,
    in chunks of at most 2000 steps), so a restarted patient or a controller taking over can rebuild its
    drug state."""

    dt_s: Annotated[float, Meta(gt=0.0, le=3600.0)]
    first_step: Annotated[int, Meta(ge=0, le=MAX_INT)]
    delivered_mg_per_s: Annotated[list[RateMgS], Meta(max_length=HISTORY_CHUNK_STEPS)]
    clock: Clock = "wall"
    t_s: TimeS = 0.0
    total_steps: Annotated[int, Meta(ge=-1, le=MAX_INT)] = -1  # steps in the whole history (-1: not given), so a lost last chunk shows


# Entries per ControllerHistory message: four numbers and a flag each (at most ~75 JSON bytes), well under MAX_PAYLOAD_BYTES
CONTROLLER_HISTORY_CHUNK_STEPS = 500


# v3: input_bis_valid (whether each BIS acted on was valid)
class ControllerHistory(Message, frozen=True, tag=_tag("ControllerHistory", 3)):
    """What the controller took in at each of its control decisions from entry `first_index` on: the case
    time and step, the measured BIS and whether it was valid, and the delivery over the step before (answers
    history queries, in chunks of at most 500 entries). The series of a case run without a recording, fetched once at the end
    instead of watched step by step. `total_entries`: entries in the whole history; `first_stamp_us`/
    `last_stamp_us`: when its first and last decisions were taken (the same in every chunk)."""

    first_index: Annotated[int, Meta(ge=0, le=MAX_INT)]
    t_s: Annotated[list[TimeS], Meta(max_length=CONTROLLER_HISTORY_CHUNK_STEPS)]
    step: Annotated[list[Step], Meta(max_length=CONTROLLER_HISTORY_CHUNK_STEPS)]
    input_bis: Annotated[list[Bis], Meta(max_length=CONTROLLER_HISTORY_CHUNK_STEPS)]
    input_bis_valid: Annotated[list[bool], Meta(max_length=CONTROLLER_HISTORY_CHUNK_STEPS, description=(
        "whether each BIS acted on was valid (ControllerState.input_bis_valid)"))]
    input_delivered_mg_per_s: Annotated[list[RateMgS], Meta(max_length=CONTROLLER_HISTORY_CHUNK_STEPS)]
    total_entries: Annotated[int, Meta(ge=0, le=MAX_INT)] = 0
    first_stamp_us: StampUs = 0
    last_stamp_us: StampUs = 0


class RecorderEvent(Message, frozen=True, tag=_tag("RecorderEvent")):
    """What the recorder saw that is not a sample: presence changes, gaps, invalid messages."""

    kind: Literal["device-joined", "device-left", "gap", "invalid-message", "recorder-started", "clock-conflict"]
    key: Annotated[str, Meta(max_length=512)]
    detail: Text = ""
    missing_from_seq: Annotated[int, Meta(ge=-1, le=MAX_INT, description="first missing seq of a gap (-1: none)")] = -1
    missing_count: Annotated[int, Meta(ge=0, le=MAX_INT, description="messages missing in a gap")] = 0


MESSAGE_TYPES: tuple[type[Message], ...] = (
    DeviceInfo, PatientState, BisMeasurement, PumpCommand, PumpAnswer, PumpStatus, ControllerState,
    Alarm, OperatorCommand, FaultInjection, CaseEvent, DeliveryHistory, ControllerHistory, RecorderEvent,
)
AnyMessage = Union[DeviceInfo, PatientState, BisMeasurement, PumpCommand, PumpAnswer, PumpStatus,
                   ControllerState, Alarm, OperatorCommand, FaultInjection, CaseEvent, DeliveryHistory,
                   ControllerHistory, RecorderEvent]


class MessageError(McpsError, ValueError):
    """A payload that is not a valid message of the expected type."""

    def __init__(self, key: str, reason: str) -> None:
        self.key, self.reason = key, reason
        super().__init__(f"refused message on {key}: {reason}")


_encoder = msgspec.json.Encoder()
_any = msgspec.json.Decoder(AnyMessage)

MAX_PAYLOAD_BYTES = 64 * 1024
# channels in one recording file: the recorder writes at most this many (catch-all channels included),
# the reader accepts this many
MAX_RECORDING_CHANNELS = 16_384


def schema_name(t: type[Message]) -> str:
    return str(t.__struct_config__.tag)


def encode(msg: Message) -> bytes:
    return _encoder.encode(msg)


class _Tagged(msgspec.Struct):
    """Only the schema tag of a payload (every other field ignored): what a refused message says it is."""

    schema: str


_tagged = msgspec.json.Decoder(_Tagged)
_VERSIONS: dict[str, int] = {}  # filled below: type name -> the version this system speaks
_TAG = re.compile(r"mcps\.([A-Za-z]+)/([0-9]{1,9})")


def version_mismatch(payload: bytes) -> str:
    """Why a payload is not decoded when its tag names a known type at another version than this system's
    (an older or a newer peer), else ''."""
    try:
        tag = _tagged.decode(payload).schema
    except (msgspec.ValidationError, msgspec.DecodeError, RecursionError):
        return ""
    m = _TAG.fullmatch(tag)
    if m is None or m[1] not in _VERSIONS or int(m[2]) == _VERSIONS[m[1]]:
        return ""
    name, ours = m[1], _VERSIONS[m[1]]
    age = "an older" if int(m[2]) < ours else "a newer"
    return (f"{tag} is {age} version of {name}: this system speaks {_tag(name, ours)} "
            "(PROTOCOL.md, Schema versions)")


def decode(payload: bytes, expected: type[Message] | None = None, key: str = "?") -> Message:
    """Decode and validate; raises MessageError naming the key and the reason (a known type at another
    schema version is named as such)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError(key, f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        msg = _any.decode(payload)  # the union needs the schema tag: no message without its version
    except (msgspec.ValidationError, msgspec.DecodeError) as e:
        raise MessageError(key, version_mismatch(payload) or str(e)) from None
    except RecursionError:  # nesting deeper than the interpreter's limit, inside a free-form field
        raise MessageError(key, "JSON nested too deeply") from None
    if expected is not None and type(msg) is not expected:
        raise MessageError(key, f"expected {schema_name(expected)}, got {schema_name(type(msg))}")
    return msg


def _unique_keys(pairs: list[tuple[str, Any]]) -> None:
    names = [k for k, _ in pairs]
    if len(names) > 1 and len(set(names)) != len(names):
        dup = next(k for i, k in enumerate(names) if k in names[:i])
        raise ValueError(f"duplicate key {dup!r}")


_pairs_check = json.JSONDecoder(object_pairs_hook=_unique_keys)


class _CommandIdentity(msgspec.Struct):
    """What a command that fails to decode may still say of its sender: unknown fields are ignored."""

    controller_id: Id
    seq: Seq


_identity = msgspec.json.Decoder(_CommandIdentity)


def command_identity(payload: bytes) -> tuple[str, int] | None:
    """(controller_id, seq) of a payload that did not decode as a PumpCommand, when both are readable and
    valid; None otherwise (then nobody can be answered)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        return None
    try:
        ident = _identity.decode(payload)
    except (msgspec.ValidationError, msgspec.DecodeError, RecursionError):
        return None
    return ident.controller_id, ident.seq


def decode_recorded(payload: bytes, expected: type[Message] | None = None, key: str = "?") -> Message:
    """`decode`, and refuse a payload with a duplicate key in any object (the wire decoder reads it
    last-wins). For readers of recordings: the check costs about 4 us per message, so it stays off the
    devices' hot path."""
    msg = decode(payload, expected, key)
    try:
        _pairs_check.decode(payload.decode("utf-8"))
    except RecursionError:
        raise MessageError(key, "JSON nested too deeply") from None
    except ValueError as e:  # a duplicate key (or what msgspec read and the standard library does not)
        raise MessageError(key, str(e)) from None
    return msg


def history_chunks(source: str, dt_s: float, delivered_mg_per_s: list[float], clock: str, t_s: float,
                   stamp_us: int) -> list[DeliveryHistory]:
    """A delivery history as the replies of one history query: consecutive chunks (at least one)."""
    n = HISTORY_CHUNK_STEPS
    return [DeliveryHistory(source=source, seq=i // n, stamp_us=stamp_us, dt_s=dt_s, first_step=i,
                            delivered_mg_per_s=delivered_mg_per_s[i:i + n], clock=cast(Clock, clock), t_s=t_s,
                            total_steps=len(delivered_mg_per_s))
            for i in range(0, max(len(delivered_mg_per_s), 1), n)]


def _join(chunks: list, first: str, lists: tuple[str, ...], total: str) -> tuple[list, dict[str, list]] | None:
    """The chunks of the first replier in order and their lists concatenated: (chunks, lists); None when
    there are none, or when they do not cover entries 0.. to the total they announce (`total` < 0: not
    announced) without a gap or overlap. (The joined lists are for use here, not for sending: they may
    exceed a message's length limit.)"""
    if not chunks:
        return None
    mine = sorted((c for c in chunks if c.source == chunks[0].source), key=lambda c: getattr(c, first))
    out: dict[str, list] = {f: [] for f in lists}
    for c in mine:
        if getattr(c, first) != len(out[lists[0]]) or any(len(getattr(c, f)) != len(getattr(c, lists[0])) for f in lists):
            return None
        for f in lists:
            out[f].extend(getattr(c, f))
    want = getattr(mine[-1], total)
    if want >= 0 and (len(out[lists[0]]) != want or any(getattr(c, total) != want for c in mine)):
        return None  # a chunk lost at the end
    return mine, out


def join_history(chunks: list[DeliveryHistory]) -> DeliveryHistory | None:
    """The whole history from the replies to one query: the chunks of the first replying pump, in step
    order; None when there are none, or when they do not cover steps 0.. without a gap or overlap."""
    joined = _join(chunks, "first_step", ("delivered_mg_per_s",), "total_steps")
    if joined is None or any(c.dt_s != joined[0][0].dt_s for c in joined[0]):
        return None
    last = joined[0][-1]
    return DeliveryHistory(source=last.source, seq=0, stamp_us=last.stamp_us, dt_s=last.dt_s, first_step=0,
                           delivered_mg_per_s=joined[1]["delivered_mg_per_s"], clock=last.clock, t_s=last.t_s,
                           total_steps=len(joined[1]["delivered_mg_per_s"]))


CONTROLLER_HISTORY_LISTS = ("t_s", "step", "input_bis", "input_bis_valid", "input_delivered_mg_per_s")


def controller_history_chunks(source: str, rows: list[tuple[float, int, float, bool, float]],
                              stamps_us: tuple[int, int], stamp_us: int) -> list[ControllerHistory]:
    """A controller's history as the replies of one query: rows (t_s, step, BIS, valid, delivered) in order, in
    consecutive chunks (at least one); stamps_us[i] of the first and last row of the whole history."""
    n = CONTROLLER_HISTORY_CHUNK_STEPS
    out = []
    for i in range(0, max(len(rows), 1), n):
        part = rows[i:i + n]
        cols = list(zip(*part)) if part else [()] * len(CONTROLLER_HISTORY_LISTS)
        out.append(ControllerHistory(
            source=source, seq=i // n, stamp_us=stamp_us, first_index=i,
            **{f: list(c) for f, c in zip(CONTROLLER_HISTORY_LISTS, cols)}, total_entries=len(rows),
            first_stamp_us=stamps_us[0], last_stamp_us=stamps_us[1]))
    return out


def join_controller_history(chunks: list[ControllerHistory]) -> ControllerHistory | None:
    """The whole controller history from the replies to one query (see join_history)."""
    joined = _join(chunks, "first_index", CONTROLLER_HISTORY_LISTS, "total_entries")
    if joined is None:
        return None
    last = joined[0][-1]
    return ControllerHistory(source=last.source, seq=0, stamp_us=last.stamp_us, first_index=0,
                             total_entries=last.total_entries, first_stamp_us=last.first_stamp_us,
                             last_stamp_us=last.last_stamp_us, **joined[1])


JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"

# keywords whose value is a map of names to schemas, one schema, or a list of schemas (the rest are data)
_SCHEMA_MAPS = ("properties", "$defs", "patternProperties")
_SCHEMA_ONE = ("items", "additionalProperties", "not", "contains", "propertyNames")
_SCHEMA_LIST = ("anyOf", "oneOf", "allOf", "prefixItems")


def _is_object(node: dict) -> bool:
    ty = node.get("type")
    return ty == "object" or (isinstance(ty, list) and "object" in ty)


def _schema_node(node: Any, defs: dict[str, Any], seen: tuple[str, ...] = ()) -> Any:
    """One node of msgspec's schema in the plain form every JSON-Schema datatype parser reads (Foxglove's
    among them): references inlined, enums typed, `X | None` as the type list [X, "null"], every object
    with its `properties` (empty for a map) and an explicit `additionalProperties`."""
    if not isinstance(node, dict):
        return node
    if "$ref" in node:
        ref = str(node["$ref"]).removeprefix("#/$defs/")
        if ref in seen:
            raise ValueError(f"recursive message type {ref}: its schema cannot be inlined")
        node = {**defs[ref], **{k: v for k, v in node.items() if k != "$ref"}}
        seen = (*seen, ref)
    out: dict[str, Any] = {}
    for k, v in node.items():
        if k in _SCHEMA_MAPS and isinstance(v, dict):
            out[k] = {name: _schema_node(s, defs, seen) for name, s in v.items()}
        elif k in _SCHEMA_ONE:
            out[k] = _schema_node(v, defs, seen)
        elif k in _SCHEMA_LIST and isinstance(v, list):
            out[k] = [_schema_node(s, defs, seen) for s in v]
        else:
            out[k] = v
    alts = out.get("anyOf")
    if isinstance(alts, list) and len(alts) == 2 and {"type": "null"} in alts:
        other = alts[1 - alts.index({"type": "null"})]
        if isinstance(other.get("type"), str):  # nullable: one schema, null added to its type
            del out["anyOf"]
            out = {**other, **out, "type": [other["type"], "null"]}  # the field's description over its type's
    if "enum" in out and "type" not in out and all(isinstance(v, str) for v in out["enum"]):
        out = {"type": "string", **out}
    if _is_object(out):
        out.setdefault("properties", {})
        out.setdefault("additionalProperties", True)  # a map of any values (msgspec says nothing)
    return out


def json_schema(t: type[Message]) -> dict:
    """The JSON Schema of one message type, as written to schemas/<Name>.json and into MCAP: draft 2020-12,
    the message's object at the root with its properties inline (no $ref, no $defs), enums as typed
    strings (a nullable field would be a type list, which Foxglove's parser refuses: the messages have
    none, an absent value is an omitted property), the `schema` tag a required constant, ranges and patterns
    kept, unknown properties refused at every level (maps excepted: their keys are free)."""
    s = msgspec.json.schema(t)
    body = _schema_node({"$ref": s["$ref"]}, s.get("$defs", {}))
    tag = schema_name(t)
    props: dict[str, Any] = dict(body["properties"])
    props["schema"] = {"type": "string", "const": tag, "description": "schema name and version of this message type"}
    required = list(body["required"])
    if "schema" not in required:
        required.insert(0, "schema")
    maps = [k for k, p in props.items() if _is_object(p) and p.get("additionalProperties") is not False]
    policy = ("Unknown properties are refused: a message with a property not listed here fails to decode "
              "as a whole (additionalProperties: false)")
    if maps:
        names = maps[0] if len(maps) == 1 else ", ".join(maps[:-1]) + " and " + maps[-1]
        policy += f"; {names} " + ("is a map" if len(maps) == 1 else "are maps") + " whose keys are free"
    doc = " ".join((t.__doc__ or "").split())
    return {"$schema": JSON_SCHEMA_DIALECT, "$id": tag, "title": t.__name__, "description": f"{doc} {policy}.",
            "type": "object", "properties": props, "required": required, "additionalProperties": False}


def schema_versions() -> dict[str, int]:
    return {t.__name__: int(schema_name(t).rsplit("/", 1)[1]) for t in MESSAGE_TYPES}


_VERSIONS.update(schema_versions())

T = TypeVar("T")


def unset_if_none(value: T | None) -> T | UnsetType:
    """A value for an optional message field: None (the sender has none) becomes UNSET, left out of the JSON."""
    return UNSET if value is None else value


def none_if_unset(value: T | UnsetType) -> T | None:
    """An optional message field as read: None when the message left it out."""
    return None if isinstance(value, UnsetType) else value
