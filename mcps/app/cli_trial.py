"""`mcps trial`: a virtual clinical trial from the command line (argument parsing and printing only; the work is
`mcps.app.trial.run_trial`)."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer
from rich.table import Table

from controller.base import available
from devices.patient.model import TRUTH_MODELS
from mcps.app.report import StepProgress
from mcps.app.sim import BIS_BASES
from mcps.app.trial import (
    TWO_DRUG_CONTROLLERS,
    TrialConfig,
    TrialError,
    check_two_drug,
    run_trial,
    summary_grid,
    write_outputs,
)

TRIAL_DISTURBANCES = ("none", "step", "struys", "struys-repeat")
DEFAULT_CONTROLLERS = ("model-based", "pid")
_T = TrialConfig()  # the defaults of every option below


def parse_params(items: list[str], controllers: list[str]) -> dict[str, dict[str, Any]]:
    """`NAME.KEY=VALUE` (VALUE read as JSON, else a string) into {NAME: {KEY: VALUE}}; NAME must be a trial
    controller."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        head, eq, value = item.partition("=")
        name, dot, key = head.rpartition(".")
        if not eq or not dot or not name or not key:
            raise typer.BadParameter(f"expected NAME.KEY=VALUE, got {item!r}", param_hint="--param")
        if name not in controllers:
            raise typer.BadParameter(f"{name!r} is not one of the trial's controllers {controllers}",
                                     param_hint="--param")
        try:
            v: Any = json.loads(value)
        except json.JSONDecodeError:
            v = value
        out.setdefault(name, {})[key] = v
    return out


def trial(
    patients: int = typer.Option(_T.n, "--patients", "-n", min=1, help="Number of virtual patients."),
    seed: int = typer.Option(_T.seed, help="Seed of the demographics, the truth model's variability and the "
                             "BIS noise: the same seed gives the same numbers."),
    truth: str = typer.Option(_T.truth, help=" | ".join(TRUTH_MODELS) + ": the patients' PK-PD (the controllers "
                              "keep their own internal model; schnider is typical, with Table 1's mean PD)."),
    typical: bool = typer.Option(False, "--typical", help="Typical values of the truth model for each "
                                 "patient's demographics (no drawn PK-PD variability)."),
    controller: list[str] = typer.Option(list(DEFAULT_CONTROLLERS), "--controller", "-c",
                                         help="A controller to run on the patients; repeat for several "
                                              "(side by side). miso-pid and miso-mpc give propofol and "
                                              "remifentanil (MISO PID; EKF-MPC on Schnider + Minto models from "
                                              "the demographics; Bouillon 2004 surface, Minto remifentanil PK; "
                                              "per-drug columns; needs --truth "
                                              "schnider-bouillon or schnider: the eleveld truth's split Hill "
                                              "slope has no two-drug surface).",
                                         show_default=", ".join(DEFAULT_CONTROLLERS)),
    param: list[str] = typer.Option([], "--param", help="A controller parameter, NAME.KEY=VALUE (repeatable), "
                                    "e.g. pid.kp_mg_per_s_per_bis=0.02.", show_default="none"),
    duration_min: float = typer.Option(_T.duration_s / 60.0, help="Case length in minutes."),
    induction_min: float = typer.Option(_T.induction_s / 60.0, help="End of induction: the time in 40-60 is "
                                        "scored from here to the end."),
    disturbance: str = typer.Option(_T.disturbance, help=" | ".join(TRIAL_DISTURBANCES) + " (the stimulation "
                                    "profile added to every patient's BIS)."),
    noise: bool = typer.Option(_T.noise, "--noise/--no-noise", help="Band-limited BIS measurement noise."),
    noise_std: float = typer.Option(_T.noise_std_bis, help="Noise standard deviation, BIS points."),
    target_bis: float = typer.Option(_T.target_bis, help="Target BIS of every controller (not TCI's)."),
    basis: str = typer.Option(_T.basis, help="BIS of the criteria: noise-free (drug effect + stimulation) or "
                              "measured (with the noise)."),
    out: Path = typer.Option(Path("trial-out"), "--out", help="Directory for patients.csv, summary.csv, "
                             "summary.md and the PNG figures (200 dpi)."),
    no_figures: bool = typer.Option(False, "--no-figures", help="Write the CSV and MD files only."),
) -> None:
    """Run a virtual clinical trial: patients drawn from an adult population, PK-PD from a truth model,
    each controller on the same patients and seeds; prints the summary (median [IQR], shares) and writes
    per-patient rows, the summary and figures. Progress on stderr."""
    known = [*available(), *TWO_DRUG_CONTROLLERS]
    for c in controller:
        if c not in known:
            raise typer.BadParameter(f"unknown controller {c!r}; choose from {known}", param_hint="--controller")
    if disturbance not in TRIAL_DISTURBANCES:
        raise typer.BadParameter(f"choose one of {list(TRIAL_DISTURBANCES)}", param_hint="--disturbance")
    if basis not in BIS_BASES:
        raise typer.BadParameter(f"choose one of {list(BIS_BASES)}", param_hint="--basis")
    params = parse_params(param, controller)
    try:
        cfg = TrialConfig(n=patients, seed=seed, truth=truth, variability=not typical, duration_s=duration_min * 60,
                          disturbance=disturbance, noise=noise, noise_std_bis=noise_std, target_bis=target_bis,
                          induction_s=induction_min * 60, basis=basis)
        check_two_drug(cfg, controller)
    except TrialError as e:
        raise typer.BadParameter(str(e)) from None
    specs = [(c, params.get(c, {})) for c in controller]
    steps = round(cfg.duration_s / cfg.dt_s)
    with StepProgress() as bar:
        tasks: dict[str, Any] = {}

        def progress(label: str, done: int, total: int) -> None:
            if label not in tasks:
                tasks[label] = bar.task(f"trial {label} ({cfg.n} patients)", steps)
            tasks[label](done, total)
        result = run_trial(cfg, specs, progress)
    from mcps.app.cli_options import console
    con = console()
    head, grid = summary_grid(result)
    t = Table(title=f"Trial: {cfg.scenario()}; criteria on the {BIS_BASES[cfg.basis]}",
              caption="median [IQR] of the patients with a value, or the share of all patients")
    for i, h in enumerate(head):
        t.add_column(h, justify="left" if i == 0 else "right")
    for row in grid:
        t.add_row(*row)
    con.print(t)
    for p in write_outputs(result, out, figures=not no_figures):
        con.print(f"wrote {p}", soft_wrap=True, highlight=False)


COMMANDS = {"trial": trial}
