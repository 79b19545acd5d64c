"""Patient core: Schnider PK/PD against the independent PAS package, and model properties."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from devices.patient.model import (
    OMEGA,
    InvalidDemographics,
    PatientBatch,
    PatientError,
    PatientTraits,
    draw_population,
    hill_bis,
    inverse_hill,
    patient_by_id,
    schnider_parameters,
    state_space,
    table1,
    zoh,
)

GOLDEN = Path(__file__).parent / "golden" / "pas_schnider_propofol.json"
ALL = tuple(range(1, 14))


def golden_schedule(n_steps: int) -> np.ndarray:
    k = np.arange(n_steps)
    return np.where(k < 60, 2.0, np.where(k < 1800, 0.15, 0.0))


def simulate(ids, rate: np.ndarray, dt_s: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Cp and Ce after k inputs, k = 0..len(rate), rate (steps,) mg/s for every patient."""
    b = PatientBatch(tuple(patient_by_id(i) for i in ids), dt_s)
    cp, ce = [b.x[:, 0].copy()], [b.x[:, 3].copy()]
    for u in rate:
        b.step(np.full(b.n, u))
        cp.append(b.x[:, 0].copy())
        ce.append(b.x[:, 3].copy())
    return np.array(cp), np.array(ce)


def test_cp_ce_match_pas_golden_for_all_13_patients():
    doc = json.loads(GOLDEN.read_text())
    assert doc["ts_s"] == 1.0
    cp, ce = simulate(ALL, golden_schedule(doc["n_steps"]))
    for i, pid in enumerate(ALL):
        for mine, key in ((cp[:, i], "cp_ug_per_ml"), (ce[:, i], "ce_ug_per_ml")):
            gold = np.array(doc["patients"][str(pid)][key])
            assert mine.shape == gold.shape
            np.testing.assert_allclose(mine, gold, rtol=1e-9, atol=1e-12, err_msg=f"patient {pid} {key}")


def test_rate_constants_match_pas_derived():
    doc = json.loads(GOLDEN.read_text())["pas_derived"]
    for pid in ALL:
        pk = schnider_parameters(patient_by_id(pid))
        d = doc[str(pid)]
        assert pk.cl1_l_per_min / pk.v1_l == pytest.approx(d["k10_per_min"], rel=1e-12)
        assert pk.cl3_l_per_min / pk.v3_l == pytest.approx(d["k31_per_min"], rel=1e-12)
        assert pk.ke0_per_min == pytest.approx(d["ke0_per_min"], rel=1e-12)


def test_seed_typos_are_not_what_the_code_computes():
    pk = schnider_parameters(patient_by_id(13))  # 65 kg
    assert pk.v3_l == 238.0  # seed prints 2.38
    assert pk.cl1_l_per_min > 0  # with the printed 0.456 / 0.264 it is negative
    tr = patient_by_id(13)
    lbm = 1.07 * 65 - 148 * (65 / 169) ** 2
    typo = 1.89 + 0.456 * (65 - 77) - 0.0681 * (lbm - 59) + 0.264 * (169 - 177)
    assert typo < 0 and pk.cl1_l_per_min == pytest.approx(
        1.89 + 0.0456 * (tr.weight_kg - 77) - 0.0681 * (lbm - 59) + 0.0264 * (tr.height_cm - 177))


def test_steady_state_cp_is_rate_over_cl1():
    b = PatientBatch((patient_by_id(13),), 600.0)
    rate = 0.15
    for _ in range(6 * 24 * 20):  # 20 days at 10 min steps: the deep compartment (238 L) equilibrated
        b.step(np.array([rate]))
    cl1_l_per_s = schnider_parameters(patient_by_id(13)).cl1_l_per_min / 60.0
    assert b.x[0, 0] == pytest.approx(rate / cl1_l_per_s, rel=1e-6)
    assert b.x[0, 3] == pytest.approx(b.x[0, 0], rel=1e-6)


def test_mass_balance_infused_equals_body_content_plus_eliminated():
    pk = schnider_parameters(patient_by_id(4))
    a, bvec = state_space(pk)
    # algebraic: d/dt (V1 c1 + V2 c2 + V3 c3) = u - Cl1 c1
    w = np.array([pk.v1_l, pk.v2_l, pk.v3_l, 0.0])
    np.testing.assert_allclose(w @ a, [-pk.cl1_l_per_min / 60.0, 0, 0, 0], atol=1e-15)
    assert w @ bvec == pytest.approx(1.0)
    # integrated: augment with the eliminated amount E' = Cl1 c1 and step the core's ZOH alongside
    aa = np.zeros((5, 5))
    aa[:4, :4] = a
    aa[4, 0] = pk.cl1_l_per_min / 60.0
    ad, bd = zoh(aa, np.append(bvec, 0.0), 1.0)
    b = PatientBatch((patient_by_id(4),), 1.0)
    z = np.zeros(5)
    u = golden_schedule(2400)
    for uk in u:
        b.step(np.array([uk]))
        z = ad @ z + bd * uk
    np.testing.assert_allclose(z[:4], b.x[0], rtol=1e-10)
    body = pk.v1_l * b.x[0, 0] + pk.v2_l * b.x[0, 1] + pk.v3_l * b.x[0, 2]
    assert body == pytest.approx(u.sum() - z[4], rel=1e-9)


