"""Both drugs in the record: `mcps info`, the Rerun view, `mcps report` and `mcps audit` of two-drug recordings.

First hand-made recordings, written with the recorder's own writer (`recorder.writer.McapSession`, lockstep:
log times are case time): a propofol pump (pump1, 10 mg/mL), a remifentanil pump (pump2, 50 ug/mL) and a real
MISO PID (`controller.miso.make_miso`) whose ControllerState/4s, pump commands and configuration are what the
two-drug controller node publishes; then one real two-drug case (`mcps up --controller miso-pid`).
"""
from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pyarrow as pa
import pytest
import rerun.blueprint as rrb
from conftest import free_port, wait_for
from rerun.chunk import RrdReader

from controller.base import Observation
from controller.miso import MISO_CONTROLLERS, make_miso
from controller.miso_node import PumpLimits, limits_parameters, pump_rates_ml_per_h
from mcps.app.audit import audit
from mcps.app.record_html import read_case, render
from mcps.core import keys
from mcps.core.messages import (
    Alarm,
    BisMeasurement,
    CaseEvent,
    ControllerState,
    DeviceInfo,
    Message,
    PatientState,
    PumpCommand,
    PumpStatus,
    RecorderEvent,
    encode,
)
from mcps.core.net import ZenohOptions, open_session
from recorder.info import summarise
from recorder.reading import load
from recorder.view import LiveRows, LiveView, LiveViewConfig, blueprint, build, convert, layout
from recorder.view.columns import Batch, LaneStyle
from recorder.writer import McapSession, Recorder, RecorderConfig, device_metadata

ROOM = "or1"
WEIGHT_KG = 65.0
PROPOFOL = PumpLimits(10.0, 1200.0)
REMI = PumpLimits(0.05, 1200.0)  # 50 ug/mL
STAMP0_US = 1_800_000_000_000_000
Item = tuple[str, Message, int]  # key, message, log time (ns: case time)


def _info(kind: Literal["patient", "monitor", "pump"], dev: str, **kw: Any) -> DeviceInfo:
    return DeviceInfo(source=dev, seq=0, stamp_us=STAMP0_US, kind=kind, room=ROOM, software_version="0.1.0", clock="sim",
                      dt_s=1.0, schema_versions={}, **kw)


PATIENT_INFO = _info("patient", "patient1", detail={"patient": "13", "age_yr": "38", "height_cm": "169",
                                                    "weight_kg": f"{WEIGHT_KG:g}", "sex": "F"})
PUMP1_INFO = _info("pump", "pump1", drug="propofol", concentration_mg_per_ml=10.0, max_rate_ml_per_h=1200.0,
                   max_bolus_ml=30.0)
PUMP2_INFO = _info("pump", "pump2", drug="remifentanil", concentration_mg_per_ml=0.05, max_rate_ml_per_h=1200.0,
                   max_bolus_ml=5.0)
MONITOR_INFO = _info("monitor", "monitor1", detail={"patient": "patient1"})


@dataclass
class Case:
    """A hand-made lockstep case: its messages, the DeviceInfos kept as metadata, and the controller states."""

    items: list[Item] = field(default_factory=list)
    infos: tuple[DeviceInfo, ...] = ()
    states: list[ControllerState] = field(default_factory=list)


def _bis(k: int) -> float:
    return round(95.0 - 45.0 * (1.0 - math.exp(-k / 45.0)), 3)


