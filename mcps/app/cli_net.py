"""Device, controller and router commands of `mcps` (the networked system; `mcps cmd` is cli_operator's).

Argument parsing only: each command builds its process's configuration by keyword, every default
taken from that configuration (stated once, there), and calls the process's `main(config)`. The Zenoh
options are the one group of `mcps.app.cli_options`.
"""
from __future__ import annotations

import dataclasses
import json
import logging
from typing import Optional

import typer

from controller.discovery import Binding
from controller.node import ControllerNodeConfig
from controller.operator import ClinicalLimits
from devices.monitor.node import MonitorNodeConfig
from devices.patient.model import DEFAULT_PATIENT_ID
from devices.patient.node import PatientNodeConfig
from devices.pump.library import DRUG_LIBRARY, library_default
from devices.pump.model import DrugLibraryEntry
from devices.pump.node import PumpNodeConfig
from devices.pump.safety import SafetyConfig
from mcps.app.cli_options import (
    AwaitRecOpt,
    ClockOpt,
    FollowClockOpt,
    RoomOpt,
    SpeedOpt,
    VerboseOpt,
    check_clock,
    fail,
    setup_logging,
    zenoh_options,
)
from mcps.core.net import (
    DEFAULT_DT_S,
    DEFAULT_INGRESS_LIMIT_HZ,
    StopEvent,
    ZenohOptions,
    ingress_limits,
    install_stop_handlers,
    open_session,
)

log = logging.getLogger("mcps")

DtOpt = typer.Option(DEFAULT_DT_S, "--dt", help="Sample period in seconds.")
ROUTER_LISTEN = "tcp/0.0.0.0:7447"  # what `mcps router` listens on unless told otherwise
TRUTH_HELP = ("The patient's PK-PD (the controller keeps its own model): schnider (Schnider PK, the Table 1 "
              "patient's Hill PD), eleveld (Eleveld 2018 PK and BIS) or schnider-bouillon (Schnider PK, "
              "Bouillon 2004 BIS); the last two typical unless --truth-seed draws them.")


DISTURBANCE_HELP = ("Surgical stimulation added to the BIS: none, step (+10 from minute 10 to 20), struys (Struys "
                    "et al. 2004, 56 min) or struys-repeat (the same every 60 min).")


@zenoh_options
def patient(
    patient_id: int = typer.Option(DEFAULT_PATIENT_ID, "--patient", help="Table 1 patient (1-13)."),
    dev_id: str = typer.Option(PatientNodeConfig.dev_id, "--id", help="The patient's device id."), room: str = RoomOpt,
    clock: str = ClockOpt,
    speed: float = SpeedOpt, dt: float = DtOpt,
    duration_min: float = typer.Option(PatientNodeConfig.duration_s / 60.0, "--duration-min",
                                       help="Length of the case in minutes (case time); the patient then ends it."),
    pump_id: str = typer.Option(PatientNodeConfig.pump_id, "--pump",
                                help="Id of the propofol pump whose delivery it follows (default: the room's pump "
                                     "whose status names propofol, or its single pump)."),
    remifentanil_pump: str = typer.Option(PatientNodeConfig.remifentanil_pump, "--remifentanil-pump",
                                          help="A two-drug patient: the id of its remifentanil pump, or 'any' for the "
                                               "room's pump whose status names remifentanil. In lockstep it steps "
                                               "once both pumps delivered the step.",
                                          show_default="none: a propofol-only patient"),
    remifentanil_model: str = typer.Option(PatientNodeConfig.remifentanil_model, "--remifentanil-model",
                                           help="Remifentanil PK of a two-drug patient: minto (Minto 1997) or "
                                                "eleveld (Eleveld 2017)."),
    disturbance: str = typer.Option(PatientNodeConfig.disturbance, "--disturbance",
                                    help=DISTURBANCE_HELP),
    truth: str = typer.Option(PatientNodeConfig.truth, "--truth", help=TRUTH_HELP),
    truth_seed: int | None = typer.Option(PatientNodeConfig.truth_seed, "--truth-seed",
                                          help="Draw the truth model's PK-PD variability with this seed.",
                                          show_default="none: the model's typical values"),
    verbose: bool = VerboseOpt, await_recorder: bool = AwaitRecOpt, *, net: ZenohOptions,
) -> None:
    """Run the virtual patient device (by default Schnider PK + Hill PD of its Table 1 patient; --truth for
    another model), with the stimulation of --disturbance; with --remifentanil-pump a two-drug patient
    (propofol and remifentanil, BIS from the Bouillon 2004 response surface)."""
    from devices.monitor.model import disturbance_by_name
    from devices.patient.model import patient_by_id, truth_patient, two_drug_truth
    from devices.patient.node import main
    from mcps.core.minto import REMIFENTANIL_MODELS
    setup_logging(verbose)
    check_clock(clock, speed)
    disturbance_by_name(disturbance)
    truth_patient(patient_by_id(patient_id), truth, truth_seed)  # a bad --truth / --truth-seed: its message
    if remifentanil_pump:
        two_drug_truth(patient_by_id(patient_id), truth, truth_seed)  # a truth with no two-drug surface: refused
    if remifentanil_model not in REMIFENTANIL_MODELS:
        fail(f"--remifentanil-model {remifentanil_model!r}: choose one of {', '.join(REMIFENTANIL_MODELS)}")
    main(PatientNodeConfig(patient_by_id(patient_id), room=room, dev_id=dev_id, dt_s=dt, clock=clock, speed=speed,
                           duration_s=duration_min * 60.0, net=net, await_recorder=await_recorder, pump_id=pump_id,
                           remifentanil_pump=remifentanil_pump, remifentanil_model=remifentanil_model,
                           disturbance=disturbance, truth=truth, truth_seed=truth_seed))


