"""Where things go in the Rerun viewer: the entity paths of every shown signal and the blueprint.

One entity per device, so several monitors or pumps show as several lines:

    bis/measured/<monitor>, bis/clean/<patient>,  BIS measured (a gap where invalid) and the simulation's
    bis/target/<controller>,                       truth (drug effect + stimulation); target; the band
    bis/band/lower|upper/<controller>              (target in force +- 5)
    bis/marks/alarm|operator|fault|limit           event markers above the BIS scale
    infusion/rate_ml_per_h/<pump>                  pump rate, mL/h (step line)
    infusion/mg_per_kg_per_h/delivered/<pump>,
    infusion/mg_per_kg_per_h/requested/<controller>   drug rate per kg of the patient's weight
    dose/infused_mg/<pump>                         cumulative dose, mg
    concentration/cp|ce/<patient>,
    concentration/target_ce|model_ce/<controller>  ug/mL
    innovation/<controller>, stimulation/<patient> each on an axis of its own
    remifentanil/rate_ml_per_h/<pump>,             a remifentanil pump's rate (mL/h), its delivery and the
    remifentanil/ug_per_kg_per_min/delivered/<pump>,  controller's request in ug/kg/min, the cumulative dose
    remifentanil/ug_per_kg_per_min/requested/<controller>,  (ug) and the two-drug patient's remifentanil Cp
    remifentanil/dose_ug/<pump>,                   and Ce (ng/mL); only in a two-drug case (`has_remifentanil`:
    remifentanil/concentration/cp|ce/<patient>     a propofol-only view has no remifentanil entity or panel)
    controller_mode/<controller>,                  lanes (state timelines): the controller's mode, the BIS
    bis_signal/<monitor>, alarms/<room>            signal, the room's highest active alarm;
    devices/<room>                                 the device strip (all present, which are absent)
    numerics/bis|controller|infusion|remifentanil|ce/<device>   the current numbers (markdown, at the time
                                                   cursor; infusion: propofol's pump, remifentanil: its own)
    header/<room>                                  the case header (static markdown)
    metrics                                        the case metrics and their basis (static markdown)
    events/alarms|case|operator|pumps|signal|data  clinical text logs; events/recorder: housekeeping

`<device>` is the device id when the source can only hold one room (a recording of one room, a live
view of one room) and `<room>.<id>` when it can hold several (a recording made with `--room '*'`, a
live view of every room): `entity_path` is the one place that decides, for the converter and the live
view alike, so two rooms' `pump1` never merge into one line.

Two timelines: `case_time` (a duration, the messages' `t_s`, from 0) and `wall_time` (a timestamp, the
receive time: the recorder's `log_time`, or the live view's own).
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import rerun.blueprint as rrb
import rerun.blueprint.encodings as rrbe

from mcps.core import keys

APP_ID = "anesthesia-mcps"
CASE = "case_time"
WALL = "wall_time"
BIS_RANGE = (0.0, 104.0)  # the BIS scale, with room above 100 for the event markers
MARK_Y = 102.0

# signals: an entity is `<signal>/<device>` (see entity_path)
BIS_MEASURED = "bis/measured"
BIS_TRUTH = "bis/clean"  # (sorts before bis/measured: drawn under it)
BIS_TARGET = "bis/target"
BAND_LOWER, BAND_UPPER = "bis/band/lower", "bis/band/upper"
MARK_ALARM, MARK_OPERATOR, MARK_FAULT, MARK_LIMIT = "bis/marks/alarm", "bis/marks/operator", "bis/marks/fault", "bis/marks/limit"
RATE_ML_PER_H = "infusion/rate_ml_per_h"
DELIVERED_MG_KG_H = "infusion/mg_per_kg_per_h/delivered"
REQUESTED_MG_KG_H = "infusion/mg_per_kg_per_h/requested"
INFUSED_MG = "dose/infused_mg"
CP = "concentration/cp"
CE = "concentration/ce"
TARGET_CE = "concentration/target_ce"
MODEL_CE = "concentration/model_ce"
INNOVATION = "innovation"
STIMULATION = "stimulation"
REMIFENTANIL = "remifentanil"  # every remifentanil signal is under it (a two-drug case)
REMI_RATE_ML_PER_H = "remifentanil/rate_ml_per_h"
REMI_DELIVERED_UG_KG_MIN = "remifentanil/ug_per_kg_per_min/delivered"
REMI_REQUESTED_UG_KG_MIN = "remifentanil/ug_per_kg_per_min/requested"
REMI_INFUSED_UG = "remifentanil/dose_ug"
REMI_CP = "remifentanil/concentration/cp"
REMI_CE = "remifentanil/concentration/ce"
PRESENCE = "presence"  # (kept for entity_path: the kind is part of a presence path)

# lanes: `<lane>/<device>`, or `<lane>/<room>` for the room's own (room_lane)
LANE_MODE = "controller_mode"
LANE_SIGNAL = "bis_signal"
LANE_ALARMS = "alarms"
LANE_DEVICES = "devices"
LANES = (LANE_MODE, LANE_SIGNAL, LANE_ALARMS)  # (faults: markers, and the signal lane shows their effect)

# numerics: markdown documents at the time cursor
NUM_BIS = "numerics/bis"
NUM_CONTROLLER = "numerics/controller"
NUM_INFUSION = "numerics/infusion"
NUM_REMIFENTANIL = "numerics/remifentanil"
NUM_CE = "numerics/ce"
HEADER = "header"
METRICS = "metrics"  # the case metrics (static markdown: the converter's, from the recording)

# text logs: one entity each, every device's lines in it
ALARMS = "events/alarms"
CASE_EVENTS = "events/case"
PUMP_EVENTS = "events/pumps"
OPERATOR_EVENTS = "events/operator"
SIGNAL_EVENTS = "events/signal"
DATA_EVENTS = "events/data"
RECORDER_EVENTS = "events/recorder"
CLINICAL_EVENTS = (ALARMS, CASE_EVENTS, OPERATOR_EVENTS, SIGNAL_EVENTS, PUMP_EVENTS, DATA_EVENTS)
HOUSEKEEPING_EVENTS = (RECORDER_EVENTS,)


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


def has_remifentanil(entities: Iterable[str]) -> bool:
    """Whether a view holds a remifentanil signal (then its blueprint has the remifentanil panels)."""
    return any(e == REMIFENTANIL or e.startswith(REMIFENTANIL + "/") or e.startswith(NUM_REMIFENTANIL + "/")
               for e in entities)


def room_lane(signal: str, room: str) -> str:
    """The entity of a room's own row (its alarm lane, its device strip, its header): `<signal>/<room>`."""
    return f"{signal}/{room}"