def two_drug_case(n: int = 150, remifentanil: bool = True, remi_lost: range = range(0), remi_restart_at: int | None = None,
                  target_change_at: int | None = None) -> Case:
    """`n` one-second steps: a patient (propofol and remifentanil Cp/Ce), a monitor, pump1 (propofol), pump2
    (remifentanil, unless not `remifentanil`: a propofol-only case with a propofol-only patient and controller
    states) and the real MISO PID deciding each step on the BIS of that step and both pumps' deliveries of the
    step before, as the node does. `remi_lost`: steps when the remifentanil pump is out of the loop (no status,
    no command, the law's propofol-alone rule) with its presence left and back; `remi_restart_at`: the
    remifentanil pump restarts there (its counts from 0 again); `target_change_at`: the operator sets target 45
    just before that step (the controller's target-change CaseEvent)."""
    params = limits_parameters(MISO_CONTROLLERS["miso-pid"], PROPOFOL, REMI)
    ctrl = make_miso("miso-pid", 1, 1.0, **params)
    c = Case(infos=(PATIENT_INFO, PUMP1_INFO, MONITOR_INFO) + ((PUMP2_INFO,) if remifentanil else ()))
    detail = {"algorithm": "miso-pid", "drugs": "propofol,remifentanil",
              "parameters": json.dumps(ctrl.parameters(), sort_keys=True), "dt_s": "1.0", "pump": "pump1",
              "remifentanil_pump": "pump2", "monitor": "monitor1",
              "propofol_concentration_mg_per_ml": "10.0", "remifentanil_concentration_mg_per_ml": "0.05",
              "propofol_max_rate_ml_per_h": "1200.0", "remifentanil_max_rate_ml_per_h": "1200.0"}
    config = DeviceInfo(source="controller1", seq=0, stamp_us=STAMP0_US, kind="controller", room=ROOM,
                        software_version="0.1.0", clock="sim", dt_s=1.0, schema_versions={}, detail=detail)
    c.infos += (config,)
    c.items.append((keys.device_config(ROOM, "controller", "controller1"), config, 0))
    delivered = {"pump1": 0.0, "pump2": 0.0}
    infused = {"pump1": [0.0, 0.0], "pump2": [0.0, 0.0]}  # mg, mL
    seq: dict[str, int] = {}

    def nxt(key: str) -> int:
        seq[key] = seq.get(key, -1) + 1
        return seq[key]
    for k in range(n):
        t, ns, stamp = float(k), k * 1_000_000_000, STAMP0_US + 10_000 * (k + 1)
        remi_in = remifentanil and k not in remi_lost
        if k == 0:  # every device is there from the start
            for info in c.infos:
                c.items.append((keys.recorder_event(ROOM, "recorder1"), RecorderEvent(
                    source="recorder1", seq=nxt("rec"), stamp_us=stamp, kind="device-joined",
                    key=keys.alive(ROOM, info.kind, info.source)), ns))
        if remifentanil and k in (remi_lost.start, remi_lost.stop) and len(remi_lost):
            c.items.append((keys.recorder_event(ROOM, "recorder1"), RecorderEvent(
                source="recorder1", seq=nxt("rec"), stamp_us=stamp, kind="device-left" if k == remi_lost.start
                else "device-joined", key=keys.alive(ROOM, "pump", "pump2")), ns))
        if remi_restart_at is not None and k == remi_restart_at:
            infused["pump2"] = [0.0, 0.0]
        if target_change_at is not None and k == target_change_at:
            ctrl.set_target_bis(45.0)
            c.items.append((keys.case_events(ROOM, "controller1", "controller"), CaseEvent(
                source="controller1", seq=nxt("ev"), stamp_us=stamp + 1, t_s=t - 1, step=k - 1, kind="target-change",
                text="target BIS set to 45 by operator1", value=45.0, detail="target-bis"), ns - 1))
        remi_ng = infused["pump2"][0] * 1000.0 / 20.0 if remifentanil else 0.0
        c.items.append((keys.patient_state(ROOM, "patient1"), PatientState(
            source="patient1", seq=k, stamp_us=stamp + 2, t_s=t, step=k, cp_ug_per_ml=infused["pump1"][0] / 15.0,
            ce_ug_per_ml=infused["pump1"][0] / 20.0, bis_true=_bis(k), cp_remifentanil_ng_per_ml=remi_ng,
            ce_remifentanil_ng_per_ml=0.8 * remi_ng), ns))
        bis = BisMeasurement(source="monitor1", seq=k, stamp_us=stamp + 3, t_s=t, step=k, bis=_bis(k),
                             signal_quality_pct=95.0, valid=True)
        c.items.append((keys.bis(ROOM, "monitor1"), bis, ns))
        cmd = ctrl.step(Observation(t, np.array([bis.bis]), np.array([True]), np.array([delivered["pump1"]])),
                        propofol_pump=True, remifentanil_pump=remi_in)
        up, ur = float(cmd.propofol_mg_per_s[0]), float(cmd.remifentanil_ug_per_s[0])
        rates = dict(zip(("pump1", "pump2"), pump_rates_ml_per_h(up, ur, PROPOFOL, REMI)))
        for pump in ("pump1", "pump2") if remi_in else ("pump1",):
            c.items.append((keys.pump_command(ROOM, pump), PumpCommand(
                source="controller1", seq=nxt(pump + "cmd"), stamp_us=stamp + 4, controller_id="controller1", t_s=t,
                step=k, action="rate", rate_ml_per_h=rates[pump]), ns))
        remi_fields: dict[str, Any] = {"requested_remifentanil_rate_mg_per_s": ur / 1000.0,
                                       "input_remifentanil_delivered_mg_per_s": delivered["pump2"]}
        state = ControllerState(
            source="controller1", seq=k, stamp_us=stamp + 5, t_s=t, step=k, algorithm="miso-pid", mode=cmd.mode,
            target_bis=ctrl.target_bis, requested_rate_mg_per_s=up, input_bis=bis.bis, input_bis_valid=True,
            input_bis_seq=bis.seq, input_delivered_mg_per_s=delivered["pump1"],
            **(remi_fields if remifentanil else {}))
        c.states.append(state)
        c.items.append((keys.controller_state(ROOM, "controller1"), state, ns))
        for pump, lim in (("pump1", PROPOFOL), ("pump2", REMI)) if remi_in else (("pump1", PROPOFOL),):
            rate = rates[pump]
            delivered[pump] = rate * lim.concentration_mg_per_ml / 3600.0
            infused[pump][0] += delivered[pump]
            infused[pump][1] += rate / 3600.0
            c.items.append((keys.pump_status(ROOM, pump), PumpStatus(
                source=pump, seq=nxt(pump), stamp_us=stamp + 6, t_s=t, step=k, state="infusing", rate_ml_per_h=rate,
                delivered_mg_per_s=delivered[pump], infused_ml=infused[pump][1], infused_mg=infused[pump][0],
                remaining_ml=50.0, bolus_remaining_ml=0.0, lease_holder="controller1", alarms=[],
                drug="propofol" if pump == "pump1" else "remifentanil",
                concentration_mg_per_ml=lim.concentration_mg_per_ml), ns))
        if remifentanil and k in remi_lost:
            delivered["pump2"] = 0.0  # (a pump out of the loop delivers nothing the law sees)
    return c


