"""Rerun streams: a `Batch` sent as columns, and the viewer started beside this Python."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from mcps.core.errors import McpsError
from recorder.view.columns import Batch, Style
from recorder.view.layout import CASE, WALL

VIEWER_PORT = 9876


class ViewError(McpsError, RuntimeError):
    """A conversion or live view that cannot be carried out."""

    def __init__(self, what: str, why: str) -> None:
        super().__init__(f"{what}: {why}")


def _archetype(s: Style) -> rr.SeriesLines | rr.SeriesPoints:
    if s.points:
        return rr.SeriesPoints(colors=[s.color], markers=["cross"], marker_sizes=[s.width], names=[s.name])
    return rr.SeriesLines(colors=[s.color], names=[s.name], widths=[s.width],
                          interpolation_mode="StepAfter" if s.step else "Linear")


def _indexes(case_s: np.ndarray, wall_ns: np.ndarray) -> list[rr.TimeColumn]:
    return [rr.TimeColumn(CASE, duration=case_s), rr.TimeColumn(WALL, timestamp=wall_ns.astype("datetime64[ns]"))]


def send(stream: rr.RecordingStream, batch: Batch, sent_styles: set[str]) -> None:
    """Styles (static, once per entity: `sent_styles` remembers), then every column with send_columns."""
    for entity, style in batch.styles.items():
        if entity not in sent_styles:
            stream.log(entity, _archetype(style), static=True)
            sent_styles.add(entity)
    for entity, s in batch.scalars.items():
        if len(s.case_s):
            stream.send_columns(entity, indexes=_indexes(s.case_s, s.wall_ns), columns=rr.Scalars.columns(scalars=s.values))
    for entity, t in batch.texts.items():
        if t.text:
            stream.send_columns(entity, indexes=_indexes(np.asarray(t.case_s, np.float64), np.asarray(t.wall_ns, np.int64)),
                                columns=rr.TextLog.columns(text=t.text, level=t.level))


def spawn_viewer(stream: rr.RecordingStream, bp: rrb.Blueprint, connect: bool = True) -> None:
    """Start a Rerun viewer (the one installed beside this Python, so an unactivated venv works)."""
    exe = Path(sys.executable).with_name("rerun")
    try:
        rr.spawn(port=VIEWER_PORT, connect=connect, memory_limit="75%", default_blueprint=bp if connect else None,
                 executable_path=str(exe) if exe.exists() else None, recording=stream)
    except RuntimeError as e:
        raise ViewError("cannot start the Rerun viewer", str(e).strip().splitlines()[0]) from None


def viewer_url(port: int = VIEWER_PORT) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"
