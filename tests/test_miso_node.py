"""The two-drug controller node's pure parts (controller.miso_node): which pump delivers which drug and which is
refused, the lockstep pairing of both pumps' deliveries, the mL/h it commands, the law built with the pumps'
limits; and the in-process two-drug case through both pump cores."""
from __future__ import annotations

from typing import Literal

import numpy as np
import pytest

from controller.discovery import LoopNeeds
from controller.miso_node import (
    EXPECTED_MG_PER_ML,
    MisoNodeConfig,
    MisoNodeError,
    MisoPairing,
    PumpLimits,
    PumpRoutes,
    limits_parameters,
    patient_parameters,
    pump_lost,
    pump_rates_ml_per_h,
)
from controller.miso_pid import MisoPID
from controller.pairing import WINDOW_STEPS, Arrival
from mcps.core.messages import BisMeasurement, DeviceInfo, schema_versions
from mcps.core.pkpd import mg_per_s_to_ml_per_h

NEEDS = LoopNeeds(clock="sim", dt_s=1.0)


def pump(dev: str, drug: str, conc: float, clock: Literal["wall", "sim"] = "sim",
         max_rate: float = 1200.0) -> DeviceInfo:
    return DeviceInfo(source=dev, seq=0, stamp_us=1, kind="pump", room="or1", software_version="test", clock=clock,
                      dt_s=1.0, schema_versions=schema_versions(), drug=drug, concentration_mg_per_ml=conc,
                      max_rate_ml_per_h=max_rate, max_bolus_ml=10.0)


def bis(step: int) -> BisMeasurement:
    return BisMeasurement(source="monitor1", seq=step, stamp_us=1, t_s=float(step), step=step, bis=50.0,
                          signal_quality_pct=100.0, valid=True)


def test_pumps_are_told_apart_by_their_drug_whatever_their_ids():
    r = PumpRoutes()
    for dev in ("pumpA", "pumpB"):
        r.presence(dev, f"k/{dev}", True)
    assert r.candidates() == ["pumpA", "pumpB"]
    assert r.offer(pump("pumpA", "remifentanil", 0.05), NEEDS).drug == "remifentanil"
    assert r.offer(pump("pumpB", "propofol", 10.0), NEEDS).drug == "propofol"
    assert (r.source("propofol"), r.source("remifentanil")) == ("pumpB", "pumpA")
    assert r.drug_of("pumpA") == "remifentanil" and r.drug_of("other") == ""
    assert r.candidates() == []


@pytest.mark.parametrize("info, words", [
    (pump("pump2", "remifentanil", 0.5), ["pump2", "remifentanil at 0.5 mg/mL", "expects remifentanil at 0.05 mg/mL"]),
    (pump("pump1", "propofol", 20.0), ["pump1", "propofol at 20 mg/mL", "expects propofol at 10 mg/mL"]),
    (pump("pump3", "ketamine", 10.0), ["pump3", "'ketamine'", "propofol 10 mg/mL", "remifentanil 0.05 mg/mL"]),
    (pump("pump2", "remifentanil", 0.05, clock="wall"), ["pump2", "clock wall"]),
])
def test_a_pump_of_another_drug_or_concentration_is_refused_with_a_reason_naming_it(info, words):
    r = PumpRoutes()
    r.presence(info.source, "k", True)
    offer = r.offer(info, NEEDS)
    assert not offer.drug and all(w in offer.refusal for w in words), offer.refusal
    assert r.rejected == {info.source: offer.refusal} and r.candidates() == []
    r.presence(info.source, "k", False)  # forgotten when it leaves: a corrected pump is offered afresh
    assert r.rejected == {}


def test_a_pump_configured_for_one_drug_that_announces_the_other_is_refused():
    r = PumpRoutes({"propofol": "pump1", "remifentanil": "pump2"})
    for dev in ("pump1", "pump2", "pump9"):
        r.presence(dev, "k", True)
    assert r.candidates() == ["pump1", "pump2"]  # both configured: no other pump is a candidate
    offer = r.offer(pump("pump2", "propofol", 10.0), NEEDS)
    assert "configured as the remifentanil pump but announces 'propofol'" in offer.refusal
    assert r.offer(pump("pump1", "propofol", 10.0), NEEDS).drug == "propofol"


def test_a_second_pump_of_a_drug_does_not_take_the_first_ones_place_and_a_lost_pump_frees_it():
    r = PumpRoutes()
    r.presence("pump1", "k1", True)
    r.presence("pump3", "k3", True)
    assert r.offer(pump("pump1", "propofol", 10.0), NEEDS).drug == "propofol"
    assert r.offer(pump("pump3", "propofol", 10.0), NEEDS) == type(r.offer(pump("pump3", "propofol", 10.0), NEEDS))(
        "pump3")
    assert r.source("propofol") == "pump1"
    assert r.presence("pump1", "k1", False) == "propofol" and r.source("propofol") is None
    assert r.presence("pump3", "k3", False) == ""  # not a selected pump


def test_one_pump_id_per_drug():
    with pytest.raises(MisoNodeError, match="one pump id per drug"):
        PumpRoutes({"propofol": "pump1", "remifentanil": "pump1"})
    with pytest.raises(MisoNodeError):
        PumpRoutes({"ketamine": "pump3"})