def write(path: Path, c: Case, drop: tuple[str, ...] = ()) -> Path:
    """`c` as the recorder writes it (lockstep: case-time log times), without the keys in `drop`."""
    s = McapSession(RecorderConfig(out=path, clock="sim", case_config=json.dumps({"patient": "13", "room": ROOM})))
    for info in c.infos:
        if info.kind != "controller" or "parameters" in info.detail:
            s.add_metadata(f"device/{info.room}/{info.kind}/{info.source}", device_metadata(info))
    seqs: dict[str, int] = {}
    for key, msg, ns in sorted(c.items, key=lambda x: x[2]):
        if key in drop:
            continue
        seqs[key] = seqs.get(key, -1) + 1
        s.write(key, type(msg).__name__, True, encode(msg), ns, ns, seqs[key])
    s.finish()
    return s.paths[0]


@pytest.fixture(scope="module")
def two_drug_mcap(tmp_path_factory) -> Path:
    return write(tmp_path_factory.mktemp("twodrug") / "two.mcap", two_drug_case())


# ---------------------------------------------------------------------------------------------- info


def test_info_names_each_pumps_drug_and_gives_remifentanil_in_ug(two_drug_mcap):
    s = summarise(load(two_drug_mcap))
    pumps = {p.pump: p for p in s.pumps}
    assert [(p.pump, p.drug) for p in s.pumps] == [("pump1", "propofol"), ("pump2", "remifentanil")]
    remi = [m for k, m, _ in two_drug_case().items if k == keys.pump_status(ROOM, "pump2")]
    assert pumps["pump2"].infused_mg == remi[-1].infused_mg > 0.0  # type: ignore[attr-defined]
    assert pumps["pump2"].statuses == len(remi) == 150
    ug = remi[-1].infused_mg * 1000.0  # type: ignore[attr-defined]
    assert pumps["pump2"].dose_text(WEIGHT_KG) == f"{ug:.0f} ug ({ug / WEIGHT_KG:.2f} ug/kg)"
    assert pumps["pump1"].dose_text().endswith(" mg")
    assert s.doses_mg() == {"propofol": pumps["pump1"].infused_mg, "remifentanil": pumps["pump2"].infused_mg}


