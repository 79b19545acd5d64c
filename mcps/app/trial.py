"""A virtual clinical trial: N patients drawn from a documented adult population (`mcps.app.population`), their
PK-PD from a truth model the controllers do not have (`devices.patient.model.TRUTH_MODELS`), one or more
controllers each closing the loop on the same patients, noise and stimulation. No terminal output (see
`mcps.app.cli_trial`); files only where asked (`write_outputs`).

Every controller runs all N patients as one batch (`mcps.app.sim.run_case` is vectorised over patients): the
same patients (fresh, from the same draws), the same measurement noise (stream i for patient i, seeded by the
trial's seed) and the same stimulation profile. Reproducible by seed: the same config gives the same numbers.

Criteria (issue 15), each per patient on the BIS of `TrialConfig.basis` (by default the noise-free BIS: drug
effect plus stimulation, what the patient's state is, not the monitor's noise):
- induced: BIS < 55 within 5 min of the start (`time_to_55_min` <= 5);
- time below 40: seconds of the case with BIS < 40 (the criterion: more than 60 s is a failure);
- time in band: % of the maintenance samples (from `induction_s` to the end) with 40 <= BIS <= 60;
- IAE: integral |target - BIS| dt over the case (`mcps.core.metrics.case_metrics`, seed Eq. 7), BIS.min;
- infusion total variation: sum over the case of |rate_k - rate_k-1|, rates in mg/min.
Per drug: the propofol dose (mg) and mean rate (mg/kg/h) of every controller; the remifentanil dose (ug) and
mean rate (ug/kg/min) of a two-drug controller, blank (`mcps.app.report.BLANK`) for a propofol-only one.

Two drugs: `TWO_DRUG_CONTROLLERS` (`controller.miso.MISO_CONTROLLERS`: "miso-pid", `controller.miso_pid.MisoPID`, and
"miso-mpc", `controller.miso_mpc.MisoMPC`, given each patient's demographics) are trial controller names beside
the registered propofol-only ones, run by `mcps.app.twodrug_sim.run_twodrug_case` on the same drawn patients
and seeds (noise stream i for patient i, the same stimulation): each patient's propofol truth as its PK and
Hill curve inside the Bouillon 2004 response surface (`mcps.core.twodrug`), remifentanil PK Minto 1997 from
the same demographics. A name and not a scenario switch: the trial compares controllers side by side on one
set of patients, and giving remifentanil is what the MISO controller does, not something a propofol-only
controller could be asked to do. The surface takes one Hill slope: the "eleveld" truth's slope splits at
Ce50, so a two-drug controller under it is refused (`TrialError`), not run on another truth. The trial's two-drug
runs go without pump cores (`mcps.app.twodrug_sim.TwoDrugCase.pumps` off): their rates reach the patient as the
controller clips them to the pumps' limits (the controllers' defaults: 1200 mL/h of each syringe).
"""
from __future__ import annotations

import csv
import io
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from controller.miso import MISO_CONTROLLERS
from controller.miso_node import patient_parameters
from devices.patient.model import TRUTH_MODELS, PatientBatch, PatientTraits, VariedPatient, truth_patient
from mcps.app.population import ADULTS, AdultPopulation, draw_demographics, patient_rng
from mcps.app.report import BLANK
from mcps.app.sim import BIS_BASES, NOISE_FREE, CaseConfig, CaseResult, run_case
from mcps.core.errors import McpsError
from mcps.core.metrics import case_metrics

INDUCED_BIS = 55.0
INDUCED_WITHIN_MIN = 5.0
LOW_BIS = 40.0
LOW_BIS_LIMIT_S = 60.0
BAND_BIS = (40.0, 60.0)
TWO_DRUG_CONTROLLERS = tuple(MISO_CONTROLLERS)  # trial controllers of propofol and remifentanil (module docstring)


class TrialError(McpsError, ValueError):
    """A trial that cannot be run as asked."""

    def __init__(self, why: str) -> None:
        super().__init__(f"trial: {why}")