@zenoh_options
def monitor(
    dev_id: str = typer.Option(MonitorNodeConfig.dev_id, "--id", help="The monitor's device id."), room: str = RoomOpt,
    clock: str = FollowClockOpt,
    dt: float = DtOpt,
    noise_seed: Optional[int] = typer.Option(None, "--noise-seed", show_default="none: no noise",
                                             help="Seed of the BIS noise; without it the BIS has no noise."),
    noise_stream: int = typer.Option(MonitorNodeConfig.noise_stream, "--noise-stream",
                                     help="Noise stream (the in-process runner uses the patient id)."),
    noise_std: float = typer.Option(MonitorNodeConfig.noise_std_bis, "--noise-std",
                                    help="Standard deviation of the BIS noise (with --noise-seed)."),
    patient_id: str = typer.Option(MonitorNodeConfig.patient_id, "--patient",
                                   help="Id of the patient device it measures (default: the room's single patient)."),
    signing_key: str = typer.Option(MonitorNodeConfig.signing_key, "--signing-key",
                                    help="Its own <id>.key file: sign every BIS measurement (a controller started "
                                         "with --keys holding this monitor's <id>.pub acts only on signed ones).",
                                    show_default="none: unsigned"),
    verbose: bool = VerboseOpt, await_recorder: bool = AwaitRecOpt, *, net: ZenohOptions,
) -> None:
    """Run the BIS monitor device (it adds the stimulation its patient's states carry: `mcps patient --disturbance`)."""
    from devices.monitor.node import main
    setup_logging(verbose)
    check_clock(clock)
    main(MonitorNodeConfig(room=room, dev_id=dev_id, dt_s=dt, clock=clock, noise_seed=noise_seed,
                           noise_stream=noise_stream, noise_std_bis=noise_std, net=net,
                           await_recorder=await_recorder, patient_id=patient_id, signing_key=signing_key))