def test_lockstep_step_waits_for_the_bis_and_every_present_pumps_delivery_of_the_step_before():
    p = MisoPairing()
    both = ("propofol", "remifentanil")
    assert p.on_bis(bis(0)) is Arrival.NEW
    [(m, got)] = list(p.ready(both))
    assert m.step == 0 and got == {"propofol": 0.0, "remifentanil": 0.0}
    p.on_bis(bis(1))
    p.on_delivery("propofol", 0, 0.5)
    assert list(p.ready(both)) == []  # the remifentanil delivery of step 0 is missing
    p.on_delivery("remifentanil", 0, 0.002)
    [(m, got)] = list(p.ready(both))
    assert m.step == 1 and got == {"propofol": 0.5, "remifentanil": 0.002}
    # the remifentanil pump lost: it is no longer waited for, its delivery counts as none
    p.on_bis(bis(2))
    p.on_delivery("propofol", 1, 0.4)
    [(m, got)] = list(p.ready(("propofol",)))
    assert m.step == 2 and got == {"propofol": 0.4, "remifentanil": 0.0}
    assert p.on_bis(bis(2)) is Arrival.RESENT and p.on_bis(bis(0)) is Arrival.STALE
    assert p.on_bis(bis(3 + WINDOW_STEPS + 1)) is Arrival.AHEAD
    assert p.on_delivery("propofol", 3 + WINDOW_STEPS + 1, 1.0) is Arrival.AHEAD
    assert p.on_delivery("remifentanil", 0, 1.0) is Arrival.STALE


def test_decided_deliveries_are_not_kept():
    p = MisoPairing()
    for k in range(50):
        p.on_bis(bis(k))
        assert len(list(p.ready(("propofol", "remifentanil")))) == 1
        p.on_delivery("propofol", k, 0.1)
        p.on_delivery("remifentanil", k, 0.1)
    assert all(len(d) <= 1 for d in p.delivered.values())


def test_commanded_rates_are_mg_per_s_at_each_pumps_concentration_and_never_above_its_maximum():
    prop, remi = PumpLimits(10.0, 1200.0), PumpLimits(0.05, 100.0)
    ml_p, ml_r = pump_rates_ml_per_h(0.5, 1.0, prop, remi)
    assert ml_p == float(mg_per_s_to_ml_per_h(0.5, 10.0)) == 180.0
    assert ml_r == float(mg_per_s_to_ml_per_h(1.0 / 1000.0, 0.05)) and ml_r == pytest.approx(72.0)
    assert pump_rates_ml_per_h(5.0, 50.0, prop, remi) == (1200.0, 100.0)
    assert remi.max_rate_mg_per_s == pytest.approx(100.0 * 0.05 / 3600.0)


def test_the_law_is_built_with_both_pumps_limits():
    got = limits_parameters(MisoPID, PumpLimits(10.0, 1200.0), PumpLimits(0.05, 300.0))
    assert got == {"propofol_max_ml_per_h": 1200.0, "remifentanil_max_ml_per_h": 300.0,
                   "propofol_concentration_mg_per_ml": 10.0, "remifentanil_concentration_ug_per_ml": 50.0}
    ctrl = MisoPID(1, 1.0, **got)
    assert ctrl.ur_max_ug_per_s == pytest.approx(300.0 * 50.0 / 3600.0)
    assert EXPECTED_MG_PER_ML == {"propofol": 10.0, "remifentanil": 0.05}

    class Narrow:
        def __init__(self, n: int, dt_s: float, *, propofol_max_ml_per_h: float = 1.0) -> None: ...

    assert limits_parameters(Narrow, PumpLimits(10.0, 600.0), PumpLimits(0.05, 300.0)) == {
        "propofol_max_ml_per_h": 600.0}


def test_a_model_based_law_is_given_the_patients_demographics_and_a_pid_none():
    from controller.miso_mpc import MisoMPC
    from devices.patient.model import patient_by_id
    t = patient_by_id(13)
    assert patient_parameters(MisoPID, [t]) == {}
    assert patient_parameters(MisoMPC, [t]) == {"demographics": ((t.age_yr, t.weight_kg, t.height_cm, t.sex),)}
    MisoNodeConfig(algorithm="miso-mpc")  # checked on a placeholder patient before its record is known


def test_lost_pump_alarms():
    p, r = pump_lost("propofol", "pump1", "disappeared"), pump_lost("remifentanil", "pump2", "disappeared")
    assert (p.priority, p.suffix, p.active) == ("high", ".pump-absent-propofol", True)
    assert "remifentanil stopped" in p.text and "pump1" in p.text
    assert (r.priority, r.suffix) == ("medium", ".pump-absent-remifentanil") and "propofol alone" in r.text
    back = pump_lost("remifentanil", "pump2", "", False)
    assert not back.active and back.suffix == r.suffix


def test_config_refuses_an_unknown_law_or_bad_parameters_before_any_network():
    with pytest.raises(MisoNodeError, match="unknown two-drug law 'pid'"):
        MisoNodeConfig(algorithm="pid")
    with pytest.raises(Exception, match="target BIS"):
        MisoNodeConfig(params={"target_bis": 120.0})


def test_in_process_case_through_pump_cores_delivers_what_the_pumps_deliver():
    from devices.pump.library import DRUG_LIBRARY
    from mcps.app.twodrug_sim import TwoDrugCase, run_twodrug_case
    plain = run_twodrug_case(TwoDrugCase(duration_s=600.0))
    pumped = run_twodrug_case(TwoDrugCase(duration_s=600.0, pumps=True))
    remi = DRUG_LIBRARY["remifentanil"]
    # delivered through the pumps: within a rounding of the law's rates, never above the remifentanil pump's limit
    assert np.max(pumped.remifentanil_ug_per_s) <= remi.max_rate_mg_per_s * 1000.0 * (1 + 1e-12)
    assert np.max(pumped.propofol_mg_per_s) > 0 and np.max(pumped.remifentanil_ug_per_s) > 0
    assert pumped.bis_observed[-1, 0] == pytest.approx(50.0, abs=5.0)
    assert plain.bis_observed.shape == pumped.bis_observed.shape