@dataclass(frozen=True)
class TrialConfig:
    """What a trial runs. The defaults are issue 15's held trial (500 patients there; 100 here by default)."""

    n: int = 100
    seed: int = 0
    truth: str = "eleveld"
    variability: bool = True  # draw each patient's PK-PD from the truth model's variability (False: typical)
    duration_s: float = 3600.0
    dt_s: float = 1.0
    disturbance: str = "struys"
    noise: bool = True
    noise_std_bis: float = 3.0
    target_bis: float = 50.0
    induction_s: float = 600.0  # maintenance (time in band) from here to the end
    basis: str = NOISE_FREE
    population: AdultPopulation = field(default_factory=lambda: ADULTS)

    def __post_init__(self) -> None:
        if self.n < 1:
            raise TrialError(f"needs at least one patient, got n = {self.n}")
        if self.truth not in TRUTH_MODELS:
            raise TrialError(f"unknown truth model {self.truth!r}; choose one of {', '.join(TRUTH_MODELS)}")
        if self.basis not in BIS_BASES:
            raise TrialError(f"unknown BIS basis {self.basis!r}; choose one of {', '.join(BIS_BASES)}")
        if not 0 <= self.induction_s < self.duration_s:
            raise TrialError(f"induction end {self.induction_s} s is not inside the case of {self.duration_s} s")

    def scenario(self) -> str:
        noise = f"noise std {self.noise_std_bis:g}" if self.noise else "no noise"
        var = "drawn" if self.variability and self.truth != "schnider" else "typical"
        return (f"{self.n} patients, seed {self.seed}, truth {self.truth} ({var}), {self.duration_s / 60:g} min, "
                f"disturbance {self.disturbance}, {noise}, target BIS {self.target_bis:g}")


ControllerSpec = str | tuple[str, dict[str, Any]]


@dataclass(frozen=True)
class PatientOutcome:
    """One patient under one controller: who (demographics and the truth's PD), and the criteria."""

    controller: str
    patient: str
    truth: str                 # the truth model of the patient's PK-PD
    age_yr: float
    sex: str
    height_cm: float
    weight_kg: float
    ce50_ug_per_ml: float
    gamma: float
    time_to_55_min: float      # first BIS < 55 (NaN: never)
    induced_in_5_min: bool
    time_below_40_s: float
    over_60_s_below_40: bool
    maintenance_in_band_pct: float
    iae_bis_min: float
    total_variation_mg_per_min: float
    nadir_bis: float           # lowest BIS of the induction window
    total_dose_mg: float       # propofol
    mdape_pct: float           # Varvel 1992, maintenance
    propofol_mean_mg_per_kg_per_h: float
    remifentanil_dose_ug: float | None = None  # None: a propofol-only controller (blank in the files)
    remifentanil_mean_ug_per_kg_per_min: float | None = None


# (criterion heading, PatientOutcome field, decimals) of the summary, in this order
SUMMARY_METRICS = (("time to BIS<55 min", "time_to_55_min", 2), ("time below 40 s", "time_below_40_s", 0),
                   ("maintenance in 40-60 %", "maintenance_in_band_pct", 1), ("IAE BIS·min", "iae_bis_min", 1),
                   ("infusion TV mg/min", "total_variation_mg_per_min", 0), ("nadir BIS", "nadir_bis", 1),
                   ("propofol dose mg", "total_dose_mg", 0), ("MDAPE %", "mdape_pct", 1),
                   ("propofol mg/kg/h", "propofol_mean_mg_per_kg_per_h", 2))
# the remifentanil criteria, in the summary of a trial with a two-drug controller (blank for the others)
REMIFENTANIL_METRICS = (("remifentanil dose ug", "remifentanil_dose_ug", 0),
                        ("remifentanil ug/kg/min", "remifentanil_mean_ug_per_kg_per_min", 3))
SHARES = (("BIS<55 within 5 min", "induced_in_5_min"), (">60 s below BIS 40", "over_60_s_below_40"))


@dataclass
class ControllerRun:
    """A controller's outcomes on the trial's patients, and its case (time series, patients in columns)."""

    name: str
    outcomes: list[PatientOutcome]
    case: CaseResult  # a two-drug run's propofol side (its target/model Ce and innovation NaN)
    remifentanil_ug_per_s: np.ndarray | None = None  # (steps, N) of a two-drug run; None: propofol only

    @property
    def two_drug(self) -> bool:
        return self.remifentanil_ug_per_s is not None

    def bis(self, basis: str) -> np.ndarray:
        return self.case.bis(basis)


@dataclass
class TrialResult:
    config: TrialConfig
    patients: list[VariedPatient]
    runs: list[ControllerRun]

    @property
    def outcomes(self) -> list[PatientOutcome]:
        return [o for r in self.runs for o in r.outcomes]