def test_effect_site_lags_plasma():
    rate = np.where(np.arange(600) < 10, 2.0, 0.0)  # 20 mg bolus over 10 s
    cp, ce = simulate((13,), rate)
    assert np.argmax(ce[:, 0]) > np.argmax(cp[:, 0]) + 60
    assert ce[:, 0].max() < cp[:, 0].max()


def test_zoh_is_exact_for_any_step_length():
    a = PatientBatch(tuple(patient_by_id(i) for i in ALL), 1.0)
    b = PatientBatch(tuple(patient_by_id(i) for i in ALL), 10.0)
    rates = np.linspace(0.1, 2.0, 13)
    for block in range(30):
        r = rates * (1 + block % 3)
        for _ in range(10):
            a.step(r)
        b.step(r)
    np.testing.assert_allclose(a.x, b.x, rtol=1e-12, atol=1e-15)


def test_inverse_hill_round_trips_hill():
    for tr in table1().values():
        ce = np.linspace(0.5, 12.0, 200)  # below ~0.1, BIS = E0 - tiny: cancellation
        bis = hill_bis(ce, tr.ce50_ug_per_ml, tr.gamma, tr.e0_bis, tr.emax_bis)
        keep = bis > 0  # clamped at 0 (Emax > E0) cannot be inverted
        back = inverse_hill(bis[keep], tr.ce50_ug_per_ml, tr.gamma, tr.e0_bis, tr.emax_bis, ce_max_ug_per_ml=50.0)
        np.testing.assert_allclose(back, ce[keep], rtol=1e-9)


def test_hill_clamps_to_monitor_range_and_inverse_saturates():
    tr = patient_by_id(10)  # Emax 151 > E0 83.1
    assert hill_bis(np.array([50.0]), tr.ce50_ug_per_ml, tr.gamma, tr.e0_bis, tr.emax_bis)[0] == 0.0
    assert inverse_hill(np.array([95.0]), 4.92, 2.69, 93.0, 87.5)[0] == 0.0  # above E0
    assert inverse_hill(np.array([3.0]), 4.92, 2.69, 93.0, 87.5, ce_max_ug_per_ml=20.0)[0] == 20.0


@pytest.mark.parametrize("field,value", [("age_yr", -1.0), ("weight_kg", 0.0), ("height_cm", float("nan")),
                                         ("sex", "X"), ("e0_bis", 120.0), ("gamma", -2.0)])
def test_bad_demographics_are_refused_with_a_clear_message(field, value):
    base = dict(age_yr=40, height_cm=170, weight_kg=70, sex="F", ce50_ug_per_ml=5, gamma=3, e0_bis=95, emax_bis=90)
    base[field] = value
    with pytest.raises(InvalidDemographics, match=field.split("_")[0]):
        PatientTraits(**base)


def test_implausible_body_is_refused():
    with pytest.raises(InvalidDemographics, match="lean body mass"):
        PatientTraits(40, 120, 200, "F", 5, 3, 95, 90)  # James LBM negative
    with pytest.raises(InvalidDemographics, match="v2_l"):
        PatientTraits(110, 170, 70, "M", 5, 3, 95, 90)  # V2 = 18.9 - 0.391 (age - 53) < 0


def test_unknown_patient_and_bad_batches_raise():
    with pytest.raises(PatientError, match="1-13"):
        patient_by_id(14)
    with pytest.raises(PatientError):
        PatientBatch((), 1.0)
    with pytest.raises(PatientError, match="sample time"):
        PatientBatch((patient_by_id(1),), 0.0)


def test_population_is_reproducible_and_log_normal():
    nominal = patient_by_id(13)
    a = draw_population(nominal, 400, np.random.default_rng(7))
    b = draw_population(nominal, 400, np.random.default_rng(7))
    c = draw_population(nominal, 400, np.random.default_rng(8))
    assert a == b and a != c
    pk0 = schnider_parameters(nominal)
    log_v1 = np.log([p.pk.v1_l / pk0.v1_l for p in a])
    log_ce50 = np.log([p.traits.ce50_ug_per_ml / nominal.ce50_ug_per_ml for p in a])
    assert abs(log_v1.mean()) < 3 * OMEGA["v1"] / np.sqrt(400)
    assert np.std(log_v1) == pytest.approx(OMEGA["v1"], rel=0.15)
    assert np.std(log_ce50) == pytest.approx(OMEGA["ce50"], rel=0.15)
    assert all(p.pk.v3_l > 0 and p.traits.gamma > 0 for p in a)
    batch = PatientBatch.from_population(a[:5], 1.0)
    assert batch.n == 5 and batch.traits[0].id == "13-pop0"


def test_batch_size_does_not_change_a_patients_numbers():
    rate = golden_schedule(900)
    _, ce_all = simulate(ALL, rate)
    _, ce_one = simulate((13,), rate)
    assert np.array_equal(ce_all[:, 12], ce_one[:, 0])