def test_the_case_metrics_take_the_propofol_pump_alone(two_drug_mcap, tmp_path):
    """The metrics' dose is propofol's: the same case without its remifentanil pump's statuses scores the same."""
    with_remi = summarise(load(two_drug_mcap)).metrics
    without = summarise(load(write(tmp_path / "p.mcap", two_drug_case(),
                                   drop=(keys.pump_status(ROOM, "pump2"),)))).metrics
    assert with_remi is not None and without is not None
    assert repr(with_remi) == repr(without)  # (NaN where a metric has no value: equal as written)
    assert with_remi.total_dose_mg == pytest.approx(summarise(load(two_drug_mcap)).pumps[0].infused_mg, rel=0.02)


def test_mcps_info_prints_both_pumps_with_their_drugs_and_doses(two_drug_mcap):
    r = subprocess.run([sys.executable, "-m", "mcps", "info", str(two_drug_mcap)], capture_output=True, text=True,
                       timeout=120, env={"COLUMNS": "200", "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert "drugs given" in out
    remi_line = next(line for line in out.splitlines() if "pump2" in line and "ug/mL" in line)
    assert "50 ug/mL" in remi_line and re.search(r"\d+ ug \([\d.]+ ug/kg\)", remi_line)
    prop_line = next(line for line in out.splitlines() if "pump1" in line and "propofol" in line and "mg/mL" in line)
    assert re.search(r"\d+ mg \([\d.]+ mg/kg\)", prop_line)


def test_a_remifentanil_pump_that_leaves_and_restarts_is_recorded_and_its_doses_summed(tmp_path):
    c = two_drug_case(remi_lost=range(90, 100), remi_restart_at=100)
    rec = load(write(tmp_path / "r.mcap", c))
    s = summarise(rec)
    statuses = [m for k, m, _ in c.items if k == keys.pump_status(ROOM, "pump2")]
    before = [m for m in statuses if m.t_s < 90][-1]  # type: ignore[attr-defined]
    (remi,) = [p for p in s.pumps if p.drug == "remifentanil"]
    assert remi.statuses == 140
    assert remi.infused_mg == pytest.approx(before.infused_mg + statuses[-1].infused_mg, rel=1e-12)  # type: ignore[attr-defined]
    pump2 = keys.alive(ROOM, "pump", "pump2")
    assert [(p.t_s, p.event) for p in s.presence if p.key == pump2] == [(0.0, "device-joined"), (90.0, "device-left"),
                                                                        (100.0, "device-joined")]
    strip = build(rec).states[layout.room_lane(layout.LANE_DEVICES, ROOM)]
    assert "absent: pump2 remifentanil" in strip.text  # the strip names the absent pump's drug
    assert audit(rec).verified  # the propofol-alone steps re-computed too


# ---------------------------------------------------------------------------------------------- view


def _values(b: Batch, entity: str) -> np.ndarray:
    s = b.scalars[entity]
    return s.values[np.argsort(s.case_s, kind="stable")]


def test_the_view_gives_remifentanil_panels_of_its_own(two_drug_mcap):
    c = two_drug_case()
    b = build(load(two_drug_mcap))
    remi = [m for k, m, _ in c.items if k == keys.pump_status(ROOM, "pump2")]
    delivered = np.array([m.delivered_mg_per_s for m in remi])  # type: ignore[attr-defined]
    assert np.array_equal(_values(b, "remifentanil/rate_ml_per_h/pump2"),
                          [m.rate_ml_per_h for m in remi])  # type: ignore[attr-defined]
    assert np.allclose(_values(b, "remifentanil/ug_per_kg_per_min/delivered/pump2"),
                       delivered * 1000.0 * 60.0 / WEIGHT_KG, rtol=1e-12)
    assert np.allclose(_values(b, "remifentanil/dose_ug/pump2"),
                       [m.infused_mg * 1000.0 for m in remi], rtol=1e-12)  # type: ignore[attr-defined]
    requested = np.array([s.requested_remifentanil_rate_mg_per_s for s in c.states])
    assert np.allclose(_values(b, "remifentanil/ug_per_kg_per_min/requested/controller1"),
                       requested * 1000.0 * 60.0 / WEIGHT_KG, rtol=1e-12)
    patient = [m for k, m, _ in c.items if k == keys.patient_state(ROOM, "patient1")]
    assert np.array_equal(_values(b, "remifentanil/concentration/ce/patient1"),
                          [m.ce_remifentanil_ng_per_ml for m in patient])  # type: ignore[attr-defined]
    assert len(b.scalars["remifentanil/concentration/cp/patient1"].values) == 150
    # propofol's panels hold the propofol pump alone
    assert not [e for e in b.scalars if e.endswith("/pump2") and not e.startswith("remifentanil/")]
    assert len(b.scalars["infusion/rate_ml_per_h/pump1"].values) == 150
    # numerics and header: each pump with its drug
    last = remi[-1]
    assert b.docs["numerics/remifentanil/pump2"].text[-1] == (
        f"## remi {last.rate_ml_per_h:.1f} mL/h\n\n{last.delivered_mg_per_s * 6e4 / WEIGHT_KG:.3f} ug/kg/min · "  # type: ignore[attr-defined]
        f"{last.infused_mg * 1000:.0f} ug")  # type: ignore[attr-defined]
    assert b.docs["numerics/infusion/pump1"].text[-1].startswith("## propofol ")
    assert b.docs["numerics/ce/patient1"].text[-1].split("\n\n")[1].startswith("remi Ce ")
    header = b.statics[layout.room_lane(layout.HEADER, ROOM)]
    assert "propofol 10 mg/mL (pump1), remifentanil 50 ug/mL (pump2), max 1200/1200 mL/h" in header
    assert layout.has_remifentanil(b.rows())


def test_a_propofol_only_record_has_no_remifentanil_entity_or_panel(tmp_path):
    b = build(load(write(tmp_path / "p.mcap", two_drug_case(remifentanil=False))))
    assert not layout.has_remifentanil([*b.scalars, *b.docs])
    assert "remifentanil" not in b.statics[layout.room_lane(layout.HEADER, ROOM)]
    assert "propofol" not in b.docs["numerics/infusion/pump1"].text[-1]  # the numeric reads as before
    assert "remifentanil" not in b.docs["numerics/ce/patient1"].text[-1]


def _views(c: rrb.Container | rrb.View) -> list[str]:
    if isinstance(c, rrb.View):
        return [str(c.name)]
    return [name for sub in c.contents for name in _views(sub)]


def test_the_blueprint_adds_the_remifentanil_panels_only_for_two_drugs():
    one, two = _views(blueprint().root_container), _views(blueprint(two_drugs=True).root_container)
    assert not [v for v in one if "emifentanil" in v or "Propofol" in v]
    assert sorted(v for v in two if v not in one) == sorted([
        "Propofol infusion mL/h (pump)", "Propofol mg/kg/h · orange: requested", "Propofol cumulative dose mg",
        "Propofol ug/mL: Ce orange, Cp red, model purple, target green", "Remifentanil infusion mL/h (pump)",
        "Remi ug/kg/min · orange: requested", "Remifentanil cumulative dose ug", "Remifentanil ng/mL: Ce violet, Cp red",
        "Remifentanil now"])
    assert sorted(v for v in one if v not in two) == sorted([
        "Infusion mL/h (pump)", "mg/kg/h: delivered blue, requested orange", "Cumulative dose mg",
        "ug/mL — Ce (orange, wide) · model Ce (purple) · Cp (red) · target Ce (green)", "Innovation ug/mL"])


def test_the_live_view_shows_the_same_remifentanil_rows_as_the_converter(two_drug_mcap):
    c = two_drug_case()
    rows = LiveRows(several_rooms=False)
    items: list[tuple[str, bytes | bool, int]] = [(k, encode(m), ns) for k, m, ns in c.items]
    items += [(keys.info(i.room, i.kind, i.source), encode(i), -100) for i in c.infos]
    live = rows.handle(sorted(items, key=lambda x: x[2]))
    offline = build(load(two_drug_mcap))
    remi = sorted(e for e in offline.scalars if e.startswith("remifentanil/"))
    assert remi == sorted(e for e in live.scalars if e.startswith("remifentanil/"))
    for e in remi:
        assert np.array_equal(_values(live, e), _values(offline, e)), e


# ---------------------------------------------------------------------------------------------- report


def test_the_report_shows_the_second_drug(two_drug_mcap, tmp_path):
    case = read_case(load(two_drug_mcap))
    header = dict(case.header)
    assert header["drugs"] == ("propofol 10 mg/mL (pump1, limit 1200 mL/h); "
                               "remifentanil 50 ug/mL (pump2, limit 1200 mL/h)")
    ug = summarise(load(two_drug_mcap)).pumps[1].infused_mg * 1000.0
    assert header["total remifentanil"] == f"{ug:.0f} ug ({ug / WEIGHT_KG:.2f} ug/kg)"
    page = render(case)
    assert "<h2>Drugs given</h2>" in page and "remifentanil 50 ug/mL" in page
    for label in ("remifentanil rate (pump)", "cumulative remifentanil", "remifentanil Ce (simulation)",
                  "requested (controller)", "µg/kg/min"):
        assert label in page, label
    assert case.audit_verified and case.audit_samples == case.audit_states == 150
    no_controller = (keys.controller_state(ROOM, "controller1"), keys.device_config(ROOM, "controller", "controller1"))
    prop = render(read_case(load(write(tmp_path / "p.mcap", two_drug_case(remifentanil=False), drop=no_controller))))
    assert "emifentanil" not in prop and "Drugs given" not in prop


# ---------------------------------------------------------------------------------------------- audit


def test_audit_re_runs_the_two_drug_controller_and_verifies_both_rates(two_drug_mcap):
    res = audit(load(two_drug_mcap))
    assert res.verified, res.describe()
    assert (res.samples, res.states) == (150, 150)


def test_audit_follows_a_recorded_target_change(tmp_path):
    res = audit(load(write(tmp_path / "t.mcap", two_drug_case(target_change_at=80))))
    assert res.verified, res.describe()
    c = two_drug_case(target_change_at=80)
    c.items = [x for x in c.items if not isinstance(x[1], CaseEvent)]  # the change without its event
    res = audit(load(write(tmp_path / "u.mcap", c)))
    assert not res.verified and res.samples == 80 and "t=80.0 s" in res.first_divergence


@pytest.mark.parametrize("what", ["remifentanil command", "remifentanil request", "remifentanil delivery"])
def test_audit_finds_an_altered_remifentanil_rate(tmp_path, what):
    c = two_drug_case()
    k = 60
    for i, (key, msg, ns) in enumerate(c.items):
        if what == "remifentanil command" and isinstance(msg, PumpCommand) and key == keys.pump_command(ROOM, "pump2") \
                and msg.step == k:
            c.items[i] = (key, PumpCommand(**{**_fields(msg), "rate_ml_per_h": msg.rate_ml_per_h + 0.5}), ns)
        elif isinstance(msg, ControllerState) and msg.step == k and what != "remifentanil command":
            field_, delta = (("requested_remifentanil_rate_mg_per_s", 1e-6) if what == "remifentanil request"
                             else ("input_remifentanil_delivered_mg_per_s", 1e-6))
            c.items[i] = (key, ControllerState(**{**_fields(msg), field_: getattr(msg, field_) + delta}), ns)
    res = audit(load(write(tmp_path / "x.mcap", c)))
    assert not res.verified and res.samples == k, res.describe()
    assert "remifentanil" in res.first_divergence and f"t={k:.1f} s" in res.first_divergence


def _fields(m: Message) -> dict:
    return {f: getattr(m, f) for f in m.__struct_fields__}


# ---------------------------------------------------------------------------------------------- a real case


@pytest.fixture(scope="module", params=["miso-pid", "miso-mpc"])
def real_case(request, tmp_path_factory) -> Path:
    """A real two-drug case: `mcps up --controller <law>` (patient, monitor, pump1, pump2, controller, recorder
    as processes on Zenoh), lockstep, 5 minutes with BIS noise; each registered two-drug law."""
    out = tmp_path_factory.mktemp("realtwo")
    r = subprocess.run([sys.executable, "-m", "mcps", "up", "--controller", request.param, "--duration-min", "5",
                        "--noise-seed", "3", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    (path,) = out.glob("*/session.mcap")
    return path


def test_a_real_two_drug_case_reads_whole_in_info_view_report_and_audit(real_case, tmp_path):
    rec = load(real_case)
    s = summarise(rec)
    assert {p.pump: p.drug for p in s.pumps} == {"pump1": "propofol", "pump2": "remifentanil"}
    assert all(p.infused_mg > 0 for p in s.pumps)
    assert not s.gaps and s.complete
    res = audit(rec)
    assert res.verified, res.describe()
    assert res.samples == res.states >= 290
    b = build(rec)
    rows = b.rows()
    for e in ("remifentanil/rate_ml_per_h/pump2", "remifentanil/dose_ug/pump2",
              "remifentanil/ug_per_kg_per_min/delivered/pump2", "remifentanil/ug_per_kg_per_min/requested/controller1",
              "remifentanil/concentration/ce/patient1", "remifentanil/concentration/cp/patient1"):
        assert rows.get(e, 0) >= 290, e
    if shutil.which("chromium") is None:
        pytest.skip("chromium is not installed")
    html = tmp_path / "two.html"
    html.write_text(render(read_case(rec)), encoding="utf-8")
    dom = subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", f"--user-data-dir={tmp_path / 'c'}",
                          "--dump-dom", html.as_uri()], capture_output=True, text=True, timeout=120).stdout
    assert "Drugs given" in dom and "pump2" in dom and "remifentanil 50 ug/mL" in dom
    assert re.search(r"total remifentanil</td><td>\d+ ug", dom)
    assert f"verified</span>: {res.samples} of {res.states}" in dom


# ---------------------------------------------------------------------------------------------- files: the blueprint


def _blueprint_text(rrd: Path) -> list[str]:
    """The text of every blueprint the .rrd holds, in the order they were sent."""
    rd = RrdReader(rrd)
    out = []
    for bp in rd.blueprints():
        out.append(" ".join(str(col.to_pylist()) for c in rd.stream(store=bp) for col in c.to_record_batch().columns
                            if not (pa.types.is_timestamp(col.type) or pa.types.is_duration(col.type))))
    return out


def test_the_converted_file_has_the_remifentanil_panels_only_for_two_drugs(two_drug_mcap, tmp_path):
    convert(two_drug_mcap, tmp_path / "two.rrd")
    (two,) = _blueprint_text(tmp_path / "two.rrd")
    assert "Remifentanil infusion mL/h (pump)" in two and "Propofol cumulative dose mg" in two
    convert(write(tmp_path / "p.mcap", two_drug_case(remifentanil=False)), tmp_path / "one.rrd")
    (one,) = _blueprint_text(tmp_path / "one.rrd")
    assert "emifentanil" not in one and "Cumulative dose mg" in one and "Innovation ug/mL" in one


def test_the_live_view_adds_the_remifentanil_panels_when_a_remifentanil_pump_reports(tmp_path):
    """A real Zenoh session: propofol statuses first (the propofol-only display), then the remifentanil pump's:
    the view sends the two-drug blueprint once and plots the remifentanil rate."""
    port = free_port()
    out = tmp_path / "live.rrd"
    view = LiveView(LiveViewConfig(room=ROOM, net=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",)), save=out))
    session = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))
    statuses = {k: [m for key, m, _ in two_drug_case(n=6).items if key == keys.pump_status(ROOM, k)]
                for k in ("pump1", "pump2")}
    try:
        pubs = {k: session.declare_publisher(keys.pump_status(ROOM, k)) for k in statuses}
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()),  # type: ignore[attr-defined]
                 20, "the view's subscriber")
        for m in statuses["pump1"]:
            pubs["pump1"].put(encode(m))
        wait_for(lambda: view.drain() >= 0 and view.rows.received == 6, 20, "the propofol statuses")
        assert not view.two_drugs
        for m in statuses["pump2"]:
            pubs["pump2"].put(encode(m))
        wait_for(lambda: view.drain() >= 0 and view.rows.received == 12, 20, "the remifentanil statuses")
        assert view.two_drugs
    finally:
        try:
            view.close()
        finally:
            session.close()
    sent = _blueprint_text(out)  # the propofol-only display the view opened with, and the two-drug one after it
    assert len(sent) == 2 and sorted("Remifentanil infusion mL/h (pump)" in t for t in sent) == [False, True]
    rows = [c for c in RrdReader(out).stream() if c.entity_path == "/remifentanil/rate_ml_per_h/pump2"
            and not c.is_static]
    assert sum(c.num_rows for c in rows) == 6


