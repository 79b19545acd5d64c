"""The MISO EKF-MPC core (controller/miso_mpc.py): parameters and state round trips, the pump-loss and invalid-BIS
rules, the pumps' limits, and closed-loop two-drug cases on the seed paper's Table 1 patients (in process)."""
from __future__ import annotations

import msgspec
import numpy as np
import pytest

from controller.base import Observation, encode_state
from controller.miso import MISO_CONTROLLERS, make_miso
from controller.miso_mpc import MisoMPC, MisoMpcError, MisoMpcState, demographics_of
from controller.miso_pid import MisoPID
from devices.patient.model import DEFAULT_PATIENT_ID, patient_by_id
from mcps.app.twodrug_sim import TwoDrugCase, TwoDrugResult, run_twodrug_case
from mcps.core.errors import McpsError
from mcps.core.messages import Modes
from mcps.core.twodrug import TwoDrugBatch

IDS = tuple(range(1, 14))
DEM = demographics_of([patient_by_id(i) for i in IDS])
DEM13 = demographics_of([patient_by_id(DEFAULT_PATIENT_ID)])


def _case(ids: tuple[int, ...] = IDS, **kw) -> TwoDrugResult:
    params = {"demographics": demographics_of([patient_by_id(i) for i in ids]), **kw.pop("controller_params", {})}
    return run_twodrug_case(TwoDrugCase(ids, kw.pop("duration_s", 1800.0), controller="miso-mpc",
                                        controller_params=params, **kw))


@pytest.fixture(scope="module")
def nominal() -> TwoDrugResult:
    return _case()


@pytest.fixture(scope="module")
def pid_nominal() -> TwoDrugResult:
    return run_twodrug_case(TwoDrugCase(IDS, 1800.0))


def _obs(t: float, bis: float | np.ndarray, delivered: float | np.ndarray = 0.0, valid: bool = True) -> Observation:
    return Observation(t, np.atleast_1d(np.asarray(bis, dtype=float)), np.atleast_1d(np.asarray(valid)),
                       np.atleast_1d(np.asarray(delivered, dtype=float)))


def test_registered_and_built_by_name():
    assert MISO_CONTROLLERS["miso-mpc"] is MisoMPC
    c = make_miso("miso-mpc", 1, 1.0, target_bis=45.0, demographics=DEM13)
    assert isinstance(c, MisoMPC) and c.target_bis == 45.0


def test_parameters_rebuild_an_equal_controller_through_json():
    c = MisoMPC(13, 1.0, demographics=DEM, ratio_ug_per_mg=1.5, rate_weight=2e4, remifentanil_max_ml_per_h=600.0)
    p = c.parameters()
    assert p["demographics"] == DEM and p["ratio_ug_per_mg"] == 1.5 and p["rate_weight"] == 2e4
    wire = msgspec.json.decode(msgspec.json.encode(p))  # as a network peer would carry them (lists, not tuples)
    again = MisoMPC(13, 1.0, **wire)
    assert again.parameters() == p
    c.set_target_bis(45.0)
    assert c.parameters()["target_bis"] == 45.0 and MisoMPC(13, 1.0, **c.parameters()).target_bis == 45.0


@pytest.mark.parametrize(("kw", "said"), [
    ({}, "the patients' demographics are needed"),
    ({"demographics": DEM13 * 2}, "one demographics row per patient (1)"),
    ({"demographics": ((40.0, 70.0, 170.0),)}, "demographics must be (age_yr, weight_kg, height_cm, sex) rows"),
    ({"demographics": ((40.0, 70.0, 170.0, "X"),)}, "sex"),
    ({"demographics": DEM13, "ratio_ug_per_mg": 0.0}, "ratio_ug_per_mg must be positive"),
    ({"demographics": DEM13, "target_bis": 100.0}, "the target BIS must be in (0, 100)"),
    ({"demographics": DEM13, "block_s": 400.0}, "horizons need"),
    ({"demographics": DEM13, "remifentanil_max_ml_per_h": -1.0}, "remifentanil_max_ml_per_h must be positive"),
    ({"demographics": DEM13, "iterations": 0}, "iterations must be an integer >= 1"),
    ({"demographics": DEM13, "remifentanil_model": "nope"}, "unknown remifentanil PK model"),
])
def test_bad_parameters_are_refused_with_a_message(kw, said):
    with pytest.raises(McpsError) as e:
        MisoMPC(1, 1.0, **kw)
    assert said in str(e.value)


