"""Where things go in the Rerun viewer: the entity paths of every plotted signal and the blueprint.

One entity per device, so several monitors or pumps show as several lines:

    bis/measured/<monitor>, bis/invalid/<monitor>, bis/true/<patient>, bis/target/<controller>,
    bis/band/lower|upper                          BIS, with the 40-60 general-anaesthesia band
    infusion/rate_ml_per_h/<pump>                 pump rate, mL/h (step line)
    infusion/mg_per_s/delivered/<pump>,
    infusion/mg_per_s/requested/<controller>      drug rate, mg/s: what was delivered vs. asked for
    dose/infused_mg/<pump>                        cumulative dose, mg
    concentration/cp|ce/<patient>,
    concentration/target_ce|model_ce|innovation/<controller>   ug/mL
    presence/<kind>/<device>                      1 while the device's liveliness token exists, else 0
    events/alarms|recorder|pumps|controller|operator           TextLog with levels

`<device>` is the device id when the source can only hold one room (a recording of one room, a live
view of one room) and `<room>.<id>` when it can hold several (a recording made with `--room '*'`, a
live view of every room): `entity_path` is the one place that decides, for the converter and the live
view alike, so two rooms' `pump1` never merge into one line.

Two timelines: `case_time` (a duration, the messages' `t_s`) and `wall_time` (a timestamp, the
receive time: the recorder's `log_time`, or the live view's own).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import rerun.blueprint as rrb
import rerun.blueprint.encodings as rrbe

from mcps.core import keys

APP_ID = "anesthesia-mcps"
CASE = "case_time"
WALL = "wall_time"
BIS_BAND = (40.0, 60.0)  # general anaesthesia

# signals: an entity is `<signal>/<device>` (see entity_path)
BIS_MEASURED = "bis/measured"
BIS_INVALID = "bis/invalid"
BIS_TRUE = "bis/true"
BIS_TARGET = "bis/target"
BAND_LOWER, BAND_UPPER = "bis/band/lower", "bis/band/upper"
RATE_ML_PER_H = "infusion/rate_ml_per_h"
DELIVERED_MG_PER_S = "infusion/mg_per_s/delivered"
REQUESTED_MG_PER_S = "infusion/mg_per_s/requested"
INFUSED_MG = "dose/infused_mg"
CP = "concentration/cp"
CE = "concentration/ce"
TARGET_CE = "concentration/target_ce"
MODEL_CE = "concentration/model_ce"
INNOVATION = "concentration/innovation"
PRESENCE = "presence"

# text logs: one entity each, every device's lines in it
ALARMS = "events/alarms"
PUMP_EVENTS = "events/pumps"
CONTROLLER_EVENTS = "events/controller"
OPERATOR_EVENTS = "events/operator"
RECORDER_EVENTS = "events/recorder"


@dataclass(frozen=True)
class Device:
    """A device as its keys name it: `mcps/<room>/<kind>/<id>/...`."""

    room: str
    kind: str
    id: str

    @classmethod
    def of_key(cls, key: str) -> Device | None:
        """The device publishing on (or announced by) `key`; None for a key that is not one of ours."""
        try:
            room, kind, dev, _ = keys.parse(key)
        except keys.InvalidKey:
            return None
        return cls(room, kind, dev)


def device_label(device: Device, several_rooms: bool) -> str:
    """How a device is named in entity paths and legends: its id, or `<room>.<id>` when the source can
    hold several rooms (key segments are already valid entity-path parts: letters, digits, `_ . -`)."""
    return f"{device.room}.{device.id}" if several_rooms else device.id


def entity_path(signal: str, device: Device, several_rooms: bool) -> str:
    """The entity of one device's signal (room, kind, id, signal -> path): the only place that builds one.

    The kind is part of the path only where a signal is shared by every kind (presence); elsewhere the
    signal itself belongs to one kind (`bis/measured` is a monitor's)."""
    label = device_label(device, several_rooms)
    if signal == PRESENCE:
        return f"{PRESENCE}/{device.kind}/{label}"
    return f"{signal}/{label}"


_WHOLE_CASE = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())


def _plot(origin: str, name: str, y_range: tuple[float, float] | None = None, legend: Literal["RightTop", "RightBottom"] | None = None
          ) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        origin=origin, name=name,
        axis_x=rrb.TimeAxis(view_range=_WHOLE_CASE),  # zoom or pan one plot: all follow
        axis_y=rrb.ScalarAxis(range=y_range, zoom_lock=True) if y_range else None,
        plot_legend=rrb.PlotLegend(corner=legend) if legend else None)


def _log(name: str, contents: str | list[str]) -> rrb.TextLogView:
    """A text log of the case: case time, level and text (the entity path says nothing a reader needs)."""
    kinds = rrbe.TextLogColumnKind
    return rrb.TextLogView(
        origin="/events", contents=contents, name=name,
        columns=rrb.TextLogColumns(
            timeline_columns=[rrbe.TimelineColumn(CASE)],
            text_log_columns=[rrbe.TextLogColumn(kinds.LogLevel), rrbe.TextLogColumn(kinds.Body),
                              rrbe.TextLogColumn(kinds.EntityPath, visible=False)]))


def blueprint() -> rrb.Blueprint:
    """The anaesthesia timeline: BIS on top, drug delivery, concentrations, then events and presence,
    all on one linked case-time axis; alarms and mode changes apart from the devices' comings and goings."""
    return rrb.Blueprint(
        rrb.Vertical(
            _plot("/bis", "BIS (band 40-60)", (0.0, 100.0), legend="RightTop"),
            rrb.Horizontal(
                _plot("/infusion/rate_ml_per_h", "Infusion rate (mL/h)", legend="RightTop"),
                _plot("/infusion/mg_per_s", "Drug rate (mg/s): delivered vs requested", legend="RightTop"),
                _plot("/dose", "Cumulative dose (mg)", legend="RightBottom"),
            ),
            _plot("/concentration", "Concentrations (ug/mL): Cp, Ce, controller", legend="RightTop"),
            rrb.Horizontal(
                _log("Alarms, controller modes, refusals, operator",
                     [f"+ /{e}" for e in (ALARMS, CONTROLLER_EVENTS, PUMP_EVENTS, OPERATOR_EVENTS)]),
                _log("Devices and recorder", f"+ /{RECORDER_EVENTS}"),
                _plot(f"/{PRESENCE}", "Device presence (1 = alive)", (-0.1, 1.1), legend="RightBottom"),
                column_shares=[5, 3, 3],
            ),
            row_shares=[3, 2, 3, 2],
        ),
        rrb.TimePanel(state="collapsed", timeline=CASE, play_state="Paused"),
        collapse_panels=True,
    )