@zenoh_options
def pump(
    dev_id: str = typer.Option(PumpNodeConfig.dev_id, "--id", help="The pump's device id."), room: str = RoomOpt,
    clock: str = ClockOpt,
    speed: float = SpeedOpt, dt: float = DtOpt,
    drug_name: str = typer.Option(DrugLibraryEntry.drug, "--drug", help="The drug library entry: propofol (10 mg/mL) "
                                  "or remifentanil (50 ug/mL = 0.05 mg/mL); the four limits below default to it "
                                  "(devices.pump.library)."),
    max_rate: Optional[float] = typer.Option(None, "--max-rate-ml-per-h", help="Drug library maximum rate (mL/h).",
                                             show_default=library_default("max_rate_ml_per_h")),
    concentration: Optional[float] = typer.Option(None, "--concentration-mg-per-ml",
                                                  help="Drug concentration of the syringe (mg/mL).",
                                                  show_default=library_default("concentration_mg_per_ml")),
    max_bolus: Optional[float] = typer.Option(None, "--max-bolus-ml", help="Largest bolus (mL).",
                                              show_default=library_default("max_bolus_ml")),
    max_dose: Optional[float] = typer.Option(None, "--max-dose-mg-per-h", help="Rolling one-hour dose limit (mg).",
                                             show_default=library_default("max_dose_mg_per_h")),
    syringe: float = typer.Option(PumpNodeConfig.syringe_ml, "--syringe-ml", help="Syringe volume at the start (mL)."),
    lease_s: float = typer.Option(SafetyConfig.lease_s, "--lease-s", help="Control lease (case s): the holder keeps "
                                  "it by commanding at least this often."),
    watchdog_s: float = typer.Option(SafetyConfig.watchdog_s, "--watchdog-s", help="Watchdog: a silent controller "
                                     "for this long (case s) sends the pump to its safe state."),
    hold_s: float = typer.Option(SafetyConfig.hold_s, "--hold-s", help="Safe state: the last rate held this long "
                                                                       "(case s)."),
    fallback: float = typer.Option(SafetyConfig.fallback_rate_ml_per_h, "--fallback-ml-per-h",
                                   help="Safe state after the hold: this rate (0 = stop)."),
    keys_dir: Optional[str] = typer.Option(None, "--keys", help="Directory of trusted controllers' public keys "
                                           "(<id>.pub, made by `mcps keygen`): only commands signed by one are "
                                           "accepted. Without it the pump runs unsigned (open mode).",
                                           show_default="none: open mode"),
    standby: Optional[list[str]] = typer.Option(None, "--standby-controller", help="A designated standby: may take "
                                                "the lease at once when its holder dies (repeatable).",
                                                show_default="none"),
    grace_s: float = typer.Option(SafetyConfig.takeover_grace_s, "--takeover-grace-s", help="Seconds after the "
                                  "holder's death before any other controller may take the lease (high alarm)."),
    verbose: bool = VerboseOpt, await_recorder: bool = AwaitRecOpt, *, net: ZenohOptions,
) -> None:
    """Run the infusion pump device (propofol 10 mg/mL by default; --drug remifentanil for the remifentanil pump)."""
    from devices.pump.node import main
    setup_logging(verbose)
    check_clock(clock, speed)
    if drug_name not in DRUG_LIBRARY:
        fail(f"--drug {drug_name!r} is not in the pump's drug library: choose one of {', '.join(DRUG_LIBRARY)}")
    entry = DRUG_LIBRARY[drug_name]
    drug = dataclasses.replace(
        entry, concentration_mg_per_ml=entry.concentration_mg_per_ml if concentration is None else concentration,
        max_rate_ml_per_h=entry.max_rate_ml_per_h if max_rate is None else max_rate,
        max_bolus_ml=entry.max_bolus_ml if max_bolus is None else max_bolus,
        max_dose_mg_per_h=entry.max_dose_mg_per_h if max_dose is None else max_dose)
    safety = SafetyConfig(lease_s=lease_s, watchdog_s=watchdog_s, hold_s=hold_s, fallback_rate_ml_per_h=fallback,
                          standby_controllers=tuple(standby or ()), takeover_grace_s=grace_s)
    main(PumpNodeConfig(room=room, dev_id=dev_id, drug=drug, safety=safety, syringe_ml=syringe, dt_s=dt, clock=clock,
                        speed=speed, net=net, await_recorder=await_recorder, trusted_keys_dir=keys_dir or ""))