def test_no_drug_before_the_first_valid_bis():
    c = MisoMPC(1, 1.0, demographics=DEM13)
    cmd = c.step(_obs(0.0, 0.0, valid=False))
    assert (cmd.propofol_mg_per_s[0], cmd.remifentanil_ug_per_s[0], cmd.mode) == (0.0, 0.0, Modes.WAITING_FOR_BIS)
    assert c.export_state() is None
    cmd = c.step(_obs(1.0, 95.0))
    assert cmd.mode == Modes.CLOSED_LOOP and cmd.propofol_mg_per_s[0] > 0.0 and cmd.loop == ("miso",)


def test_induction_within_4_min_no_undershoot_below_45_and_on_target_for_every_patient(nominal, pid_nominal):
    """Noise-free, the 13 Table 1 patients: measured worst TT 2.3 min, worst nadir 49.8, worst final error 0.05
    (asserted 4 min, 45 and 1 BIS); the mean IAE is under half miso-pid's (58 vs 126 BIS min)."""
    m = nominal.metrics()
    assert max(x.tt_min for x in m) < 4.0
    assert nominal.bis_observed.min() >= 45.0
    last = nominal.t_s >= nominal.t_s[-1] - 60.0
    assert np.abs(nominal.bis_observed[last] - 50.0).max() < 1.0
    iae = np.mean([x.iae_bis_min for x in m])
    assert iae < 0.6 * np.mean([x.iae_bis_min for x in pid_nominal.metrics()])


def test_remifentanil_runs_at_the_ratio(nominal):
    np.testing.assert_array_equal(nominal.remifentanil_ug_per_s, 2.0 * nominal.propofol_mg_per_s)
    assert {lp for row in nominal.loop for lp in row} == {"miso"}


def test_the_step_disturbance_is_rejected_under_noise():
    """BIS noise std 3 (seed 1) and +10 BIS from minute 10 to 20: the observed BIS (drug effect + step, no noise)
    is back within 5 of the target within 5 min of the step's start for every patient and never below 38 after the
    induction (measured 39.96 at the step's end, the BIS falling by 10 at once from a settled 50)."""
    r = _case(noise_seed=1, disturbance="step")
    obs, t = r.bis_observed, r.t_s
    after = (t >= 900.0) & (t < 1200.0)
    assert np.abs(obs[after] - 50.0).max() < 5.0
    assert obs[t >= 300.0].min() > 38.0
    # the same noise without the step: the step is met by more propofol (and remifentanil) for every patient
    calm = _case(noise_seed=1)
    step = (t >= 600.0) & (t < 1200.0)
    assert (r.propofol_mg_per_s[step].mean(axis=0) > 1.1 * calm.propofol_mg_per_s[step].mean(axis=0)).all()
    assert (r.remifentanil_ug_per_s[step].mean(axis=0) > 1.1 * calm.remifentanil_ug_per_s[step].mean(axis=0)).all()


