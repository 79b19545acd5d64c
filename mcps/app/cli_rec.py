"""Recorder and recording commands of `mcps`: record, info, recover, replay, audit.

A RecordingError (an McpsError) ends a command with its message and exit code 2 (see mcps.app.cli)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional, cast

import typer

from mcps.app.cli_options import VerboseOpt, console, fail, setup_logging, zenoh_options
from mcps.core.messages import Clock
from mcps.core.net import ZenohOptions
from recorder.writer import RecorderConfig


@zenoh_options
def record(
    out: Path = typer.Option(Path("session.mcap"), "--out", "-o", help="MCAP file to write."),
    room: str = typer.Option(RecorderConfig.room, "--room", help="Room to record ('*' for every room)."),
    dev_id: str = typer.Option(RecorderConfig.dev_id, "--id", help="The recorder's device id."),
    flush_s: float = typer.Option(RecorderConfig.flush_s, "--flush-s",
                                  help="Write a chunk at least this often (crash safety)."),
    compression: str = typer.Option(RecorderConfig.compression, "--compression", help="zstd, lz4 or none."),
    split_min: Optional[float] = typer.Option(None, "--split-min",
                                              help="Start a new file every N minutes (of case time in a lockstep "
                                                   "session; default: one file per session)."),
    split_mb: Optional[float] = typer.Option(None, "--split-mb", help="Start a new file every N MB (default: no "
                                                                      "size limit)."),
    case_config: str = typer.Option(RecorderConfig.case_config, "--case-config",
                                    help="Run configuration (JSON) to store in the file."),
    clock: str = typer.Option(RecorderConfig.clock, "--clock",
                              help="The session's clock: sim (lockstep; MCAP log and publish times are case time, "
                                   "from 0) or wall (receive time and the sender's stamp)."),
    verbose: bool = VerboseOpt, *, net: ZenohOptions,
) -> None:
    """Record every key of a room into one MCAP file per session."""
    from recorder.writer import main
    setup_logging(verbose)
    if compression not in ("zstd", "lz4", "none"):
        fail("--compression must be zstd, lz4 or none")
    if not flush_s > 0:
        fail("--flush-s must be positive")
    if clock not in ("sim", "wall"):
        fail("--clock must be sim or wall")
    main(RecorderConfig(out, room=room, dev_id=dev_id, flush_s=flush_s, compression=compression,
                        clock=cast(Clock, clock),
                        split_s=split_min * 60 if split_min else None,
                        split_bytes=int(split_mb * 1e6) if split_mb else None, case_config=case_config, net=net))


def info(file: Path = typer.Argument(..., help="MCAP recording.")) -> None:
    """Duration, channels, gaps, alarms, devices, each pump's drug and dose, and the case's metrics of a recording."""
    from rich.markup import escape as rich_escape
    from rich.table import Table

    from mcps.app.report import metrics_table
    from recorder.info import concentration_text, patient_weight_kg, summarise
    from recorder.reading import load
    s = summarise(load(file))
    c = console()
    case = s.time_base == "case"
    when = f"case time {s.start_s:.1f}-{s.start_s + s.duration_s:.1f} s" if case else "receive time"
    c.print(f"[bold]{file}[/bold]  session {s.session.get('session_id', '?')}  room {s.session.get('room', '?')}  "
            f"duration {s.duration_s:.1f} s ({when})  {'complete' if s.complete else '[yellow]PARTIAL[/yellow]'}")
    if not s.complete:
        c.print(f"[yellow]partial recording:[/yellow] {rich_escape(s.problem)}; what came before it is shown")
    for conflict in s.clock_conflicts:
        c.print(f"[yellow]clock conflict:[/yellow] {rich_escape(conflict)}")
    t = Table(title="channels (rates in case time)" if case else "channels")
    for col in ("topic", "type", "messages", "rate Hz"):
        t.add_column(col, justify="right" if col in ("messages", "rate Hz") else "left")
    for topic, typ, n, hz in s.channels:
        t.add_row(topic, typ, str(n), f"{hz:.2f}")
    c.print(t)
    c.print(f"gaps: {len(s.gaps)}" + "".join(f"\n  {g.t_s:.1f} s {g.key}: {g.detail}" for g in s.gaps))
    c.print(f"invalid messages: {s.invalid} refused by the recorder, {s.undecodable} undecodable in the file")
    c.print(f"alarms: {len(s.alarms)}" + "".join(
        f"\n  {a.t_s:.1f} s \\[{a.priority}] {a.source} {a.condition}: {a.text}"  # \\[: a bracket, not rich markup
        f"{'' if a.active else ' (cleared)'}" for a in s.alarms[:50]))
    c.print("devices: " + ", ".join(f"{k} ({d.get('detail.algorithm') or d.get('drug') or d.get('detail.patient') or ''})"
                                     for k, d in sorted(s.devices.items())))
    for p in s.presence:
        c.print(f"  {p.t_s:8.2f} s {p.event:13s} {p.key}")
    if s.pumps:
        weight = patient_weight_kg(s.devices)
        pumps = Table(title="drugs given (up to the end of case)")
        for col in ("pump", "drug", "syringe", "dose", "statuses", "case time s"):
            pumps.add_column(col, justify="right" if col in ("dose", "statuses", "case time s") else "left")
        for pd in s.pumps:
            pumps.add_row(pd.pump, pd.drug, concentration_text(pd.drug, pd.concentration_mg_per_ml),
                          pd.dose_text(weight), str(pd.statuses), f"{pd.first_t_s:.0f}-{pd.last_t_s:.0f}")
        c.print(pumps)
    if s.metrics is not None:
        c.print(metrics_table([("case", s.metrics)], title="case metrics", basis=s.metrics_basis,
                              target0_bis=s.target0_bis))


def recover(file: Path = typer.Argument(..., help="MCAP recording whose writer was killed."),
            out: Optional[Path] = typer.Option(None, "--out", "-o", help="File to write (default: FILE's name with "
                                                                       "-recovered.mcap).")) -> None:
    """Rebuild a valid MCAP file from a recording whose writer was killed before finishing."""
    from recorder.reading import recover as do_recover
    dst = out or file.with_name(file.stem + "-recovered.mcap")
    n, rec = do_recover(file, dst)
    typer.echo(f"{n} messages written to {dst}" + (" (source was already complete)" if rec.complete else
                                                    f"\n  partial source: {rec.problem}; written: what came before it"))


@zenoh_options
def replay(
    file: Path = typer.Argument(..., help="MCAP recording."),
    speed: float = typer.Option(1.0, "--speed", help="Playback speed: 1 = the recorded pace, 10 = ten times faster."),
    start: float = typer.Option(0.0, "--start", help="Case seconds in a lockstep recording; in a wall-clock one, "
                                                    "seconds from the first message."),
    end: Optional[float] = typer.Option(None, "--end", help="As --start: the last second to replay (default: the "
                                                            "recording's end)."),
    key: Optional[str] = typer.Option(None, "--key", help="Only keys intersecting this key expression (default: "
                                                          "every key)."),
    room: Optional[str] = typer.Option(None, "--room", help="Replay into another room (default: the recorded room)."),
    loop: bool = typer.Option(False, "--loop", help="Start again from --start at the end, until stopped (default: "
                                                    "once)."),
    announce: bool = typer.Option(True, "--announce/--no-announce", help="Announce the recorded devices."),
    *, net: ZenohOptions,
) -> None:
    """Republish a recording on Zenoh with its original timing (case time / --speed for a lockstep recording)."""

    from mcps.core.net import StopEvent, install_stop_handlers
    from recorder.reading import load
    from recorder.replay import ReplayOptions
    from recorder.replay import replay as do_replay
    if not speed > 0:
        fail("--speed must be positive")
    if room is not None:
        from mcps.core import keys
        keys.room_all(room)  # InvalidKey (an McpsError) names what is wrong with it
    rec = load(file)
    if not rec.complete:
        typer.echo(f"partial recording: {rec.problem}; replaying what came before it", err=True)
    stop = StopEvent()
    install_stop_handlers(stop)
    n = do_replay(rec, ReplayOptions(speed=speed, start_s=start, end_s=end, key_filter=key, room=room, loop=loop,
                                     announce=announce), net, stop=stop)
    typer.echo(f"replayed {n} messages")


def audit(file: Path = typer.Argument(..., help="MCAP recording."),
          controller_id: Optional[str] = typer.Option(None, "--controller", help="Id of the controller to audit "
                                                      "(default: the first one configured in the recording).")) -> None:
    """Re-run the recorded controller on the recorded inputs; 'verified' or the first divergence."""
    from mcps.app.audit import audit as do_audit
    from recorder.reading import load
    res = do_audit(load(file), controller_id)
    typer.echo(res.describe())
    if not res.verified:
        raise typer.Exit(1)


def report(file: Path = typer.Argument(..., help="MCAP recording."),
           out: Optional[Path] = typer.Option(None, "--out", "-o", help="HTML file to write (default: the recording's "
                                                                       "path with .html).")) -> None:
    """The anaesthesia record of a recording as one self-contained HTML page (plots, events, alarms, metrics,
    audit, devices)."""
    from mcps.app.record_html import write_report
    typer.echo(str(write_report(file, out)))


COMMANDS = {"record": record, "info": info, "recover": recover, "replay": replay, "audit": audit, "report": report}
