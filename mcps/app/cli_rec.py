"""Recorder and recording commands of `mcps`: record, info, recover, replay, audit, view."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from mcps.app.cli import app
from mcps.app.cli_net import ConfigOpt, ConnectOpt, ListenOpt, ModeOpt, VerboseOpt, fail, net_options, setup_logging
from recorder.reading import RecordingError


@app.command()
def record(
    out: Path = typer.Option(Path("session.mcap"), "--out", "-o", help="MCAP file to write."),
    room: str = typer.Option("or1", "--room", help="Room to record ('*' for every room)."),
    dev_id: str = typer.Option("recorder1", "--id"),
    flush_s: float = typer.Option(0.5, "--flush-s", help="Write a chunk at least this often (crash safety)."),
    compression: str = typer.Option("zstd", "--compression", help="zstd, lz4 or none."),
    split_min: Optional[float] = typer.Option(None, "--split-min", help="Start a new file every N minutes."),
    split_mb: Optional[float] = typer.Option(None, "--split-mb", help="Start a new file every N MB."),
    case_config: str = typer.Option("{}", "--case-config", help="Run configuration (JSON) to store in the file."),
    mode: Optional[str] = ModeOpt, connect: Optional[list[str]] = ConnectOpt, listen: Optional[list[str]] = ListenOpt,
    config: Optional[str] = ConfigOpt, verbose: bool = VerboseOpt,
) -> None:
    """Record every key of a room into one MCAP file per session."""
    from recorder.writer import RecorderConfig, main
    setup_logging(verbose)
    if compression not in ("zstd", "lz4", "none"):
        fail("--compression must be zstd, lz4 or none")
    if not flush_s > 0:
        fail("--flush-s must be positive")
    main(RecorderConfig(out, room, dev_id, flush_s, 1 << 20, compression, split_min * 60 if split_min else None,
                        int(split_mb * 1e6) if split_mb else None, case_config, net_options(mode, connect, listen, config)))


@app.command()
def info(file: Path = typer.Argument(..., help="MCAP recording.")) -> None:
    """Duration, channels, gaps, alarms, devices and the case's metrics of a recording."""
    from rich.console import Console
    from rich.table import Table

    from mcps.app.report import metrics_table
    from recorder.info import summarise
    from recorder.reading import load
    try:
        s = summarise(load(file))
    except RecordingError as e:
        fail(str(e))
    c = Console()
    c.print(f"[bold]{file}[/bold]  session {s.session.get('session_id', '?')}  room {s.session.get('room', '?')}  "
            f"duration {s.duration_s:.1f} s  {'complete' if s.complete else '[yellow]no summary (recovered read)[/yellow]'}")
    t = Table(title="channels")
    for col in ("topic", "type", "messages", "rate Hz"):
        t.add_column(col, justify="right" if col in ("messages", "rate Hz") else "left")
    for topic, typ, n, hz in s.channels:
        t.add_row(topic, typ, str(n), f"{hz:.2f}")
    c.print(t)
    c.print(f"gaps: {len(s.gaps)}" + "".join(f"\n  {g.t_s:.1f} s {g.key}: {g.detail}" for g in s.gaps))
    c.print(f"invalid messages: {s.invalid} refused by the recorder, {s.undecodable} undecodable in the file")
    c.print(f"alarms: {len(s.alarms)}" + "".join(
        f"\n  {a.t_s:.1f} s [{a.priority}] {a.source} {a.condition}: {a.text}"
        f"{'' if a.active else ' (cleared)'}" for a in s.alarms[:50]))
    c.print("devices: " + ", ".join(f"{k} ({d.get('detail.algorithm') or d.get('drug') or d.get('detail.patient') or ''})"
                                     for k, d in sorted(s.devices.items())))
    for p in s.presence:
        c.print(f"  {p.t_s:8.2f} s {p.event:13s} {p.key}")
    if s.metrics is not None:
        c.print(metrics_table([("case", s.metrics)], title="case metrics (measured BIS)"))


@app.command()
def recover(file: Path = typer.Argument(...), out: Optional[Path] = typer.Option(None, "--out", "-o")) -> None:
    """Rebuild a valid MCAP file from a recording whose writer was killed before finishing."""
    from recorder.reading import recover as do_recover
    dst = out or file.with_name(file.stem + "-recovered.mcap")
    try:
        n, complete = do_recover(file, dst)
    except RecordingError as e:
        fail(str(e))
    typer.echo(f"{n} messages written to {dst}" + ("" if not complete else " (source was already complete)"))


@app.command()
def replay(
    file: Path = typer.Argument(...),
    speed: float = typer.Option(1.0, "--speed"),
    start: float = typer.Option(0.0, "--start", help="Offset in seconds from the first message."),
    end: Optional[float] = typer.Option(None, "--end"),
    key: Optional[str] = typer.Option(None, "--key", help="Only keys intersecting this key expression."),
    room: Optional[str] = typer.Option(None, "--room", help="Replay into another room."),
    loop: bool = typer.Option(False, "--loop"),
    announce: bool = typer.Option(True, "--announce/--no-announce", help="Announce the recorded devices."),
    mode: Optional[str] = ModeOpt, connect: Optional[list[str]] = ConnectOpt, listen: Optional[list[str]] = ListenOpt,
    config: Optional[str] = ConfigOpt,
) -> None:
    """Republish a recording on Zenoh with its original timing."""
    import threading

    from mcps.core.net import install_stop_handlers
    from recorder.reading import load
    from recorder.replay import ReplayOptions
    from recorder.replay import replay as do_replay
    if not speed > 0:
        fail("--speed must be positive")
    if room is not None:
        from mcps.core import keys
        try:
            keys.info(room, "pump", "x")
        except keys.InvalidKey as e:
            fail(str(e))
    try:
        rec = load(file)
    except RecordingError as e:
        fail(str(e))
    stop = threading.Event()
    install_stop_handlers(stop)
    try:
        n = do_replay(rec, ReplayOptions(speed, start, end, key, room, loop, announce),
                      net_options(mode, connect, listen, config), stop=stop)
    except ValueError as e:
        fail(str(e))
    typer.echo(f"replayed {n} messages")


@app.command()
def audit(file: Path = typer.Argument(...), controller_id: Optional[str] = typer.Option(None, "--controller")) -> None:
    """Re-run the recorded controller on the recorded inputs; 'verified' or the first divergence."""
    from mcps.app.audit import audit as do_audit
    from recorder.reading import load
    try:
        res = do_audit(load(file), controller_id)
    except RecordingError as e:
        fail(str(e))
    if res.verified:
        typer.echo(f"verified: {res.samples} controller samples re-computed bit for bit")
    else:
        typer.echo(f"NOT verified after {res.samples} samples: {res.first_divergence}")
        raise typer.Exit(1)
