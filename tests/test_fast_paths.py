"""The per-sample fast paths compute what the plain numpy expressions compute, bit for bit."""
from __future__ import annotations

import numpy as np

from controller.filters import SecondOrderLowPass, lowpass2_coefficients
from devices.pump.model import DrugLibraryEntry, PumpCore


def _numpy_plain_step(rate: np.ndarray, left: np.ndarray, infused: np.ndarray, dt_s: float,
                      conc: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """PumpCore.step without bolus or occlusion, as numpy expressions (the reference)."""
    got = np.minimum(rate * dt_s / 3600.0, left)
    return got * conc, left - got, infused + got


def _bits(a: np.ndarray) -> list[int]:
    return np.ascontiguousarray(a, dtype=float).view(np.int64).tolist()


def test_pump_compiled_step_equals_numpy_bit_for_bit_down_to_an_empty_syringe():
    rng = np.random.default_rng(11)
    n, dt_s = 7, 1.0
    drug = DrugLibraryEntry()
    core = PumpCore(drug, n, syringe_ml=3.0)  # small: every pump runs dry within the test
    left, infused = core.remaining_ml.copy(), core.infused_ml.copy()
    for k in range(400):
        rate = rng.uniform(0.0, 1200.0, n)
        rate[k % n] = 0.0
        rate[(k + 3) % n] = -0.0
        if k == 5:  # a step that asks for exactly what is left (numpy's minimum keeps the second on a tie)
            rate[1] = left[1] * 3600.0 / dt_s
        core.set_rate(rate)
        mg = core.step(dt_s)
        want_mg, left, infused = _numpy_plain_step(core.rate_ml_per_h, left, infused, dt_s, drug.concentration_mg_per_ml)
        assert _bits(mg) == _bits(want_mg), k
        assert _bits(core.remaining_ml) == _bits(left) and _bits(core.infused_ml) == _bits(infused), k
    assert core.syringe_empty.all()


def test_pump_step_arrays_are_fresh_and_a_broadcast_rate_still_works():
    core = PumpCore(DrugLibraryEntry(), 3)
    core.set_rate(np.array([600.0, 60.0, 6.0]))
    mg1 = core.step(1.0)
    left1 = core.remaining_ml
    keep = mg1.copy(), left1.copy()
    core.step(1.0)
    assert _bits(mg1) == _bits(keep[0]) and _bits(left1) == _bits(keep[1])  # earlier results untouched
    core.remaining_ml[:] = 0.0  # the node writes the state in place (syringe-empty fault): it holds
    assert core.step(1.0).tolist() == [0.0, 0.0, 0.0] and core.syringe_empty.all()
    one_rate = PumpCore(DrugLibraryEntry(), 3)
    one_rate.set_rate(np.array([360.0]))  # one rate for every pump: numpy broadcasting, as before
    assert one_rate.step(1.0).tolist() == [1.0, 1.0, 1.0]


def test_filter_coefficients_are_one_array_and_scheduling_copies_it():
    f = SecondOrderLowPass(10.0, 1.0, 3)
    c10 = lowpass2_coefficients(10.0, 1.0)
    assert f.coef.shape == (5, 3) and [f.a11[0], f.a21[0], f.a22[0], f.b1[0], f.b2[0]] == list(c10)
    before = f.coef
    f.schedule(np.array([False, True, False]), 3.0)
    assert f.coef is not before and before[:, 1].tolist() == list(c10)  # the old array is not written
    assert f.coef[:, 1].tolist() == list(lowpass2_coefficients(3.0, 1.0)) and f.coef[:, 0].tolist() == list(c10)
    assert f.tc_s.tolist() == [10.0, 3.0, 10.0]
