"""Two-drug scenarios of mcps.app.trial and `mcps trial`: the MISO PID (`-c miso-pid`) beside a propofol-only
controller on the same drawn patients and seeds, the per-drug columns (remifentanil blank for propofol-only),
the propofol it spares, reproducibility by seed, and the refused Eleveld truth."""
from __future__ import annotations

import csv
import io
import os
import re
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from mcps.app.report import BLANK
from mcps.app.trial import (
    REMIFENTANIL_METRICS,
    SHARES,
    SUMMARY_METRICS,
    TrialConfig,
    TrialError,
    outcomes_csv,
    run_trial,
    summary_csv,
    summary_grid,
    trial_patients,
    write_outputs,
)
from mcps.core.twodrug import TwoDrugBatch

# 8 drawn patients, 20 min, BIS noise (std 3) and the Struys stimulation, under a truth the surface takes
CFG = TrialConfig(n=8, seed=3, truth="schnider-bouillon", duration_s=1200.0, induction_s=600.0)
CONTROLLERS = ("model-based", "miso-pid")
DEMOGRAPHICS = ("patient", "truth", "age_yr", "sex", "height_cm", "weight_kg", "ce50_ug_per_ml", "gamma")
REMI_COLUMNS = ("remifentanil_dose_ug", "remifentanil_mean_ug_per_kg_per_min")


@pytest.fixture(scope="module")
def trial():
    return run_trial(CFG, CONTROLLERS)


def test_both_controllers_run_the_same_patients_row_for_row(trial):
    mb, miso = trial.runs
    assert (mb.name, miso.name) == CONTROLLERS and (mb.two_drug, miso.two_drug) == (False, True)
    for a, b in zip(mb.outcomes, miso.outcomes, strict=True):
        assert [getattr(a, f) for f in DEMOGRAPHICS] == [getattr(b, f) for f in DEMOGRAPHICS]
    assert [o.patient for o in miso.outcomes] == [p.traits.id for p in trial.patients]
    assert {o.truth for o in miso.outcomes} == {"schnider-bouillon"}
    assert mb.case.patients == miso.case.patients == tuple(p.traits for p in trial.patients)
    assert miso.case.bis_measured.shape == miso.remifentanil_ug_per_s.shape == (1200, 8)
    # the same noise and stimulation: measured minus noise-free BIS is the same draw where neither is clamped
    a, b = mb.case, miso.case
    ok = (a.bis_measured > 0) & (a.bis_measured < 100) & (b.bis_measured > 0) & (b.bis_measured < 100)
    assert ok.mean() > 0.99
    np.testing.assert_allclose((a.bis_measured - a.bis_observed)[ok], (b.bis_measured - b.bis_observed)[ok],
                               atol=1e-9)


def test_the_two_drug_patient_is_the_trials_propofol_truth(trial):
    """Given the propofol-only controller's delivered rates and no remifentanil, the two-drug patient built as
    the trial builds it (the drawn PK and Hill PD in the surface) gives that run's true BIS bit for bit."""
    mb = trial.runs[0]
    pts = trial_patients(CFG)
    batch = TwoDrugBatch(tuple(p.traits for p in pts), CFG.dt_s, pks=tuple(p.pk for p in pts))
    bis = np.empty_like(mb.case.bis_true)
    for k, rate in enumerate(mb.case.rate_mg_per_s):
        bis[k] = batch.bis()
        batch.step(rate, 0.0)
    np.testing.assert_array_equal(bis, mb.case.bis_true)


def test_remifentanil_columns_are_filled_for_the_two_drug_controller_and_blank_for_the_other(trial):
    rows = list(csv.DictReader(io.StringIO(outcomes_csv(trial))))
    assert len(rows) == 16 and set(REMI_COLUMNS) <= set(rows[0]) and "propofol_mean_mg_per_kg_per_h" in rows[0]
    for r in rows[:8]:
        assert (r["controller"], r["remifentanil_dose_ug"], r["remifentanil_mean_ug_per_kg_per_min"]) == \
            ("model-based", BLANK, BLANK)
        assert float(r["total_dose_mg"]) > 0 and float(r["propofol_mean_mg_per_kg_per_h"]) > 0
    miso = trial.runs[1]
    for r, o, i in zip(rows[8:], miso.outcomes, range(8), strict=True):
        ug = float(miso.remifentanil_ug_per_s[:, i].sum()) * CFG.dt_s
        assert r["controller"] == "miso-pid" and float(r["remifentanil_dose_ug"]) == o.remifentanil_dose_ug == ug
        assert o.remifentanil_mean_ug_per_kg_per_min == pytest.approx(ug / o.weight_kg / 20.0, rel=1e-12)
        assert o.propofol_mean_mg_per_kg_per_h == pytest.approx(o.total_dose_mg / o.weight_kg / (20.0 / 60.0),
                                                                rel=1e-12)
        # remifentanil at the MISO PID's fixed 2 ug/mg (its pump limits never clip one drug before the other here)
        assert o.remifentanil_dose_ug == pytest.approx(2.0 * o.total_dose_mg, rel=1e-6)
        # measured 0.22-0.41 ug/kg/min over these 20 min (induction included): a clinical remifentanil range
        assert 0.15 < o.remifentanil_mean_ug_per_kg_per_min < 0.5