def test_remifentanil_pump_lost_propofol_goes_on_alone_and_rises():
    r = _case(remifentanil_pump_lost_at_s=900.0)
    t = r.t_s
    lost = t >= 900.0
    assert (r.remifentanil_ug_per_s[lost] == 0.0).all() and (r.remifentanil_ug_per_s[~lost][-1] > 0).all()
    assert {row[0] for row, k in zip(r.loop, lost) if k} == {"propofol-alone"}
    # replanned at once from the last rate: propofol steps up a little (measured at most 0.054 mg/s, 19 mL/h),
    # never down, and goes on rising as remifentanil's effect ebbs
    k = int(np.argmax(lost))
    jump = r.propofol_mg_per_s[k] - r.propofol_mg_per_s[k - 1]
    assert (jump >= 0.0).all() and jump.max() < 0.1
    # propofol takes remifentanil's share: more of it in the last 10 min than in the 5 before the loss (measured
    # 1.4-2.5 times as much)
    assert (r.propofol_mg_per_s[t >= 1200.0].mean(axis=0) > r.propofol_mg_per_s[(t >= 600) & (t < 900)].mean(axis=0)).all()
    assert r.bis_observed[t >= 1200.0].min() > 45.0 and r.bis_observed[t >= 1500.0].max() < 55.0


def test_propofol_pump_lost_both_stop_waiting_for_devices_and_resume():
    c = MisoMPC(1, 1.0, demographics=DEM13)
    batch = TwoDrugBatch((patient_by_id(DEFAULT_PATIENT_ID),), 1.0)
    up = np.zeros(1)
    last = None
    for k in range(900):
        present = not (600 <= k < 700)
        cmd = c.step(_obs(float(k), batch.bis(), up), propofol_pump=present)
        if k == 599:
            last = float(cmd.propofol_mg_per_s[0])
        if not present:
            assert (cmd.propofol_mg_per_s[0], cmd.remifentanil_ug_per_s[0]) == (0.0, 0.0)
            assert cmd.mode == Modes.WAITING_FOR_DEVICES and cmd.loop == ("stopped",)
            assert float(c.last_rate[0]) == last  # the rate last asked for, kept for the return
        elif k == 700:
            assert cmd.mode == Modes.CLOSED_LOOP and cmd.loop == ("miso",) and cmd.propofol_mg_per_s[0] > 0.0
        up = cmd.propofol_mg_per_s if present else np.zeros(1)
        batch.step(up, cmd.remifentanil_ug_per_s)
    assert last is not None and last > 0.0
    st = c.export_state()
    assert st is not None and st.loop == "miso"


def test_invalid_bis_plans_on_the_model_in_fallback():
    c = MisoMPC(1, 1.0, demographics=DEM13)
    batch = TwoDrugBatch((patient_by_id(DEFAULT_PATIENT_ID),), 1.0)
    up = np.zeros(1)
    for k in range(400):
        cmd = c.step(_obs(float(k), batch.bis(), up))
        up = cmd.propofol_mg_per_s
        batch.step(up, cmd.remifentanil_ug_per_s)
    z, p = c.z.copy(), c.p.copy()
    cmd = c.step(_obs(400.0, 0.0, up, valid=False))
    assert cmd.mode == Modes.FALLBACK and cmd.propofol_mg_per_s[0] > 0.0
    assert cmd.remifentanil_ug_per_s[0] == 2.0 * cmd.propofol_mg_per_s[0]
    # only predicted: the estimate's parameters unchanged, their variance grown
    np.testing.assert_array_equal(c.z[0, 1:], z[0, 1:])
    assert c.p[0, 2, 2] > p[0, 2, 2]


def test_rates_never_exceed_the_pumps_and_the_ratio_breaks_at_the_remifentanil_limit():
    """Pumps of 200 mL/h propofol (0.556 mg/s) and 20 mL/h remifentanil (0.278 ug/s, a quarter of the ratio's
    need at the propofol limit): both are reached during induction and never exceeded."""
    r = _case(ids=(1, 13), duration_s=900.0, controller_params={
        "propofol_max_ml_per_h": 200.0, "remifentanil_max_ml_per_h": 20.0})
    up_max, ur_max = 200.0 * 10.0 / 3600.0, 20.0 * 50.0 / 3600.0
    assert r.propofol_mg_per_s.max() == pytest.approx(up_max, rel=1e-12) and r.propofol_mg_per_s.max() <= up_max
    assert r.remifentanil_ug_per_s.max() == pytest.approx(ur_max, rel=1e-12) and r.remifentanil_ug_per_s.max() <= ur_max
    np.testing.assert_array_equal(r.remifentanil_ug_per_s, np.minimum(2.0 * r.propofol_mg_per_s, ur_max))
    assert (r.remifentanil_ug_per_s < 2.0 * r.propofol_mg_per_s).any()
    assert r.propofol_mg_per_s.min() >= 0.0


