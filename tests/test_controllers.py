"""Controllers on the in-process loop: induction, maintenance, disturbance rejection, plug-in registry."""
from __future__ import annotations

import numpy as np
import pytest

from controller.base import ControllerError, ControllerSetup, Modes, Observation, UnknownController, available, create
from controller.filters import SecondOrderLowPass
from devices.patient.model import patient_by_id
from mcps.app.sim import CaseConfig, run_case

ALL = tuple(range(1, 14))


@pytest.fixture(scope="module")
def nominal():
    r = run_case(CaseConfig(patient_ids=ALL, duration_s=1200.0))
    return r, r.metrics()


@pytest.fixture(scope="module")
def noisy_step():
    return run_case(CaseConfig(patient_ids=ALL, duration_s=1800.0, noise_seed=1, disturbance="step"))


def test_seed_controller_induces_within_4_min(nominal):
    _, m = nominal
    assert all(x.tt_min < 4.0 for x in m), [x.tt_min for x in m]


def test_seed_controller_has_no_undershoot_below_45(nominal):
    # Holds for all 13 thanks to the induction-scheduled F2 (controller.model_based docstring).
    _, m = nominal
    assert all(x.nadir_bis >= 45.0 for x in m), [round(x.nadir_bis, 2) for x in m]


def test_seed_controller_steady_state_error_below_half_a_bis_by_minute_20(nominal):
    r, m = nominal
    assert all(x.ss_error_bis < 0.5 for x in m)
    assert np.abs(r.bis_true[-60:] - 50.0).max() < 0.5


def test_without_induction_schedule_patient_9_undershoots():
    # the paper's plain architecture: the refinement is what keeps patient 9 above 45
    r = run_case(CaseConfig(patient_ids=(9,), duration_s=600.0, controller_params={"tf2_induction_s": None}))
    assert r.metrics()[0].nadir_bis < 45.0


def test_noise_and_step_disturbance_are_rejected(noisy_step):
    r = noisy_step
    maint = r.t_s >= 300.0
    in_band = ((r.bis_observed[maint] >= 40) & (r.bis_observed[maint] <= 60)).mean(axis=0)
    assert in_band.min() >= 0.9, in_band
    # the +10 step is answered with more drug (higher Ce), and after it the BIS returns to 50
    during = (r.t_s >= 15 * 60) & (r.t_s < 20 * 60)
    before = (r.t_s >= 7 * 60) & (r.t_s < 10 * 60)
    assert (r.ce_ug_per_ml[during].mean(axis=0) > r.ce_ug_per_ml[before].mean(axis=0) + 0.2).all()
    last = r.t_s >= r.t_s[-1] - 240.0
    assert np.abs(r.bis_observed[last].mean(axis=0) - 50.0).max() < 1.5


def test_same_seed_same_result_bit_for_bit(noisy_step):
    again = run_case(CaseConfig(patient_ids=ALL, duration_s=1800.0, noise_seed=1, disturbance="step"))
    assert np.array_equal(again.bis_measured, noisy_step.bis_measured)
    assert np.array_equal(again.rate_mg_per_s, noisy_step.rate_mg_per_s)
    other = run_case(CaseConfig(patient_ids=ALL, duration_s=1800.0, noise_seed=2, disturbance="step"))
    assert not np.array_equal(other.rate_mg_per_s, noisy_step.rate_mg_per_s)


@pytest.mark.parametrize("controller", ["model-based", "pid", "tci"])
def test_patient_13_alone_equals_its_column_in_the_batch(controller):
    cfg = dict(controller=controller, duration_s=1500.0, noise_seed=4, disturbance="struys")
    batch = run_case(CaseConfig(patient_ids=ALL, **cfg))
    one = run_case(CaseConfig(patient_ids=(13,), **cfg))
    for name in ("bis_measured", "rate_mg_per_s", "ce_ug_per_ml", "target_ce_ug_per_ml", "innovation_ug_per_ml"):
        a, b = getattr(one, name)[:, 0], getattr(batch, name)[:, 12]
        assert np.array_equal(a, b, equal_nan=True), name


def test_pid_defaults_meet_the_induction_specification():
    m = run_case(CaseConfig(patient_ids=ALL, controller="pid", duration_s=1200.0)).metrics()
    assert all(x.tt_min < 4.0 and x.nadir_bis >= 45.0 and x.ss_error_bis < 0.5 for x in m)