def test_the_summary_has_the_remifentanil_rows_blank_for_the_propofol_only_controller(trial, tmp_path):
    head, grid = summary_grid(trial)
    assert head == ["criterion", *CONTROLLERS]
    assert [r[0] for r in grid] == [h for h, _ in SHARES] + [h for h, _, _ in SUMMARY_METRICS + REMIFENTANIL_METRICS]
    by = {r[0]: r[1:] for r in grid}
    for h, _, _ in REMIFENTANIL_METRICS:
        assert by[h][0] == BLANK and by[h][1] != BLANK
    srows = [r for r in csv.DictReader(io.StringIO(summary_csv(trial)))
             if r["field"] in {f for _, f, _ in REMIFENTANIL_METRICS}]
    assert [(r["controller"], r["n"]) for r in srows] == [("model-based", "0")] * 2 + [("miso-pid", "8")] * 2
    assert {r[k] for r in srows[:2] for k in ("median", "q1", "q3", "share_pct")} == {BLANK}
    assert float(srows[2]["median"]) == float(np.median([o.remifentanil_dose_ug for o in trial.runs[1].outcomes]))
    written = {p.name for p in write_outputs(trial, tmp_path)}
    assert {"patients.csv", "summary.md", "worst_cases.png"} <= written
    assert "| remifentanil dose ug | — |" in (tmp_path / "summary.md").read_text()


def test_remifentanil_spares_propofol(trial):
    """Per patient the MISO PID gives less propofol than the model-based controller: measured 0.48-0.66 of it
    (seed 3; the seed law's fast induction gives more, the remifentanil at 2 ug/mg adds to the hypnotic effect);
    asserted below 0.75, a margin of 0.09 over the largest. Within the MISO law itself, half the remifentanil
    (1 ug/mg) takes 15-25 % more propofol (asserted: more than 10 % for every patient)."""
    mb, miso = trial.runs
    share = np.array([b.total_dose_mg / a.total_dose_mg for a, b in zip(mb.outcomes, miso.outcomes)])
    assert share.max() < 0.75, share
    half = run_trial(CFG, [("miso-pid", {"ratio_ug_per_mg": 1.0})]).runs[0]
    assert half.name == "miso-pid(ratio_ug_per_mg=1.0)"
    more = np.array([h.total_dose_mg / o.total_dose_mg for h, o in zip(half.outcomes, miso.outcomes)])
    assert more.min() > 1.10, more
    assert all(h.remifentanil_dose_ug < o.remifentanil_dose_ug for h, o in zip(half.outcomes, miso.outcomes))


def test_same_seed_same_numbers_different_seed_different(trial):
    again = run_trial(CFG, CONTROLLERS)
    assert outcomes_csv(again) == outcomes_csv(trial) and summary_csv(again) == summary_csv(trial)
    np.testing.assert_array_equal(again.runs[1].remifentanil_ug_per_s, trial.runs[1].remifentanil_ug_per_s)
    np.testing.assert_array_equal(again.runs[1].case.bis_measured, trial.runs[1].case.bis_measured)
    other = run_trial(replace(CFG, seed=4), ["miso-pid"])
    assert [o.remifentanil_dose_ug for o in other.outcomes] != [o.remifentanil_dose_ug for o in trial.runs[1].outcomes]


def test_a_two_drug_controller_under_the_eleveld_truth_is_refused():
    with pytest.raises(TrialError, match="'eleveld' truth splits its Hill slope at Ce50 and has no two-drug "
                                         "surface"):
        run_trial(replace(CFG, truth="eleveld"), ["model-based", "miso-pid"])
    schnider = run_trial(replace(CFG, n=2, truth="schnider", duration_s=120.0, induction_s=60.0), ["miso-pid"])
    assert schnider.runs[0].two_drug and {o.truth for o in schnider.outcomes} == {"schnider"}


