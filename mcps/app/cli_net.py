"""Device, controller and operator commands of `mcps` (the networked system)."""
from __future__ import annotations

import dataclasses
import logging
import sys
from typing import Optional

import typer

from mcps.app.cli import app
from mcps.core.net import NetError, ZenohOptions

log = logging.getLogger("mcps")

ModeOpt = typer.Option(None, "--mode", help="Zenoh mode: peer, client or router (default: the --config file's, else peer).")
ConnectOpt = typer.Option(None, "--connect", "-e", help="Zenoh endpoint to connect to (repeatable), e.g. tcp/10.0.0.2:7447.")
ListenOpt = typer.Option(None, "--listen", "-l", help="Zenoh endpoint to listen on (repeatable).")
ConfigOpt = typer.Option(None, "--config", "-c", help="Zenoh JSON5 configuration file.")
RoomOpt = typer.Option("or1", "--room", help="Operating room / bed this process belongs to.")
ClockOpt = typer.Option("wall", "--clock", help="wall (real time, paced by --speed) or sim (lockstep).")
SpeedOpt = typer.Option(1.0, "--speed", help="Wall-clock pacing factor (10 = ten times real time).")
DtOpt = typer.Option(1.0, "--dt", help="Sample period in seconds.")
VerboseOpt = typer.Option(False, "--verbose", "-v", help="Log at INFO level.")
AwaitRecOpt = typer.Option(False, "--await-recorder", help="Start publishing only once the room's recorder is visible.")


def setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO if verbose else logging.WARNING, stream=sys.stderr,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")


def net_options(mode: Optional[str], connect: Optional[list[str]], listen: Optional[list[str]], config: Optional[str]) -> ZenohOptions:
    try:
        return ZenohOptions(mode, tuple(connect or ()), tuple(listen or ()), config)
    except NetError as e:
        raise typer.BadParameter(str(e)) from None


def _check_clock(clock: str, speed: float) -> None:
    if clock not in ("wall", "sim"):
        raise typer.BadParameter(f"--clock must be wall or sim, got {clock!r}")
    if not speed > 0:
        raise typer.BadParameter("--speed must be positive")


def fail(msg: str) -> None:
    typer.echo(f"error: {msg}", err=True)
    raise typer.Exit(2)


@app.command()
def patient(
    patient_id: int = typer.Option(13, "--patient", help="Table 1 patient (1-13)."),
    dev_id: str = typer.Option("patient1", "--id"), room: str = RoomOpt, clock: str = ClockOpt, speed: float = SpeedOpt,
    dt: float = DtOpt, duration_min: float = typer.Option(20.0, "--duration-min"),
    mode: Optional[str] = ModeOpt, connect: Optional[list[str]] = ConnectOpt, listen: Optional[list[str]] = ListenOpt,
    config: Optional[str] = ConfigOpt, verbose: bool = VerboseOpt, await_recorder: bool = AwaitRecOpt,
) -> None:
    """Run the virtual patient device (Schnider PK + Hill PD)."""
    from devices.patient.model import PatientError, patient_by_id
    from devices.patient.node import PatientNodeConfig, main
    setup_logging(verbose)
    _check_clock(clock, speed)
    try:
        traits = patient_by_id(patient_id)
        main(PatientNodeConfig(traits, room, dev_id, dt, clock, speed, duration_min * 60.0,
                               net_options(mode, connect, listen, config), await_recorder=await_recorder))
    except (PatientError, NetError, ValueError) as e:
        fail(str(e))


@app.command()
def monitor(
    dev_id: str = typer.Option("monitor1", "--id"), room: str = RoomOpt, clock: str = ClockOpt, dt: float = DtOpt,
    noise_seed: Optional[int] = typer.Option(None, "--noise-seed", help="Seed of the BIS noise (none: no noise)."),
    noise_stream: int = typer.Option(0, "--noise-stream", help="Noise stream (the in-process runner uses the patient id)."),
    noise_std: float = typer.Option(3.0, "--noise-std"),
    disturbance: str = typer.Option("none", "--disturbance", help="none, step or struys."),
    mode: Optional[str] = ModeOpt, connect: Optional[list[str]] = ConnectOpt, listen: Optional[list[str]] = ListenOpt,
    config: Optional[str] = ConfigOpt, verbose: bool = VerboseOpt, await_recorder: bool = AwaitRecOpt,
) -> None:
    """Run the BIS monitor device."""
    from devices.monitor.model import MonitorError, disturbance_by_name
    from devices.monitor.node import MonitorNodeConfig, main
    setup_logging(verbose)
    _check_clock(clock, 1.0)
    try:
        disturbance_by_name(disturbance)
        main(MonitorNodeConfig(room, dev_id, dt, 1, clock, noise_seed, noise_stream, noise_std, disturbance,
                               net_options(mode, connect, listen, config), await_recorder))
    except (MonitorError, NetError, ValueError) as e:
        fail(str(e))