def test_state_round_trips_and_a_standby_goes_on_identically():
    c = MisoMPC(1, 1.0, demographics=DEM13)
    batch = TwoDrugBatch((patient_by_id(DEFAULT_PATIENT_ID),), 1.0)
    up, ur = np.zeros(1), np.zeros(1)
    for k in range(250):
        cmd = c.step(_obs(float(k), batch.bis(), up))
        up, ur = cmd.propofol_mg_per_s, cmd.remifentanil_ug_per_s
        batch.step(up, ur)
    st = c.export_state()
    assert isinstance(st, MisoMpcState)
    obj, tag = encode_state(st)
    assert tag == "miso-mpc/1"
    standby = MisoMPC(1, 1.0, **c.parameters())
    standby.import_state(msgspec.convert(msgspec.json.decode(msgspec.json.encode(obj)), MisoMpcState))
    assert standby.export_state() == st
    for k in range(250, 700):
        y = batch.bis()
        a = c.step(_obs(float(k), y, up), remifentanil_pump=k < 500)
        b = standby.step(_obs(float(k), y, up), remifentanil_pump=k < 500)
        assert (a.propofol_mg_per_s[0], a.remifentanil_ug_per_s[0], a.loop, a.mode) == \
            (b.propofol_mg_per_s[0], b.remifentanil_ug_per_s[0], b.loop, b.mode)
        up = a.propofol_mg_per_s
        batch.step(up, a.remifentanil_ug_per_s)
    with pytest.raises(MisoMpcError, match="a state of another algorithm"):
        standby.import_state(MisoPID(1, 1.0).export_state())
    with pytest.raises(MisoMpcError, match="one patient's"):
        MisoMPC(2, 1.0, demographics=DEM13 * 2).import_state(st)


def test_the_remifentanil_delivered_drives_the_model_when_given():
    """Given the remifentanil the pump delivered, equal to what was asked, the loop is the same bit for bit; given
    none of it (a pump that did not infuse), the model knows less remifentanil and plans more propofol."""
    def run(mode: str) -> tuple[np.ndarray, MisoMPC]:
        c = MisoMPC(1, 1.0, demographics=DEM13)
        batch = TwoDrugBatch((patient_by_id(DEFAULT_PATIENT_ID),), 1.0)
        up, ur, out = np.zeros(1), np.zeros(1), []
        for k in range(300):
            given = {"asked": None, "same": ur, "none": np.zeros(1)}[mode]
            cmd = c.step(_obs(float(k), batch.bis(), up), remifentanil_delivered_ug_per_s=given)
            up, ur = cmd.propofol_mg_per_s, cmd.remifentanil_ug_per_s
            batch.step(up, ur)
            out.append(float(up[0]))
        return np.array(out), c
    asked, c_asked = run("asked")
    np.testing.assert_array_equal(asked, run("same")[0])
    none, c_none = run("none")
    assert (c_none.xr == 0.0).all() and c_asked.xr[0, 3] > 0.0
    # the second and third decisions (s 15-44), before the estimator has learnt the surplus effect
    assert (none[15:45] > asked[15:45]).all()


def test_a_batch_gives_each_patient_its_own_numbers(nominal):
    one = _case(ids=(7,))
    np.testing.assert_array_equal(one.propofol_mg_per_s[:, 0], nominal.propofol_mg_per_s[:, 6])
    np.testing.assert_array_equal(one.bis_observed[:, 0], nominal.bis_observed[:, 6])