# ---------------------------------------------------------------------------------------------- the recorder


def test_the_recorder_writes_the_second_pump_with_its_gaps_and_presence(hub, tmp_path):
    """A real recorder on Zenoh: both pumps' statuses get channels of their own; a status of the remifentanil
    pump lost is a gap on its key, its leaving a presence change; `mcps info`'s summary names both."""
    out = tmp_path / "pumps.mcap"
    port, session = hub
    statuses = {k: [m for key, m, _ in two_drug_case(n=6).items if key == keys.pump_status(ROOM, k)]
                for k in ("pump1", "pump2")}

    def pumps_present(r: Recorder) -> int:
        return sum(1 for d in r.present if d[1] == "pump")
    with Recorder(RecorderConfig(out, room=ROOM, net=ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",),
                                                                  listen=("tcp/127.0.0.1:0",)))) as r:
        tokens = {k: session.liveliness().declare_token(keys.alive(ROOM, "pump", k)) for k in statuses}
        wait_for(lambda: r.drain() >= 0 and pumps_present(r) == 2, 20, "both pumps present")
        pubs = {k: session.declare_publisher(keys.pump_status(ROOM, k)) for k in statuses}
        wait_for(lambda: all(p.matching_status.matching for p in pubs.values()),
                 20, "the recorder's subscriber")
        for k, msgs in statuses.items():
            for m in msgs:
                if not (k == "pump2" and m.seq in (2, 3)):  # two of pump2's statuses lost
                    pubs[k].put(encode(m))
        tokens["pump2"].undeclare()
        wait_for(lambda: r.drain() >= 0 and r.counts["messages"] >= 10 and pumps_present(r) == 1, 20,
                 "every status")
    rec = load(out)
    s = summarise(rec)
    topics = {t: n for t, _, n, _ in s.channels}
    assert topics[keys.pump_status(ROOM, "pump1")] == 6 and topics[keys.pump_status(ROOM, "pump2")] == 4
    assert [(g.key, g.missing) for g in s.gaps] == [(keys.pump_status(ROOM, "pump2"), 2)]
    assert [p.event for p in s.presence if p.key == keys.alive(ROOM, "pump", "pump2")] == ["device-joined",
                                                                                          "device-left"]
    assert [(p.pump, p.drug, p.statuses) for p in s.pumps] == [("pump1", "propofol", 6), ("pump2", "remifentanil", 4)]


