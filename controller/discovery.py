"""Which devices of the room the controller closes its loop with (pure: no Zenoh).

The node reports liveliness and the DeviceInfo it fetched; `Discovery` keeps the devices seen alive,
the one selected per kind (patient record, BIS monitor, pump) and the refused ones with their reason.
`check_compatible` is the refusal: schema versions, clock, sample time, drug, pump limits, record. It parses
every field of a device's information that the controller will use (the patient's demographics, the
monitor's BIS range and baseline, the pump's limits) with the same functions the node later builds its
loop from (`traits_from_record`, `monitor_range`, `monitor_baseline`), so information that would not
build the loop (an age "abc", a BIS range 80-20) refuses the device as incompatible, never crashes the
controller.

Binding (`Binding`, `Discovery.choose`): the ids configured for the loop (`--patient`, `--monitor`,
`--pump`) are the only candidates of their kind. Without them the patient must be the room's only
one, and the monitor the only one whose DeviceInfo announces that it measures this patient (detail
`patient`); two candidates are an ambiguity that refuses closed loop with an alarm rather than pick
one by name (a fake `monitor0` would sort first). A pump without a configured id is the first
compatible one in id order.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import cast

from controller.base import AVERAGE_E0_BIS, AVERAGE_PD
from mcps.core.errors import McpsError
from mcps.core.messages import DeviceInfo, schema_versions
from mcps.core.net import DEFAULT_DT_S
from mcps.core.pkpd import DEFAULT_DRUG, PatientTraits, Sex

NEEDS = ("patient", "monitor", "pump")
# the message types a device of each kind exchanges with the loop: its DeviceInfo must list their versions
SPEAKS = {"patient": ("PatientState",), "monitor": ("BisMeasurement",),
          "pump": ("PumpCommand", "PumpAnswer", "PumpStatus")}
MEASURES = "patient"  # the DeviceInfo detail in which a monitor names the patient it measures


class Incompatible(McpsError, ValueError):
    """A device that cannot be in this controller's loop, and why."""

    def __init__(self, device: str, reason: str) -> None:
        self.device, self.reason = device, reason
        super().__init__(f"{device}: {reason}")


@dataclass(frozen=True)
class LoopNeeds:
    """What the controller needs of its devices."""

    clock: str = "wall"
    dt_s: float = DEFAULT_DT_S
    drug: str = DEFAULT_DRUG


@dataclass(frozen=True)
class Binding:
    """The device ids configured for the loop ("" : not configured, found by `Discovery.choose`)."""

    patient: str = ""
    monitor: str = ""
    pump: str = ""

    def of(self, kind: str) -> str:
        return str(getattr(self, kind, ""))


def check_compatible(info: DeviceInfo, needs: LoopNeeds) -> None:
    """Raise Incompatible with a clear reason if this device cannot be in our loop (every field the loop will
    be built from is parsed here: see the module docstring)."""
    who = f"{info.kind} {info.source}"
    ours = schema_versions()
    if not info.schema_versions:
        raise Incompatible(who, "no schema versions in its information")
    unlisted = [name for name in SPEAKS.get(info.kind, ()) if name not in info.schema_versions]
    if unlisted:
        raise Incompatible(who, f"its schema versions do not list {', '.join(unlisted)}")
    for name, v in info.schema_versions.items():
        if name in ours and ours[name] != v:
            raise Incompatible(who, f"schema {name} v{v}, controller speaks v{ours[name]}")
    if info.clock != needs.clock:
        raise Incompatible(who, f"clock {info.clock}, controller runs {needs.clock}")
    if info.kind in ("monitor", "pump") and not abs(info.dt_s - needs.dt_s) <= 1e-9:  # (NaN is refused too)
        raise Incompatible(who, f"sample time {info.dt_s} s, controller needs {needs.dt_s} s")
    if info.kind == "pump":
        if info.drug != needs.drug:
            raise Incompatible(who, f"drug {info.drug!r}, controller doses {needs.drug!r}")
        if not all(math.isfinite(v) and v > 0 for v in (info.concentration_mg_per_ml, info.max_rate_ml_per_h)):
            raise Incompatible(who, "no concentration or rate limit in its information")
    if info.kind == "monitor":
        monitor_range(info)
        monitor_baseline(info)
    if info.kind == "patient":
        traits_from_record(info)