@app.command()
def pump(
    dev_id: str = typer.Option("pump1", "--id"), room: str = RoomOpt, clock: str = ClockOpt, speed: float = SpeedOpt,
    dt: float = DtOpt,
    max_rate: float = typer.Option(1200.0, "--max-rate-ml-per-h"),
    concentration: float = typer.Option(10.0, "--concentration-mg-per-ml"),
    max_bolus: float = typer.Option(30.0, "--max-bolus-ml"),
    max_dose: float = typer.Option(3000.0, "--max-dose-mg-per-h"),
    syringe: float = typer.Option(500.0, "--syringe-ml"),
    lease_s: float = typer.Option(5.0, "--lease-s"), watchdog_s: float = typer.Option(3.0, "--watchdog-s"),
    hold_s: float = typer.Option(10.0, "--hold-s"), fallback: float = typer.Option(0.0, "--fallback-ml-per-h"),
    mode: Optional[str] = ModeOpt, connect: Optional[list[str]] = ConnectOpt, listen: Optional[list[str]] = ListenOpt,
    config: Optional[str] = ConfigOpt, verbose: bool = VerboseOpt, await_recorder: bool = AwaitRecOpt,
) -> None:
    """Run the infusion pump device (propofol 10 mg/mL by default)."""
    from devices.pump.model import DrugLibraryEntry, PumpError
    from devices.pump.node import PumpNodeConfig, main
    from devices.pump.safety import SafetyConfig
    setup_logging(verbose)
    _check_clock(clock, speed)
    try:
        drug = DrugLibraryEntry("propofol", concentration, max_rate, max_bolus, max_dose)
        safety = SafetyConfig(lease_s, watchdog_s, hold_s, fallback)
        main(PumpNodeConfig(room, dev_id, drug, safety, syringe, dt, clock, speed, net_options(mode, connect, listen, config),
                            await_recorder))
    except (PumpError, NetError, ValueError) as e:
        fail(str(e))


@app.command()
def controller(
    algorithm: str = typer.Option("model-based", "--algorithm", help="model-based, pid or tci."),
    dev_id: str = typer.Option("controller1", "--id"), room: str = RoomOpt, clock: str = ClockOpt, dt: float = DtOpt,
    target_bis: Optional[float] = typer.Option(None, "--target-bis"),
    target_ce: Optional[float] = typer.Option(None, "--target-ce", help="TCI effect-site target, ug/mL."),
    mode: Optional[str] = ModeOpt, connect: Optional[list[str]] = ConnectOpt, listen: Optional[list[str]] = ListenOpt,
    config: Optional[str] = ConfigOpt, verbose: bool = VerboseOpt, await_recorder: bool = AwaitRecOpt,
) -> None:
    """Run the plug-and-play controller: finds its room's devices and closes the loop."""
    from controller.base import ControllerError, available
    from controller.node import ControllerNodeConfig, main
    setup_logging(verbose)
    _check_clock(clock, 1.0)
    if algorithm not in available():
        fail(f"unknown algorithm {algorithm!r}; available: {', '.join(available())}")
    params = {}
    if target_bis is not None:
        params["target_bis"] = target_bis
    if target_ce is not None:
        params["target_ce_ug_per_ml"] = target_ce
    try:
        main(ControllerNodeConfig(algorithm, params, room, dev_id, clock, dt, net=net_options(mode, connect, listen, config),
                                  await_recorder=await_recorder))
    except (ControllerError, NetError, ValueError, TypeError) as e:
        fail(str(e))


@app.command()
def cmd(
    action: str = typer.Argument(..., help="set-target-bis VALUE | set-target-ce VALUE | bolus MG | pause | resume | "
                                           "switch-algorithm NAME | ack-alarm ID | fault KIND/ID FAULT on|off"),
    args: Optional[list[str]] = typer.Argument(None),
    room: str = RoomOpt, dev_id: str = typer.Option("operator1", "--id"),
    mode: Optional[str] = ModeOpt, connect: Optional[list[str]] = ConnectOpt, listen: Optional[list[str]] = ListenOpt,
    config: Optional[str] = ConfigOpt,
) -> None:
    """The anaesthetist's hand: send one operator command to the room's controller."""
    from mcps.app.operator import OperatorError, send
    try:
        send(action, list(args or []), room, dev_id, net_options(mode, connect, listen, config))
    except (OperatorError, NetError) as e:
        fail(str(e))


@app.command()
def schemas(check: bool = typer.Option(False, "--check", help="Only check that schemas/ is current."),
            out: str = typer.Option("schemas", "--out")) -> None:
    """Write the JSON Schema files of every message type (generated from mcps.core.messages)."""
    from mcps.core.schema_files import check_files, write_files
    if check:
        stale = check_files(out)
        if stale:
            fail("schema files out of date: " + ", ".join(stale))
        typer.echo("schemas are current")
    else:
        for p in write_files(out):
            typer.echo(p)


from mcps.app import up as _up  # noqa: E402,F401  (registers `mcps up`)


@app.command()
def router(
    listen: Optional[list[str]] = typer.Option(None, "--listen", "-l", help="Endpoint to listen on (default tcp/0.0.0.0:7447)."),
    connect: Optional[list[str]] = ConnectOpt, config: Optional[str] = ConfigOpt, verbose: bool = VerboseOpt,
) -> None:
    """Run a Zenoh router (a router-mode Zenoh session) for deployments across hosts.

    There is no `zenohd` package in the registries this project installs from; a Python session in
    router mode routes for peers and clients the same way."""
    import threading

    from mcps.core.net import install_stop_handlers, open_session
    setup_logging(verbose)
    opts = net_options("router", connect, listen or ([] if config else ["tcp/0.0.0.0:7447"]), config)
    # the ordinary (batching) transport on a router's links: with the low-latency one, a Python router
    # panicked in Zenoh's routing thread once when a host's link came back after a 12 s cut (netns test)
    opts = dataclasses.replace(opts, low_latency=False)
    try:
        s = open_session(opts)
    except NetError as e:
        fail(str(e))
    stop = threading.Event()
    install_stop_handlers(stop)
    log.warning("router %s up", s.info.zid())
    try:
        stop.wait()
    finally:
        s.close()