def test_mcps_trial_runs_miso_pid_and_refuses_it_under_eleveld(tmp_path):
    out = tmp_path / "t"
    r = subprocess.run([sys.executable, "-m", "mcps.app.cli", "trial", "-n", "2", "--duration-min", "3",
                        "--induction-min", "2", "--truth", "schnider-bouillon", "-c", "pid", "-c", "miso-pid",
                        "--no-figures", "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "remifentanil dose ug" in r.stdout and "trial miso-pid (2 patients): 100 %" in r.stderr
    rows = list(csv.DictReader((out / "patients.csv").open()))
    assert [(x["controller"], x["remifentanil_dose_ug"] == BLANK) for x in rows] == \
        [("pid", True), ("pid", True), ("miso-pid", False), ("miso-pid", False)]
    bad = subprocess.run([sys.executable, "-m", "mcps.app.cli", "trial", "-n", "2", "-c", "miso-pid"],
                         capture_output=True, text=True, timeout=120)
    said = " ".join(re.sub("[│╭╮╰╯─]", " ", bad.stderr).split())  # the error panel's words, unwrapped
    assert bad.returncode == 2 and "the 'eleveld' truth splits its Hill slope at Ce50 and has no two-drug surface " \
        "here, so it is not run on another truth in its place: choose the truth 'schnider-bouillon'" in said
    unknown = subprocess.run([sys.executable, "-m", "mcps.app.cli", "trial", "-n", "2", "-c", "miso"],
                             capture_output=True, text=True, timeout=120)
    assert unknown.returncode == 2 and "'miso-pid'" in unknown.stderr


@pytest.fixture(scope="module")
def mpc_trial():
    return run_trial(CFG, ("miso-pid", "miso-mpc"))


def test_miso_mpc_runs_on_the_trials_patients_given_their_demographics_only(mpc_trial):
    """The trial's miso-mpc run is `run_twodrug_case` with the MISO EKF-MPC built from the drawn patients'
    demographics (not their drawn PK or PD) on their two-drug truth, the same noise and stimulation."""
    from controller.miso_mpc import demographics_of
    from mcps.app.twodrug_sim import TwoDrugCase, run_twodrug_case
    pid, mpc = mpc_trial.runs
    assert (pid.name, mpc.name) == ("miso-pid", "miso-mpc") and mpc.two_drug
    pts = trial_patients(CFG)
    case = TwoDrugCase(patient_ids=tuple(range(1, 9)), duration_s=CFG.duration_s, dt_s=CFG.dt_s,
                       noise_seed=CFG.seed, noise_std_bis=CFG.noise_std_bis, disturbance=CFG.disturbance,
                       controller="miso-mpc", controller_params={"demographics": demographics_of([p.traits for p in pts])})
    direct = run_twodrug_case(case, TwoDrugBatch(tuple(p.traits for p in pts), CFG.dt_s, pks=tuple(p.pk for p in pts)))
    np.testing.assert_array_equal(direct.remifentanil_ug_per_s, mpc.remifentanil_ug_per_s)
    np.testing.assert_array_equal(direct.propofol_mg_per_s, mpc.case.rate_mg_per_s)
    assert not np.array_equal(pid.remifentanil_ug_per_s, mpc.remifentanil_ug_per_s)
    assert "demographics" not in mpc.case.config.controller_params  # the label and the files stay short


def test_miso_mpc_per_drug_columns_and_criteria(mpc_trial):
    """Per-drug columns filled, remifentanil at 2 ug/mg (its pump never clips first here); every patient induced
    within 5 min (miso-pid: 6 of 8, at 7.6 and 8.0 min the others). Measured beside miso-pid on these 8 patients
    (medians): IAE 113 vs 156 BIS min, infusion TV 281 vs 2237 mg/min, time below 40 43 vs 21 s (at most 56 s: no
    patient more than 60 s below 40, as for miso-pid). Asserted: the IAE lower, a fifth of the TV, none over 60 s."""
    pid, mpc = mpc_trial.runs
    rows = [r for r in csv.DictReader(io.StringIO(outcomes_csv(mpc_trial))) if r["controller"] == "miso-mpc"]
    assert len(rows) == 8 and all(r["remifentanil_dose_ug"] != BLANK for r in rows)
    for o in mpc.outcomes:
        assert o.remifentanil_dose_ug == pytest.approx(2.0 * o.total_dose_mg, rel=1e-9)
        assert o.induced_in_5_min and 0.15 < o.remifentanil_mean_ug_per_kg_per_min < 0.5
        assert not o.over_60_s_below_40

    def med(run, f):
        return float(np.median([getattr(o, f) for o in run.outcomes]))
    assert med(mpc, "iae_bis_min") < med(pid, "iae_bis_min")
    assert med(mpc, "total_variation_mg_per_min") < 0.2 * med(pid, "total_variation_mg_per_min")
    head, grid = summary_grid(mpc_trial)
    assert head == ["criterion", "miso-pid", "miso-mpc"]
    by = {r[0]: r[1:] for r in grid}
    assert all(BLANK not in by[h] for h, _, _ in REMIFENTANIL_METRICS)


def test_mcps_trial_runs_miso_mpc_with_a_parameter(tmp_path):
    out = tmp_path / "t"
    r = subprocess.run([sys.executable, "-m", "mcps.app.cli", "trial", "-n", "2", "--duration-min", "3",
                        "--induction-min", "2", "--truth", "schnider-bouillon", "-c", "miso-mpc",
                        "--param", "miso-mpc.rate_weight=100000", "--no-figures", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "remifentanil dose ug" in r.stdout
    rows = list(csv.DictReader((out / "patients.csv").open()))
    assert [x["controller"] for x in rows] == ["miso-mpc(rate_weight=100000)"] * 2
    assert all(float(x["remifentanil_dose_ug"]) > 0 for x in rows)
    help_text = subprocess.run([sys.executable, "-m", "mcps.app.cli", "trial", "--help"], capture_output=True,
                               text=True, timeout=120, env={**os.environ, "COLUMNS": "200"}).stdout
    assert "miso-mpc" in help_text