def _number(info: DeviceInfo, name: str, default: float | None = None) -> float | None:
    """The detail `name` as a finite number (`default` if absent); Incompatible if it is not one."""
    raw = info.detail.get(name)
    if raw is None:
        return default
    try:
        v = float(raw)
    except ValueError:
        v = math.nan
    if not math.isfinite(v):
        raise Incompatible(f"{info.kind} {info.source}", f"{name} {raw[:40]!r} in its information is not a number")
    return v


def monitor_range(info: DeviceInfo) -> tuple[float, float]:
    """The BIS range a monitor announces (details `bis_min`, `bis_max`; default 0-100): within 0-100 and
    ordered, else Incompatible."""
    lo, hi = _number(info, "bis_min", 0.0), _number(info, "bis_max", 100.0)
    assert lo is not None and hi is not None
    if not 0.0 <= lo < hi <= 100.0:
        raise Incompatible(f"monitor {info.source}", f"BIS range {lo:g}-{hi:g} is not an ordered range within 0-100")
    return lo, hi


def monitor_baseline(info: DeviceInfo) -> float | None:
    """The patient's awake BIS a monitor announces (detail `baseline_bis`, E0 of a warm start), None if it
    announces none; in (0, 100], else Incompatible."""
    e0 = _number(info, "baseline_bis")
    if e0 is not None and not 0.0 < e0 <= 100.0:
        raise Incompatible(f"monitor {info.source}", f"baseline BIS {e0:g} outside (0, 100]")
    return e0


def traits_from_record(info: DeviceInfo) -> PatientTraits:
    """The internal model's patient from the record's demographics; the PD values are placeholders (Table 2's
    averages), unused by the PK model. Incompatible if the record lacks a field or its values are not a
    patient (`PatientTraits` checks them)."""
    who, d = f"{info.kind} {info.source}", info.detail
    for f in ("age_yr", "height_cm", "weight_kg", "sex"):
        if f not in d:
            raise Incompatible(who, f"record lacks {f}")
    if d["sex"] not in ("F", "M"):
        raise Incompatible(who, f"sex {d['sex'][:40]!r} in its record, expected F or M")
    age, height, weight = (_number(info, f) for f in ("age_yr", "height_cm", "weight_kg"))
    assert age is not None and height is not None and weight is not None
    try:
        return _average_patient(age_yr=age, height_cm=height, weight_kg=weight, sex=cast(Sex, d["sex"]),
                                id=d.get("patient", info.source))
    except McpsError as e:  # InvalidDemographics: e.g. a negative weight, a lean body mass below zero
        raise Incompatible(who, str(e)) from e


def _average_patient(*, age_yr: float, height_cm: float, weight_kg: float, sex: Sex, id: str = "custom") -> PatientTraits:
    """A patient of these demographics with the population's average PD (placeholders: see AVERAGE_PD)."""
    return PatientTraits(age_yr=age_yr, height_cm=height_cm, weight_kg=weight_kg, sex=sex, e0_bis=AVERAGE_E0_BIS,
                         ce50_ug_per_ml=AVERAGE_PD["ce50_ug_per_ml"], gamma=AVERAGE_PD["gamma"],
                         emax_bis=AVERAGE_PD["emax_bis"], id=id)


DEFAULT_TRAITS = _average_patient(age_yr=38, height_cm=169, weight_kg=65, sex="F")  # to check an algorithm's
# parameters before any record


@dataclass(frozen=True)
class Choice:
    """The outcome of choosing among a kind's candidates: the selected one, or why none is (yet).
    `ambiguous`: more than one candidate could be it, so none is taken and an alarm is due."""

    kind: str
    selected: DeviceInfo | None = None
    refused: tuple[Offer, ...] = ()  # incompatible candidates (remembered until they leave)
    waiting: str = ""  # why none is selected yet
    ambiguous: bool = False


@dataclass(frozen=True)
class Offer:
    """The outcome of offering a device's information: selected, or refused with the reason."""

    kind: str
    dev: str
    refusal: Incompatible | None = None

    @property
    def selected(self) -> bool:
        return self.refusal is None


