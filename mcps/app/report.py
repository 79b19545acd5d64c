"""Terminal tables of case metrics (rich)."""
from __future__ import annotations

import math

from rich.table import Table

from mcps.core.metrics import CaseMetrics

COLUMNS = (("TT<55 min", "tt_min"), ("TT50 min", "tt50_min"), ("nadir", "nadir_bis"), ("US", "undershoot_bis"),
           ("ST10 min", "st10_min"), ("ST20 min", "st20_min"), ("IAE BIS·min", "iae_bis_min"),
           ("dose mg", "total_dose_mg"), ("MDPE %", "mdpe_pct"), ("MDAPE %", "mdape_pct"),
           ("wobble %", "wobble_pct"), ("div %/h", "divergence_pct_per_h"), ("ss err", "ss_error_bis"))


def fmt(v: float) -> str:
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.2f}"


def metrics_table(rows: list[tuple[str, CaseMetrics]], title: str = "") -> Table:
    """One column per metric; a single case is shown as metric/value rows so it fits a terminal."""
    if len(rows) == 1:
        t = Table(title=title or None)
        t.add_column("metric")
        t.add_column(f"patient {rows[0][0]}", justify="right")
        for head, f in COLUMNS:
            t.add_row(head, fmt(getattr(rows[0][1], f)))
        return t
    t = Table(title=title or None)
    t.add_column("patient")
    for head, _ in COLUMNS:
        t.add_column(head, justify="right")
    for name, m in rows:
        t.add_row(name, *(fmt(getattr(m, f)) for _, f in COLUMNS))
    return t