@zenoh_options
def controller(
    algorithm: str = typer.Option(ControllerNodeConfig.algorithm, "--algorithm", help="model-based, pid or tci; "
                                  "a two-drug law (miso-pid, miso-mpc) commands a propofol and a remifentanil pump."),
    dev_id: str = typer.Option(ControllerNodeConfig.dev_id, "--id", help="The controller's device id."),
    room: str = RoomOpt, clock: str = FollowClockOpt,
    dt: float = DtOpt,
    target_bis: Optional[float] = typer.Option(None, "--target-bis", show_default="the algorithm's, 50",
                                               help="BIS target of a BIS-guided algorithm."),
    target_ce: Optional[float] = typer.Option(None, "--target-ce", show_default="the algorithm's",
                                              help="TCI effect-site target, ug/mL."),
    plugin: Optional[list[str]] = typer.Option(None, "--plugin", help="Controller plug-in to load first: a module "
                                               "(pkg.module) or a file (path/to/plugin.py); repeatable.",
                                               show_default="none: the built-in algorithms"),
    patient_id: str = typer.Option(Binding.patient, "--patient", help="Id of its patient device (default: the "
                                   "room's only patient)."),
    monitor_id: str = typer.Option(Binding.monitor, "--monitor", help="Id of its BIS monitor (default: the one "
                                   "monitor announcing its patient)."),
    pump_id: str = typer.Option(Binding.pump, "--pump", help="Id of its pump (default: the first compatible); "
                                "a two-drug controller's propofol pump (default: the first announcing propofol)."),
    remifentanil_pump: str = typer.Option("", "--remifentanil-pump", help="A two-drug controller's remifentanil "
                                          "pump (default: the first announcing remifentanil)."),
    operators: Optional[list[str]] = typer.Option(None, "--operator", help="Operator id whose commands it takes; "
                                                  "repeatable (default: operator1)."),
    target_bis_min: float = typer.Option(ClinicalLimits.target_bis_min, "--target-bis-min",
                                         help="Lowest BIS target an operator may set."),
    target_bis_max: float = typer.Option(ClinicalLimits.target_bis_max, "--target-bis-max",
                                         help="Highest BIS target an operator may set."),
    max_bolus_mg: float = typer.Option(ClinicalLimits.max_bolus_mg, "--max-bolus-mg",
                                       help="Largest operator bolus (mg)."),
    max_boluses: int = typer.Option(ClinicalLimits.max_boluses, "--max-boluses",
                                    help="Operator boluses allowed in any window of --bolus-window-s case time."),
    bolus_window_s: float = typer.Option(ClinicalLimits.bolus_window_s, "--bolus-window-s",
                                         help="Window of case time (s) in which at most --max-boluses are given."),
    signing_key: str = typer.Option(ControllerNodeConfig.signing_key, "--signing-key",
                                    help="<id>.key file: sign every pump command and state (mcps keygen).",
                                    show_default="none: unsigned"),
    keys_dir: str = typer.Option(ControllerNodeConfig.trusted_keys_dir, "--keys",
                                 help="Directory of trusted public keys (<id>.pub) of peer controllers and operators: "
                                      "a standby imports only the holder's signed states, operator commands must be "
                                      "signed by a configured operator. Without it: open mode.",
                                 show_default="none: open mode"),
    verbose: bool = VerboseOpt, await_recorder: bool = AwaitRecOpt, *, net: ZenohOptions,
) -> None:
    """Run the plug-and-play controller: finds its room's devices and closes the loop (a two-drug law such as
    miso-pid commands a propofol and a remifentanil pump: controller.miso_node)."""
    from controller.base import available, load_plugin
    from controller.miso import MISO_CONTROLLERS
    from controller.node import main
    setup_logging(verbose)
    check_clock(clock)
    for p in plugin or []:
        load_plugin(p)
    if algorithm not in available() and algorithm not in MISO_CONTROLLERS:
        fail(f"unknown algorithm {algorithm!r}; available: {', '.join([*available(), *sorted(MISO_CONTROLLERS)])}")
    params: dict[str, float] = {}
    if target_bis is not None:
        params["target_bis"] = target_bis
    if target_ce is not None:
        params["target_ce_ug_per_ml"] = target_ce
    limits = ClinicalLimits(operators=tuple(operators) if operators else ClinicalLimits.operators,
                            target_bis_min=target_bis_min, target_bis_max=target_bis_max, max_bolus_mg=max_bolus_mg,
                            max_boluses=max_boluses, bolus_window_s=bolus_window_s)
    if algorithm in MISO_CONTROLLERS:
        from controller import miso_node
        if target_ce is not None:
            fail(f"--target-ce: a two-drug controller ({algorithm}) is BIS-guided")
        miso_node.main(miso_node.MisoNodeConfig(
            algorithm=algorithm, params=params, room=room, dev_id=dev_id, clock=clock, dt_s=dt, net=net,
            await_recorder=await_recorder, binding=Binding(patient=patient_id, monitor=monitor_id, pump=pump_id),
            remifentanil_pump=remifentanil_pump, limits=limits, signing_key=signing_key, trusted_keys_dir=keys_dir))
        return
    main(ControllerNodeConfig(algorithm=algorithm, params=params, room=room, dev_id=dev_id, clock=clock, dt_s=dt,
                              net=net, await_recorder=await_recorder,
                              binding=Binding(patient=patient_id, monitor=monitor_id, pump=pump_id), limits=limits,
                              signing_key=signing_key, trusted_keys_dir=keys_dir))