@dataclass
class Discovery:
    """Devices seen alive per kind, the one selected per kind, and the refused ones (until they leave)."""

    needs: LoopNeeds
    binding: Binding = field(default_factory=Binding)
    seen: dict[str, dict[str, str]] = field(default_factory=lambda: {k: {} for k in NEEDS})  # kind -> id -> key
    selected: dict[str, DeviceInfo] = field(default_factory=dict)
    rejected: dict[str, str] = field(default_factory=dict)  # "kind/id" -> reason
    _reported: str = ""

    def presence(self, kind: str, dev: str, key: str, alive: bool) -> bool:
        """A liveliness change of a needed device; True when it was the selected one and has left."""
        if kind not in NEEDS:
            return False
        if alive:
            self.seen[kind][dev] = key
            return False
        self.seen[kind].pop(dev, None)
        self.rejected.pop(f"{kind}/{dev}", None)
        if kind in self.selected and self.selected[kind].source == dev:
            del self.selected[kind]
            return True
        return False

    def candidates(self) -> list[tuple[str, str]]:
        """(kind, id) to ask for their information: per kind without a selection, alive, not refused, in id
        order."""
        return [(kind, dev) for kind in NEEDS if kind not in self.selected
                for dev in sorted(self.seen[kind]) if f"{kind}/{dev}" not in self.rejected
                and self.binding.of(kind) in ("", dev)]

    def choose(self, kind: str, infos: list[DeviceInfo], concentration_in_use_mg_per_ml: float | None = None) -> Choice:
        """Select the device of `kind` among the information of its candidates (see the module docstring);
        incompatible ones are refused and remembered, an ambiguity or a missing binding only waits."""
        refused: list[Offer] = []
        fit: list[DeviceInfo] = []
        for info in sorted(infos, key=lambda i: i.source):
            if info.kind != kind or self.binding.of(kind) not in ("", info.source):
                continue
            try:
                check_compatible(info, self.needs)
                if (kind == "pump" and concentration_in_use_mg_per_ml is not None
                        and info.concentration_mg_per_ml != concentration_in_use_mg_per_ml):
                    raise Incompatible(f"pump {info.source}", "concentration changed mid-case")
                if kind == "monitor" and self.binding.monitor:
                    patient = self.patient_id()
                    measured = info.detail.get(MEASURES, "")
                    if measured and patient and measured != patient:
                        raise Incompatible(f"monitor {info.source}", f"measures {measured}, not {patient}")
            except Incompatible as e:
                self.rejected[f"{kind}/{info.source}"] = str(e)
                refused.append(Offer(kind, info.source, e))
                continue
            fit.append(info)
        ids = ", ".join(i.source for i in fit)
        chosen: DeviceInfo | None = None
        if self.binding.of(kind) or kind == "pump":
            chosen = fit[0] if fit else None
        elif kind == "patient":
            if len(fit) > 1:
                return Choice(kind, None, tuple(refused), f"{len(fit)} patients in the room ({ids}): configure "
                                                          f"--patient", ambiguous=True)
            chosen = fit[0] if fit else None
        else:  # monitor: the one announcing our patient
            patient = self.patient_id()
            bound = [i for i in fit if patient and i.detail.get(MEASURES, "") == patient]
            if len(bound) > 1:
                return Choice(kind, None, tuple(refused), f"{len(bound)} monitors announce patient {patient} "
                                                          f"({', '.join(i.source for i in bound)}): configure "
                                                          f"--monitor", ambiguous=True)
            if not bound:
                others = [i for i in fit if i.detail.get(MEASURES, "") not in (patient, "")] if patient else []
                why = (f"no monitor announces patient {patient or '?'}" + (f" (candidates: {ids})" if ids else ""))
                return Choice(kind, None, tuple(refused), why, ambiguous=len(fit) - len(others) > 1)
            chosen = bound[0]
        if chosen is None:
            return Choice(kind, None, tuple(refused), f"no compatible {kind}")
        self.selected[kind] = chosen
        return Choice(kind, chosen, tuple(refused))

    def patient_id(self) -> str:
        """The id of the patient the loop is for: configured, else the selected patient's."""
        return self.binding.patient or (self.source("patient") or "")

    def missing(self) -> list[str]:
        return [k for k in NEEDS if k not in self.selected]

    @property
    def complete(self) -> bool:
        return not self.missing()

    def refusal(self) -> str | None:
        """Why the loop cannot close, when that changed since the last call (else None)."""
        missing = self.missing()
        if not missing:
            return None
        msg = "closed loop refused: missing " + ", ".join(missing)
        if self.rejected:
            msg += " (incompatible: " + "; ".join(self.rejected.values()) + ")"
        if msg == self._reported:
            return None
        self._reported = msg
        return msg

    def source(self, kind: str) -> str | None:
        """The selected device's id of `kind`, or None."""
        info = self.selected.get(kind)
        return None if info is None else info.source
