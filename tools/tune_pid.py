"""Grid search of the PID baseline's gains on the 13 Table 1 patients.

    .venv/bin/python tools/tune_pid.py [--coarse]

Objective (also in controller/pid.py, mcps.app.tuning.PidScore): the mean over the 13 patients of
the IAE (seed Eq. 7, BIS min) of a noise-free 20 min induction + maintenance at the default pump
limit, plus the mean IAE of a 30 min case with BIS noise (std 3, seed 1) and the +10 BIS step,
plus 100 per BIS of nadir below 45, per minute of TT beyond 4 min and per BIS of steady-state
error beyond 0.5 (nominal case). Also searches the reference prefilter time constant. Prints the ten best sets.
"""
from __future__ import annotations

import sys

from rich.console import Console
from rich.progress import Progress
from rich.table import Table

from mcps.app.tuning import pid_grid_search


def main(coarse: bool = False) -> int:
    if coarse:
        kps, tis, tds, taus = [0.02, 0.04, 0.08], [120.0, 300.0], [0.0, 10.0], [30.0, 60.0]
    else:
        kps = [0.01, 0.02, 0.03, 0.045, 0.07, 0.1]
        tis = [60.0, 120.0, 240.0, 480.0]
        tds = [0.0, 3.0, 10.0, 30.0]
        taus = [30.0, 60.0, 90.0]
    with Progress() as bar:
        task = bar.add_task("PID grid", total=len(kps) * len(tis) * len(tds) * len(taus))
        scores = pid_grid_search(kps, tis, tds, taus, progress=lambda k, n: bar.update(task, completed=k))
    table = Table(title="PID grid search (best first)")
    for col in ("kp mg/s/BIS", "Ti s", "Td s", "ref tau s", "mean IAE", "noisy IAE", "min nadir", "max TT min", "max ss err", "objective"):
        table.add_column(col, justify="right")
    for s in scores[:10]:
        table.add_row(f"{s.kp_mg_per_s_per_bis:g}", f"{s.ti_s:g}", f"{s.td_s:g}", f"{s.ref_tau_s:g}", f"{s.mean_iae_bis_min:.2f}", f"{s.mean_iae_noisy_bis_min:.2f}",
                      f"{s.min_nadir_bis:.2f}", f"{s.max_tt_min:.2f}", f"{s.max_ss_error_bis:.3f}", f"{s.objective:.2f}")
    Console().print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main("--coarse" in sys.argv[1:]))