_WHOLE_CASE = rrb.TimeRange(start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())


def _axis() -> rrb.TimeAxis:
    """The shared case-time axis: the whole case, linked (zoom or pan one plot or lane: all follow)."""
    return rrb.TimeAxis(view_range=_WHOLE_CASE)


def _plot(origin: str, name: str, y_range: tuple[float, float] | None = None, contents: str | list[str] = "$origin/**",
          legend: bool = False) -> rrb.TimeSeriesView:
    """A plot whose title names what each colour is: the legend is off (it would cover the latest minutes)
    unless several rooms share the plot, when it sits in the bottom-right corner."""
    return rrb.TimeSeriesView(
        origin=origin, name=name, contents=contents, axis_x=_axis(),
        axis_y=rrb.ScalarAxis(range=y_range, zoom_lock=True) if y_range else None,
        plot_legend=rrb.PlotLegend("RightBottom", visible=legend))


def _log(name: str, contents: list[str]) -> rrb.TextLogView:
    """A text log of the case: level and text (each line starts with its case time as m:ss)."""
    kinds = rrbe.TextLogColumnKind
    return rrb.TextLogView(
        origin="/events", contents=contents, name=name,
        columns=rrb.TextLogColumns(
            timeline_columns=[rrbe.TimelineColumn(CASE, visible=False)],
            text_log_columns=[rrbe.TextLogColumn(kinds.LogLevel), rrbe.TextLogColumn(kinds.Body),
                              rrbe.TextLogColumn(kinds.EntityPath, visible=False)]))


def _numbers(origin: str, name: str) -> rrb.TextDocumentView:
    """A markdown document without a title bar (its text says what it is)."""
    return rrb.TextDocumentView(origin=origin, name=name, titlebar=False)


# rows of the main column; the numerics column beside it shares them, so each number sits by its plot
_ROWS = [4.1, 2.8, 1.5, 1.6]
_ROWS_TWO_DRUGS = [2.8, 3.1, 1.6, 1.6, 1.7]  # a remifentanil row below propofol's infusion (lanes and BIS give way)