def test_the_alarm_lane_says_which_drug_an_alarm_is_about(tmp_path):
    c = two_drug_case(n=70)
    lost = Alarm(source="controller1", seq=0, stamp_us=STAMP0_US, t_s=30.0, alarm_id="controller1.pump-absent-remifentanil",
                 priority="medium", condition="pump-absent", text="remifentanil pump pump2 disappeared: propofol alone")
    occluded = Alarm(source="pump2", seq=0, stamp_us=STAMP0_US, t_s=50.0, alarm_id="pump2.occlusion", priority="high",
                     condition="occlusion", text="occlusion: no flow")
    c.items += [(keys.alarm(ROOM, "controller", "controller1"), lost, 30_000_000_000),
                (keys.alarm(ROOM, "pump", "pump2"), occluded, 50_000_000_000)]
    b = build(load(write(tmp_path / "a.mcap", c)))
    style = b.styles[layout.room_lane(layout.LANE_ALARMS, ROOM)]
    assert isinstance(style, LaneStyle)
    assert set(style.labels) == {"pump-absent remifentanil", "occlusion (pump2 remifentanil) +1"}
    one = two_drug_case(n=70, remifentanil=False)
    one.items.append((keys.alarm(ROOM, "controller", "controller1"), lost, 30_000_000_000))
    style = build(load(write(tmp_path / "b.mcap", one))).styles[layout.room_lane(layout.LANE_ALARMS, ROOM)]
    assert isinstance(style, LaneStyle) and style.labels == ("pump-absent",)  # propofol alone: as before