def trial_patients(cfg: TrialConfig) -> list[VariedPatient]:
    """The trial's patients: demographics from the population, then the truth model's PK-PD (drawn from its
    variability, patient i from `patient_rng(seed, i, 1)`, or typical)."""
    demo = draw_demographics(cfg.n, cfg.seed, cfg.population)
    drawn = cfg.variability and cfg.truth != "schnider"
    return [truth_patient(tr, cfg.truth, patient_rng(cfg.seed, i, 1) if drawn else None) for i, tr in enumerate(demo)]


def criteria(controller: str, traits: PatientTraits, t_s: np.ndarray, bis: np.ndarray, rate_mg_per_s: np.ndarray,
             cfg: TrialConfig, truth: str = "", remifentanil_ug_per_s: np.ndarray | None = None) -> PatientOutcome:
    """One patient's criteria (module docstring) from its BIS and delivered rate series (remifentanil's too for
    a two-drug controller; None leaves its criteria None)."""
    m = case_metrics(t_s, bis, True, cfg.target_bis, rate_mg_per_s, cfg.dt_s, induction_end_s=cfg.induction_s)
    below = np.flatnonzero(bis < INDUCED_BIS)
    t55 = float(t_s[below[0]]) / 60.0 if below.size else float("nan")
    low_s = float(np.count_nonzero(bis < LOW_BIS)) * cfg.dt_s
    maint = t_s >= cfg.induction_s
    lo, hi = BAND_BIS
    in_band = float(np.mean((bis[maint] >= lo) & (bis[maint] <= hi))) * 100.0 if maint.any() else float("nan")
    tv = float(np.sum(np.abs(np.diff(rate_mg_per_s * 60.0))))
    case_min = len(t_s) * cfg.dt_s / 60.0
    remi_ug = None if remifentanil_ug_per_s is None else float(np.sum(remifentanil_ug_per_s) * cfg.dt_s)
    return PatientOutcome(
        controller=controller, patient=traits.id, truth=truth or cfg.truth, age_yr=traits.age_yr, sex=traits.sex,
        height_cm=traits.height_cm, weight_kg=traits.weight_kg, ce50_ug_per_ml=traits.ce50_ug_per_ml, gamma=traits.gamma,
        time_to_55_min=t55, induced_in_5_min=bool(t55 <= INDUCED_WITHIN_MIN), time_below_40_s=low_s,
        over_60_s_below_40=low_s > LOW_BIS_LIMIT_S, maintenance_in_band_pct=in_band, iae_bis_min=m.iae_bis_min,
        total_variation_mg_per_min=tv, nadir_bis=m.nadir_bis, total_dose_mg=m.total_dose_mg, mdape_pct=m.mdape_pct,
        propofol_mean_mg_per_kg_per_h=m.total_dose_mg / traits.weight_kg / (case_min / 60.0),
        remifentanil_dose_ug=remi_ug,
        remifentanil_mean_ug_per_kg_per_min=None if remi_ug is None else remi_ug / traits.weight_kg / case_min)


def _spec(c: ControllerSpec) -> tuple[str, dict[str, Any]]:
    if isinstance(c, str):
        return c, {}
    name, params = c
    return name, dict(params)


def _label(name: str, params: dict[str, Any], taken: set[str]) -> str:
    label = name if not params else name + "(" + ",".join(f"{k}={v}" for k, v in sorted(params.items())) + ")"
    base, k = label, 2
    while label in taken:
        label, k = f"{base}#{k}", k + 1
    return label


