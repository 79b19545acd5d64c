"""Reproductions of the seed paper's figures as PNGs (matplotlib, Agg); no plotting elsewhere.

fig4_bis_vs_ce.png       Fig. 4: BIS vs Ce (Hill curves) of the 13 Table 1 patients
fig6_degradation.png     Fig. 6: worst-case IAE degradation d(Tf2) (Eq. 8), Tf2 in seconds and in
                         minutes, noise-free and with noise, with the 30 % level and crossings
fig7_patient13.png       Fig. 7: patient 13, BIS and infusion rate
fig8_patient13_model.png Fig. 8: patient 13, target Ce, model Ce, innovation
fig9_disturbance.png     Fig. 9: patient 13, +10 BIS step from minute 10 to 20, BIS and infusion
fig10_disturbance_noise.png Fig. 10: the same with BIS noise (std 3, seeded)
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from rich.progress import Progress, TaskID  # noqa: E402

from devices.patient.model import hill_bis, table1  # noqa: E402
from mcps.app.sim import CaseConfig, CaseResult, run_case  # noqa: E402
from mcps.app.tuning import DegradationCurve, default_tf2_grid, degradation_curve  # noqa: E402


@dataclass(frozen=True)
class FigureConfig:
    out: Path
    noise_seed: int = 1
    tf2_values: tuple[float, ...] | None = None  # None: mcps.app.tuning.default_tf2_grid()
    show_progress: bool = True


def fig4(out: Path) -> Path:
    ce = np.linspace(0.0, 15.0, 301)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for pid, tr in table1().items():
        ax.plot(ce, hill_bis(ce, tr.ce50_ug_per_ml, tr.gamma, tr.e0_bis, tr.emax_bis), label=str(pid),
                lw=2.0 if pid == 13 else 1.0)
    ax.axhspan(40, 60, color="0.9", zorder=0)
    ax.set(xlabel="effect-site concentration Ce (µg/mL)", ylabel="BIS", ylim=(0, 100),
           title="Fig. 4: BIS vs Ce, Table 1 patients (Hill, Eq. 4)")
    ax.legend(ncol=2, fontsize=7, title="patient")
    return _save(fig, out / "fig4_bis_vs_ce.png")


def fig6(out: Path, curves: list[DegradationCurve]) -> Path:
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for ax, unit in zip(axes, ("s", "min")):
        for c in curves:
            if c.unit != unit:
                continue
            lab = "noise-free" if c.noise_seed is None else f"noise (seed {c.noise_seed}, std 3)"
            ax.loglog(c.tf2, 100 * c.worst, marker=".", label=lab)
            if np.isfinite(c.crossing):
                ax.axvline(c.crossing, ls=":", color="k")
                ax.annotate(f"30 % at {c.crossing:.3g} {unit}", (c.crossing, 30), textcoords="offset points",
                            xytext=(5, -15), fontsize=8)
        ax.axhline(30, color="r", ls="--", lw=1, label="30 %")
        ax.axvline(9.7871, color="g", ls="-.", lw=1, label="paper Tf2 = 9.7871")
        ax.set(xlabel=f"Tf2 ({unit}), Tf1 = 0.1 {unit}", ylabel="worst-case degradation d (%)",
               title=f"Fig. 6 with Tf in {'seconds' if unit == 's' else 'minutes'}")
        ax.legend(fontsize=8)
    return _save(fig, out / "fig6_degradation.png")


def _timeplots(r: CaseResult, path: Path, title: str) -> Path:
    t = r.t_s / 60.0
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    if r.config.noise_seed is not None:
        a.plot(t, r.bis_measured[:, 0], color="0.7", lw=0.6, label="measured (noisy)")
    a.plot(t, r.bis_observed[:, 0], label="BIS (noise-free)")
    a.axhline(50, color="k", ls="--", lw=0.8)
    a.axhspan(40, 60, color="0.93", zorder=0)
    a.set(ylabel="BIS", title=title, ylim=(0, 100))
    a.legend(fontsize=8)
    b.plot(t, r.rate_mg_per_s[:, 0] * 60.0)
    b.set(xlabel="time (min)", ylabel="propofol (mg/min)")
    return _save(fig, path)


def fig7_8(out: Path) -> list[Path]:
    r = run_case(CaseConfig(patient_ids=(13,), duration_s=1200.0))
    p7 = _timeplots(r, out / "fig7_patient13.png", "Fig. 7: patient 13, target BIS 50")
    t = r.t_s / 60.0
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    a.plot(t, r.target_ce_ug_per_ml[:, 0], label="target Ce (corrected)")
    a.plot(t, r.model_ce_ug_per_ml[:, 0], label="model Ce")
    a.plot(t, r.ce_ug_per_ml[:, 0], ls=":", label="patient Ce")
    a.set(ylabel="Ce (µg/mL)", title="Fig. 8: patient 13, model signals")
    a.legend(fontsize=8)
    b.plot(t, r.innovation_ug_per_ml[:, 0], color="C3")
    b.set(xlabel="time (min)", ylabel="innovation i(t) (µg/mL)")
    return [p7, _save(fig, out / "fig8_patient13_model.png")]


def fig9_10(out: Path, noise_seed: int) -> list[Path]:
    base = CaseConfig(patient_ids=(13,), duration_s=1800.0, disturbance="step")
    r9 = run_case(base)
    r10 = run_case(dataclasses.replace(base, noise_seed=noise_seed))
    return [_timeplots(r9, out / "fig9_disturbance.png", "Fig. 9: patient 13, +10 BIS from min 10 to 20"),
            _timeplots(r10, out / "fig10_disturbance_noise.png",
                       f"Fig. 10: the same with BIS noise (std 3, seed {noise_seed})")]


def figures_main(cfg: FigureConfig) -> tuple[list[Path], list[DegradationCurve]]:
    """Write all figures into cfg.out; returns the paths and the Fig. 6 curves."""
    cfg.out.mkdir(parents=True, exist_ok=True)
    grid = [float(v) for v in (cfg.tf2_values if cfg.tf2_values is not None else default_tf2_grid())]
    variants = [(u, s) for u in ("s", "min") for s in (None, cfg.noise_seed)]
    curves: list[DegradationCurve] = []
    with Progress(disable=not cfg.show_progress, transient=True) as bar:
        for unit, seed in variants:
            task = bar.add_task(f"Fig. 6 sweep, Tf in {unit}, {'noise' if seed is not None else 'noise-free'}",
                                total=len(grid))
            def advance(k: int, n: int, task: TaskID = task) -> None:
                bar.update(task, completed=k)
            curves.append(degradation_curve(grid, unit, seed, progress=advance))
    written = [fig4(cfg.out), fig6(cfg.out, curves), *fig7_8(cfg.out), *fig9_10(cfg.out, cfg.noise_seed)]
    return written, curves


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