def test_tci_reaches_its_effect_site_target_without_overshoot():
    r = run_case(CaseConfig(patient_ids=(13, 9), controller="tci", duration_s=900.0,
                            controller_params={"target_ce_ug_per_ml": 4.0}))
    assert r.ce_ug_per_ml.max() <= 4.0 * 1.001  # the peak is checked on a 4 s grid
    assert np.abs(r.ce_ug_per_ml[-1] - 4.0).max() < 0.01


def test_invalid_bis_freezes_the_innovation_and_falls_back_open_loop():
    setup = ControllerSetup((patient_by_id(13),), 1.0)
    c = create("model-based", setup)
    for k in range(200):
        cmd = c.step(Observation(float(k), np.array([60.0]), np.array([True]), np.array([0.5])))
    frozen = cmd.innovation_ug_per_ml.copy()
    cmd = c.step(Observation(200.0, np.array([0.0]), np.array([False]), np.array([0.5])))
    assert cmd.mode == Modes.FALLBACK and np.array_equal(cmd.innovation_ug_per_ml, frozen)


def test_registry_and_bad_parameters():
    assert {"model-based", "pid", "tci"} <= set(available())
    setup = ControllerSetup((patient_by_id(1),))
    with pytest.raises(UnknownController, match="available"):
        create("bang-bang", setup)
    with pytest.raises(ControllerError):
        create("model-based", setup, target_bis=120.0)
    with pytest.raises(ControllerError):
        ControllerSetup(())
    c = create("model-based", setup)
    c.set_target_bis(45.0)
    assert c.parameters()["target_bis"] == 45.0 and c.parameters()["tf2_s"] == 9.7871
    with pytest.raises(ValueError):
        create("tci", setup).set_target_bis(50.0)


def test_lowpass_has_unit_dc_gain_and_bumpless_scheduling():
    f = SecondOrderLowPass(10.0, 1.0, 2)
    for _ in range(300):
        y = f.step(np.array([1.0, 2.0]))
    np.testing.assert_allclose(y, [1.0, 2.0], rtol=1e-9)
    f.schedule(np.array([True, False]), 3.0)
    y2 = f.step(np.array([1.0, 2.0]))
    np.testing.assert_allclose(y2, y, rtol=1e-9)
    assert f.tc_s.tolist() == [3.0, 10.0]


def test_model_based_compiled_sample_equals_the_general_path_bit_for_bit():
    """The one-call path of the usual sample (every BIS valid) and the general path give the same numbers
    for all 13 patients in closed loop, through induction (F2 switching to its maintenance time constant),
    noise, a step disturbance and a spell of invalid BIS on some patients (which takes the general path)."""
    from devices.patient.model import PatientBatch
    traits = tuple(patient_by_id(i) for i in range(1, 14))
    setup = ControllerSetup(traits, 1.0, 6.0)
    fast, ref = create("model-based", setup), create("model-based", setup)
    ref._fused = False
    assert fast._fused
    pts = PatientBatch(traits, 1.0)
    rng = np.random.default_rng(3)
    delivered = np.zeros(13)
    seen_fast = 0
    for k in range(1500):
        bis = np.clip(pts.bis() + rng.normal(0.0, 3.0, 13) + (10.0 if 600 <= k < 1200 else 0.0), 0.0, 100.0)
        valid = np.ones(13, dtype=bool)
        if 400 <= k < 420:
            valid[::3] = False
        obs = Observation(float(k), bis, valid, delivered)
        seen_fast += valid.all() and fast.e0 is not None and not fast._prime
        a, b = fast.step(obs), ref.step(obs)
        for name in ("rate_mg_per_s", "target_ce_ug_per_ml", "model_ce_ug_per_ml", "innovation_ug_per_ml"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=f"{name} at sample {k}")
        assert a.mode == b.mode
        np.testing.assert_array_equal(fast.f2.tc_s, ref.f2.tc_s)
        np.testing.assert_array_equal(fast.inducing, ref.inducing)
        delivered = a.rate_mg_per_s.copy()
        pts.step(delivered)
    assert seen_fast > 1400 and not fast._inducing_any  # the compiled path ran, and every induction ended