def run_trial(cfg: TrialConfig, controllers: Sequence[ControllerSpec] = ("model-based", "pid"),
              progress: Callable[[str, int, int], None] | None = None, fast: bool = True) -> TrialResult:
    """Run the trial for each controller (a registered name, or (name, params)) on the same patients and
    seeds. `progress(label, done, total)` is called as each controller's batch steps. With `fast`, the seed law
    runs in the fused compiled loop (`mcps.app.fastsim`, run_case's numbers bit for bit; its progress is
    reported once, at its end), every other controller in `run_case`."""
    from mcps.app.fastsim import run_case_fast, supports
    if not controllers:
        raise TrialError("no controller given")
    check_two_drug(cfg, [_spec(c)[0] for c in controllers])
    patients = trial_patients(cfg)
    runs: list[ControllerRun] = []
    taken: set[str] = set()
    for spec in controllers:
        name, params = _spec(spec)
        label = _label(name, params, taken)
        taken.add(label)
        cb = None if progress is None else (lambda done, total, lb=label: progress(lb, done, total))
        if name in TWO_DRUG_CONTROLLERS:
            runs.append(_two_drug_run(cfg, name, label, params, patients, cb))
            continue
        params = {"target_bis": cfg.target_bis, **params} if name != "tci" else params
        case_cfg = CaseConfig(patient_ids=(), controller=name, controller_params=params, duration_s=cfg.duration_s,
                              dt_s=cfg.dt_s, noise_seed=cfg.seed if cfg.noise else None,
                              noise_std_bis=cfg.noise_std_bis, disturbance=cfg.disturbance)
        batch = PatientBatch.from_population(patients, cfg.dt_s)
        if fast and supports(case_cfg):
            case = run_case_fast(case_cfg, batch)
            if cb is not None:
                cb(len(case.t_s), len(case.t_s))
        else:
            case = run_case(case_cfg, batch, progress=cb)
        bis = case.bis(cfg.basis)
        outcomes = [criteria(label, p.traits, case.t_s, bis[:, i], case.rate_mg_per_s[:, i], cfg, p.truth)
                    for i, p in enumerate(patients)]
        runs.append(ControllerRun(label, outcomes, case))
    return TrialResult(cfg, patients, runs)


def check_two_drug(cfg: TrialConfig, names: Sequence[str]) -> None:
    """Refuse a two-drug controller under a truth the response surface cannot take (module docstring)."""
    two = [n for n in names if n in TWO_DRUG_CONTROLLERS]
    if two and cfg.truth == "eleveld":
        raise TrialError(
            f"the two-drug controller {two[0]!r} needs a propofol truth the Bouillon 2004 response surface can "
            "take (one Hill slope); the 'eleveld' truth splits its Hill slope at Ce50 and has no two-drug surface "
            "here, so it is not run on another truth in its place: choose the truth 'schnider-bouillon' (or "
            "'schnider') for a trial with a two-drug controller")


def _two_drug_run(cfg: TrialConfig, name: str, label: str, params: dict[str, Any], patients: list[VariedPatient],
                  progress: Callable[[int, int], None] | None) -> ControllerRun:
    """A two-drug controller on the trial's patients: their propofol truth (PK and Hill PD; one slope, as
    `check_two_drug` ensures) in the response surface, Minto remifentanil PK from their demographics. A model-based
    two-drug controller (one taking `demographics`, as miso-mpc) is given the patients' demographics, never
    their PK or PD."""
    from mcps.app.twodrug_sim import TwoDrugCase, run_twodrug_case
    from mcps.core.twodrug import TwoDrugBatch
    params = {"target_bis": cfg.target_bis, **params}
    target = float(params.pop("target_bis"))
    case = TwoDrugCase(patient_ids=tuple(range(1, len(patients) + 1)), duration_s=cfg.duration_s, dt_s=cfg.dt_s,
                       target_bis=target, noise_seed=cfg.seed if cfg.noise else None,
                       noise_std_bis=cfg.noise_std_bis, disturbance=cfg.disturbance, controller=name,
                       controller_params={**patient_parameters(MISO_CONTROLLERS[name], [p.traits for p in patients]),
                                          **params})
    batch = TwoDrugBatch(tuple(p.traits for p in patients), cfg.dt_s, pks=tuple(p.pk for p in patients))
    r = run_twodrug_case(case, batch, progress)
    nan = np.full_like(r.ce_ug_per_ml, np.nan)
    as_case = CaseResult(CaseConfig(patient_ids=(), controller=label, controller_params=dict(params),
                                    duration_s=cfg.duration_s, dt_s=cfg.dt_s, noise_seed=case.noise_seed,
                                    noise_std_bis=cfg.noise_std_bis, disturbance=cfg.disturbance),
                         batch.traits, r.t_s, r.bis_true, r.bis_measured, r.bis_observed, r.propofol_mg_per_s,
                         r.cp_ug_per_ml, r.ce_ug_per_ml, nan, nan, nan)
    bis = as_case.bis(cfg.basis)
    outcomes = [criteria(label, p.traits, r.t_s, bis[:, i], r.propofol_mg_per_s[:, i], cfg, p.truth,
                         r.remifentanil_ug_per_s[:, i]) for i, p in enumerate(patients)]
    return ControllerRun(label, outcomes, as_case, r.remifentanil_ug_per_s)


# ---- summary -----------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class SummaryRow:
    """One criterion of one controller: median [IQR] over the patients with a value, or a share."""

    controller: str
    criterion: str
    field: str
    n: int  # patients with a value
    median: float
    q1: float
    q3: float
    share_pct: float  # share criteria: % of all patients meeting it (NaN for a median row)
    count: int        # share criteria: patients meeting it