def schemas(check: bool = typer.Option(False, "--check", help="Only check that schemas/ is current."),
            out: str = typer.Option("schemas", "--out", help="Folder of the schema files.")) -> None:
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


def protocol_doc(check: bool = typer.Option(False, "--check", help="Only check that PROTOCOL.md's generated "
                                                                    "sections are current (exit 2 with a diff if not)."),
                 path: str = typer.Option("PROTOCOL.md", "--path", help="The protocol document to rewrite or check.")) -> None:
    """Rewrite the generated sections of PROTOCOL.md (key table, field tables, constants, examples) from the code."""
    from mcps.core.protocol_doc import check_file, write_file
    if check:
        stale = check_file(path)
        for diff in stale.values():
            typer.echo(diff, err=True)
        if stale:
            fail(f"{path}: generated sections out of date: {', '.join(stale)} (run `mcps protocol-doc`)")
        typer.echo(f"{path} is current")
    else:
        typer.echo(f"{path}: {'rewritten' if write_file(path) else 'already current'}")


@zenoh_options(mode="router")
def router(verbose: bool = VerboseOpt,
           ingress_limit_hz: float = typer.Option(
               0.0, "--ingress-limit-hz",
               help="Per client and signal (BIS, pump and operator commands, controller and patient states): "
                    "at most this many puts a second are routed, the rest dropped (Zenoh's ingress "
                    "downsampling); 0: no limit (lockstep through a router needs none). Wall-clock rooms: "
                    f"{DEFAULT_INGRESS_LIMIT_HZ:g}."),
           *, net: ZenohOptions) -> None:
    """Run a Zenoh router (a router-mode Zenoh session) for deployments across hosts; with no --listen and
    no --config it listens on tcp/0.0.0.0:7447.

    There is no `zenohd` package in the registries this project installs from; a Python session in
    router mode routes for peers and clients the same way."""
    setup_logging(verbose)
    # the ordinary (batching) transport on a router's links: with the low-latency one, a Python router
    # panicked in Zenoh's routing thread once when a host's link came back after a 12 s cut (netns test)
    if ingress_limit_hz < 0:
        fail(f"--ingress-limit-hz must be >= 0, got {ingress_limit_hz:g}")
    limits = (("downsampling", json.dumps(ingress_limits(ingress_limit_hz))),) if ingress_limit_hz else ()
    opts = dataclasses.replace(net, low_latency=False, cfg=(*net.cfg, *limits),
                               listen=net.listen or (() if net.config_file else (ROUTER_LISTEN,)))
    s = open_session(opts)
    stop = StopEvent()
    install_stop_handlers(stop)
    log.warning("router %s up", s.info.zid())
    try:
        stop.wait()
    finally:
        s.close()


COMMANDS = {"patient": patient, "monitor": monitor, "pump": pump, "controller": controller,
            "schemas": schemas, "protocol-doc": protocol_doc, "router": router}