def blueprint(several_rooms: bool = False, two_drugs: bool = False) -> rrb.Blueprint:
    """A clinical display: the case header on top; BIS (target, band, gaps where the signal is lost, event
    markers), the lanes (mode, BIS signal, alarm), infusion (mL/h, mg/kg/h, dose) and
    concentrations (Cp, Ce, model and target Ce; innovation and stimulation apart), on one linked
    case-time axis from 0, with the current numbers beside them; the clinical events below (the recorder's
    housekeeping in a tab behind them) beside the device strip and the case metrics.

    With `two_drugs` (a case with a remifentanil pump: `has_remifentanil`) the propofol panels say propofol,
    and remifentanil has panels of its own beside them: a row below propofol's infusion (mL/h, ug/kg/min
    delivered and requested, cumulative dose in ug) with its numeric, and its Cp and Ce (ng/mL) beside
    propofol's concentrations, in the place of the innovation (a two-drug controller has none). Without it the
    display is the propofol-only one, panel for panel."""
    legend = several_rooms
    if two_drugs:  # (titles short enough for a third of the width: each plot's title names its drug)
        titles = ("Propofol infusion mL/h (pump)", "Propofol mg/kg/h · orange: requested", "Propofol cumulative dose mg",
                  "Propofol ug/mL: Ce orange, Cp red, model purple, target green")
    else:
        titles = ("Infusion mL/h (pump)", "mg/kg/h: delivered blue, requested orange", "Cumulative dose mg",
                  "ug/mL — Ce (orange, wide) · model Ce (purple) · Cp (red) · target Ce (green)")
    infusion = rrb.Horizontal(
        _plot(f"/{RATE_ML_PER_H}", titles[0], legend=legend),
        _plot("/infusion/mg_per_kg_per_h", titles[1], legend=legend),
        _plot("/dose", titles[2], legend=legend),
    )
    concentration = _plot("/concentration", titles[3], legend=legend)
    rows: list[rrb.Container | rrb.View] = [
        _plot("/bis", "BIS — measured (blue, gaps: signal lost or no reading) · target (green) · band target ± 5 (grey) · simulation "
              "truth (light grey) · ▼ alarm ◆ operator ■ fault ▲ target/limit", BIS_RANGE, legend=legend),
        rrb.StateTimelineView(origin="/", contents=[f"+ /{lane}/**" for lane in LANES],
                              name="Controller mode · BIS signal · highest active alarm", time_view=_axis()),
        infusion,
    ]
    numbers: list[rrb.Container | rrb.View] = [_numbers(f"/{NUM_BIS}", "BIS now"), _numbers(f"/{NUM_CONTROLLER}", "Mode, target"),
                                               _numbers(f"/{NUM_INFUSION}", "Infusion now")]
    if two_drugs:
        rows.append(rrb.Horizontal(
            _plot(f"/{REMI_RATE_ML_PER_H}", "Remifentanil infusion mL/h (pump)", legend=legend),
            _plot("/remifentanil/ug_per_kg_per_min", "Remi ug/kg/min · orange: requested", legend=legend),
            _plot(f"/{REMI_INFUSED_UG}", "Remifentanil cumulative dose ug", legend=legend),
        ))
        numbers.append(_numbers(f"/{NUM_REMIFENTANIL}", "Remifentanil now"))
        rows.append(rrb.Horizontal(  # (no innovation: no two-drug controller publishes one)
            concentration,
            _plot("/remifentanil/concentration", "Remifentanil ng/mL: Ce violet, Cp red", legend=legend),
            _plot(f"/{STIMULATION}", "Stimulation +BIS", legend=legend),
            column_shares=[2.4, 2.0, 1.0],
        ))
    else:
        rows.append(rrb.Horizontal(
            concentration,
            _plot(f"/{INNOVATION}", "Innovation ug/mL", legend=legend),
            _plot(f"/{STIMULATION}", "Stimulation +BIS", legend=legend),
            column_shares=[3, 1.3, 1.3],
        ))
    numbers.append(_numbers(f"/{NUM_CE}", "Ce now"))
    shares = _ROWS_TWO_DRUGS if two_drugs else _ROWS
    main = rrb.Vertical(*rows, row_shares=shares)
    events = rrb.Tabs(
        _log("Clinical events", [f"+ /{e}" for e in CLINICAL_EVENTS]),
        _log("Recorder and devices (housekeeping)", [f"+ /{e}" for e in HOUSEKEEPING_EVENTS]),
        active_tab=0)
    devices = rrb.StateTimelineView(origin=f"/{LANE_DEVICES}", name="Devices", time_view=_axis())
    metrics = rrb.TextDocumentView(origin=f"/{METRICS}", name="Case metrics")
    return rrb.Blueprint(
        rrb.Vertical(
            _numbers(f"/{HEADER}", "Case"),
            rrb.Horizontal(main, rrb.Vertical(*numbers, row_shares=shares), column_shares=[5, 1]),
            rrb.Horizontal(events, devices, metrics, column_shares=[2.2, 0.8, 2.0]),
            row_shares=[0.75, 9.35, 2.3] if two_drugs else [0.5, 9.2, 2.6],  # (two drugs: a header of two lines)
        ),
        rrb.TimePanel(state="collapsed", timeline=CASE, play_state="Following"),
        collapse_panels=True,
    )