def summary_metrics(result: TrialResult) -> tuple[tuple[str, str, int], ...]:
    """The median criteria of this trial's summary: `SUMMARY_METRICS`, and `REMIFENTANIL_METRICS` when one of
    its controllers gives two drugs."""
    return SUMMARY_METRICS + (REMIFENTANIL_METRICS if any(r.two_drug for r in result.runs) else ())


def summarise(result: TrialResult) -> list[SummaryRow]:
    """Per controller the shares, then the median criteria (`summary_metrics`); a remifentanil criterion of
    a propofol-only controller has no patient with a value (n 0; blank in the files)."""
    rows: list[SummaryRow] = []
    nan = float("nan")
    for run in result.runs:
        n = len(run.outcomes)
        for head, f in SHARES:
            k = sum(1 for o in run.outcomes if getattr(o, f))
            rows.append(SummaryRow(run.name, head, f, n, nan, nan, nan, 100.0 * k / n, k))
        for head, f, _ in summary_metrics(result):
            v = np.array([np.nan if getattr(o, f) is None else getattr(o, f) for o in run.outcomes], dtype=float)
            v = v[np.isfinite(v)]
            if v.size:
                q1, med, q3 = (float(x) for x in np.percentile(v, [25.0, 50.0, 75.0]))
            else:
                q1 = med = q3 = nan
            rows.append(SummaryRow(run.name, head, f, int(v.size), med, q1, q3, nan, 0))
    return rows


def _cell(r: SummaryRow, decimals: int) -> str:
    if r.field in dict((f, h) for h, f in SHARES):
        return f"{r.share_pct:.1f} % ({r.count}/{r.n})"
    if r.n == 0:
        return "—"
    return f"{r.median:.{decimals}f} [{r.q1:.{decimals}f}, {r.q3:.{decimals}f}]"


def summary_grid(result: TrialResult) -> tuple[list[str], list[list[str]]]:
    """The summary side by side: header (criterion, one column per controller) and one row per criterion."""
    rows = summarise(result)
    names = [r.name for r in result.runs]
    metrics = summary_metrics(result)
    dec = {f: d for _, f, d in metrics} | {f: 1 for _, f in SHARES}
    heads = [h for h, _ in SHARES] + [h for h, _, _ in metrics]
    by = {(r.controller, r.criterion): r for r in rows}
    grid = [[h] + [_cell(by[(c, h)], dec[by[(c, h)].field]) for c in names] for h in heads]
    return ["criterion"] + names, grid


def summary_markdown(result: TrialResult) -> str:
    head, grid = summary_grid(result)
    lines = [f"Trial: {result.config.scenario()}; criteria on the {BIS_BASES[result.config.basis]}; "
             "median [IQR] or share of patients.", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in grid]
    return "\n".join(lines) + "\n"


def outcomes_csv(result: TrialResult) -> str:
    out = io.StringIO()
    names = [f.name for f in fields(PatientOutcome)]
    w = csv.DictWriter(out, fieldnames=names, lineterminator="\n")
    w.writeheader()
    for o in result.outcomes:
        w.writerow({k: _csv_value(v) for k, v in asdict(o).items()})
    return out.getvalue()


def _csv_value(v: object) -> object:
    """A file's cell: floats in full precision, None (a criterion the controller has no value of) blank."""
    if v is None:
        return BLANK
    return repr(v) if isinstance(v, float) else v


def summary_csv(result: TrialResult) -> str:
    out = io.StringIO()
    names = [f.name for f in fields(SummaryRow)]
    w = csv.DictWriter(out, fieldnames=names, lineterminator="\n")
    w.writeheader()
    remi = {f for _, f, _ in REMIFENTANIL_METRICS}
    for r in summarise(result):
        row = {k: _csv_value(v) for k, v in asdict(r).items()}
        if r.field in remi and r.n == 0:  # a propofol-only controller: no remifentanil
            row |= dict.fromkeys(("median", "q1", "q3", "share_pct"), BLANK)
        w.writerow(row)
    return out.getvalue()


def write_outputs(result: TrialResult, out_dir: Path, figures: bool = True) -> list[Path]:
    """patients.csv, summary.csv, summary.md and (with `figures`) the distribution and worst-case figures."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in (("patients.csv", outcomes_csv(result)), ("summary.csv", summary_csv(result)),
                       ("summary.md", summary_markdown(result))):
        p = out_dir / name
        p.write_text(text)
        written.append(p)
    if figures:
        written += trial_figures(result, out_dir)
    return written


# ---- figures -----------------------------------------------------------------------------------------------

FIGURE_DPI = 200


def trial_figures(result: TrialResult, out_dir: Path) -> list[Path]:
    """distributions.png (each criterion per controller: box plot with every patient) and worst_cases.png (per
    controller the patient of its largest IAE and the one longest below 40: BIS and infusion)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = result.config
    names = [r.name for r in result.runs]
    crit = [m for m in SUMMARY_METRICS if m[1] in ("time_to_55_min", "time_below_40_s", "maintenance_in_band_pct",
                                                    "iae_bis_min", "total_variation_mg_per_min", "nadir_bis")]
    fig, axes = plt.subplots(2, 3, figsize=(12, 7), constrained_layout=True)
    rng = np.random.default_rng(0)  # jitter of the dots only
    for ax, (head, f, _) in zip(axes.flat, crit):
        data = []
        for r in result.runs:
            v = np.array([getattr(o, f) for o in r.outcomes], dtype=float)
            data.append(v[np.isfinite(v)])
        ax.boxplot(data, showfliers=False)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=15)
        for i, v in enumerate(data):
            ax.plot(np.full(v.size, i + 1.0) + rng.uniform(-0.18, 0.18, v.size), v, ".", ms=2, alpha=0.4,
                    color="C0")
        ax.set_title(head)
        if f == "time_to_55_min":
            ax.axhline(INDUCED_WITHIN_MIN, color="C3", lw=0.8, ls="--")
        if f == "time_below_40_s":
            ax.axhline(LOW_BIS_LIMIT_S, color="C3", lw=0.8, ls="--")
    fig.suptitle(f"Trial: {cfg.scenario()}", fontsize=9)
    dist = out_dir / "distributions.png"
    fig.savefig(dist, dpi=FIGURE_DPI)
    plt.close(fig)

    fig, axes = plt.subplots(2, len(result.runs), figsize=(5.5 * len(result.runs), 6), squeeze=False,
                             sharex=True, constrained_layout=True)
    for j, r in enumerate(result.runs):
        t_min = r.case.t_s / 60.0
        bis = r.bis(cfg.basis)
        iae = np.array([o.iae_bis_min for o in r.outcomes])
        low = np.array([o.time_below_40_s for o in r.outcomes])
        picks = [(int(np.argmax(iae)), "largest IAE")]
        if int(np.argmax(low)) != picks[0][0] and low.max() > 0:
            picks.append((int(np.argmax(low)), "longest below 40"))
        ax_b, ax_r = axes[0, j], axes[1, j]
        ax_b.axhspan(*BAND_BIS, color="0.9")
        for k, (i, why) in enumerate(picks):
            o = r.outcomes[i]
            lab = f"{o.patient} ({why}; {o.age_yr:g} y {o.sex} {o.weight_kg:g} kg)"
            ax_b.plot(t_min, bis[:, i], lw=0.8, color=f"C{k}", label=lab)
            ax_r.plot(t_min, r.case.rate_mg_per_s[:, i] * 60.0, lw=0.8, color=f"C{k}")
        ax_b.axhline(cfg.target_bis, color="k", lw=0.6, ls="--")
        ax_b.set_ylim(0, 100)
        ax_b.set_title(f"{r.name}: worst cases")
        ax_b.set_ylabel("BIS")
        ax_b.legend(fontsize=7, loc="upper right")
        ax_r.set_ylabel("propofol mg/min")
        if r.remifentanil_ug_per_s is not None:
            ax_u = ax_r.twinx()
            for k, (i, _) in enumerate(picks):
                ax_u.plot(t_min, r.remifentanil_ug_per_s[:, i] * 60.0, lw=0.8, ls="--", color=f"C{k}")
            ax_u.set_ylabel("remifentanil ug/min (dashed; on the propofol\nline when given at a fixed ratio)", fontsize=8)
        ax_r.set_xlabel("case time min")
    basis = BIS_BASES[cfg.basis]
    fig.suptitle(f"{basis[:1].upper()}{basis[1:]} and infusion, worst cases; {cfg.scenario()}", fontsize=9)
    worst = out_dir / "worst_cases.png"
    fig.savefig(worst, dpi=FIGURE_DPI)
    plt.close(fig)
    return [dist, worst]
