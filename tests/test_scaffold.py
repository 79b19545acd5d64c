"""The node scaffold and the command line around it: Node as a context manager with its device detail and
recorder wait in the constructor, the one Zenoh option group (with zenoh's `--cfg KEY:VALUE`), config
built by keyword with each default stated once, one exception root caught by the CLI, and the secured
deployment's queryable rules derived from the queryables the nodes actually declare.

Real Zenoh sessions on tcp/127.0.0.1 (multicast off) and real processes where a command runs."""
from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import pytest
import typer
import zenoh
from conftest import free_port, popen, stop_groups, wait_alive, wait_for
from typer.testing import CliRunner

from controller.node import ControllerNode, ControllerNodeConfig
from devices.monitor.node import MonitorNode, MonitorNodeConfig
from devices.patient.model import DEFAULT_PATIENT_ID, patient_by_id
from devices.patient.node import DEFAULT_DURATION_S, PatientNode, PatientNodeConfig
from devices.pump.library import DRUG_LIBRARY
from devices.pump.model import DrugLibraryEntry
from devices.pump.node import PumpNode, PumpNodeConfig
from devices.pump.safety import SafetyConfig
from mcps.app import secure
from mcps.app.cli import app
from mcps.app.cli_options import zenoh_options
from mcps.app.cli_sim import SimulateConfig
from mcps.app.sim import CaseConfig
from mcps.app.up import CaseSpec
from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import DeviceInfo, decode
from mcps.core.net import NetError, Node, UndeclaredQueryable, ZenohConfigError, ZenohOptions, open_session, zenoh_config
from recorder.writer import Recorder, RecorderConfig

ROOT = Path(__file__).resolve().parents[1]
ROOM = "scaf"


@pytest.fixture
def net(hub) -> ZenohOptions:
    """A peer of the test's hub (conftest), as every node here joins the network."""
    return ZenohOptions(connect=(f"tcp/127.0.0.1:{hub[0]}",))


def query_info(session: zenoh.Session, kind: str, dev: str) -> DeviceInfo:
    key = keys.info(ROOM, kind, dev)
    def get() -> DeviceInfo | None:
        for r in session.get(key, timeout=1.0):
            if r.ok is not None:
                return decode(r.ok.payload.to_bytes(), DeviceInfo, key)  # type: ignore[return-value]
        return None
    return wait_for(get, 10, f"an answer on {key}")


def param_default(command: str, option: str) -> object:
    """The default of `option` of `mcps <command>` as the command line has it."""
    cmd = typer.main.get_command(app).commands[command]  # type: ignore[attr-defined]
    return next(p.default for p in cmd.params if option in p.opts)


# -- Node: context manager, detail and recorder wait through the constructor ----------------------------------
def test_node_as_context_manager_closes_its_session(net):
    with Node("monitor", "cm1", ROOM, net) as node:
        session = node.session
        assert not session.is_closed()
    assert session.is_closed()
    with pytest.raises(RuntimeError, match="leaving"), Node("monitor", "cm2", ROOM, net) as node:
        session = node.session
        raise RuntimeError("leaving")
    assert session.is_closed()  # closed on the way out of a failure too


def test_a_node_whose_setup_fails_is_closed(net):
    node = Node("pump", "cm3", ROOM, net)
    with pytest.raises(UndeclaredQueryable, match="state"), node.closing_on_error():
        node.serve(keys.controller_state(ROOM, "cm3").replace("/controller/", "/pump/"), lambda: [])
    assert node.session.is_closed()


def test_device_detail_is_given_to_the_constructor_and_changed_by_set_detail(net, hub):
    _, session = hub
    with Node("patient", "det1", ROOM, net, detail={"age_yr": "38"},
              fields={"drug": "none"}) as node:
        assert query_info(session, "patient", "det1").detail == {"age_yr": "38"}
        node.set_detail(sex="F")
        info = query_info(session, "patient", "det1")
        assert info.detail == {"age_yr": "38", "sex": "F"} and info.drug == "none"
        node.set_detail({"only": "this"}, replace=True)
        assert query_info(session, "patient", "det1").detail == {"only": "this"}
        with pytest.raises(TypeError):
            node.detail["x"] = "1"  # type: ignore[index]  # read-only: set_detail is the one way
        with pytest.raises(NetError, match="is text"):
            node.set_detail(weight=65)  # type: ignore[arg-type]
    with pytest.raises(NetError, match="not device information fields"):
        Node("pump", "det2", ROOM, net, fields={"colour": "red"})


def test_await_recorder_waits_for_the_rooms_recorder_before_announcing(net, hub):
    _, session = hub
    node = Node("monitor", "wait1", ROOM, net, await_recorder=True)
    try:
        announced = threading.Event()
        t = threading.Thread(target=lambda: (node.announce(), announced.set()), daemon=True)
        t.start()
        assert not announced.wait(0.5)  # no recorder in the room: still waiting
        assert not any(r.ok is not None for r in session.liveliness().get(keys.alive(ROOM, "monitor", "wait1"),
                                                                          timeout=0.5))
        token = session.liveliness().declare_token(keys.alive(ROOM, "recorder", "rec9"))
        wait_alive(session, keys.alive(ROOM, "monitor", "wait1"), timeout_s=20)
        assert announced.is_set() or announced.wait(5)
        token.undeclare()
    finally:
        node.close()


# -- one Zenoh option group, with --cfg --------------------------------------------------------------------
def probe_app(seen: list[ZenohOptions]) -> typer.Typer:
    probe = typer.Typer()

    @probe.command()
    @zenoh_options
    def run(room: str = typer.Option("or1", "--room"), *, net: ZenohOptions) -> None:
        seen.append(net)
    return probe


def test_the_option_group_builds_zenoh_options_and_to_args_hands_them_on():
    seen: list[ZenohOptions] = []
    res = CliRunner().invoke(probe_app(seen), ["--mode", "client", "--connect", "tcp/127.0.0.1:7450", "-e",
                                               "tcp/127.0.0.1:7451", "--listen", "tcp/127.0.0.1:0", "--cfg",
                                               "transport/link/tx/lease:1000", "--cfg", "scouting/delay:250"])
    assert res.exit_code == 0, res.output
    want = ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7450", "tcp/127.0.0.1:7451"),
                        listen=("tcp/127.0.0.1:0",), cfg=(("transport/link/tx/lease", "1000"), ("scouting/delay", "250")))
    assert seen == [want]
    res = CliRunner().invoke(probe_app(seen), want.to_args())  # what a parent writes for its child
    assert res.exit_code == 0, res.output
    assert seen[-1] == want


def test_cfg_entries_go_over_everything_else():
    conf = zenoh_config(ZenohOptions.from_cli(cfg=["transport/link/tx/lease:1234", "scouting/delay:250"]))
    assert conf.get_json("transport/link/tx/lease") == "1234"
    assert conf.get_json("scouting/delay") == "250"  # over the embedded default's 0
    file_conf = zenoh_config(ZenohOptions(config_file=str(ROOT / "deploy" / "secure" / "pump1.json5"),
                                          cfg=(("transport/link/tx/lease", "900"),)))
    assert file_conf.get_json("transport/link/tx/lease") == "900"
    assert file_conf.get_json("mode") == '"client"'  # the file's mode stays without --mode


@pytest.mark.parametrize("entry, reason", [
    ("no-separator", "use KEY:VALUE"),
    ("nonsense/key:1", "unknown key"),
    ('transport/link/tx/lease:"abc"', "error parsing number"),
    ("mode:", "use KEY:VALUE"),
])
def test_a_bad_cfg_is_refused_with_a_clear_message(entry, reason):
    with pytest.raises(ZenohConfigError, match=reason) as e:
        ZenohOptions.from_cli(cfg=[entry])
    assert isinstance(e.value, McpsError) and entry in str(e.value) and ".rs:" not in str(e.value)
    res = CliRunner().invoke(app, ["monitor", "--room", ROOM, "--cfg", entry])
    assert res.exit_code == 2
    assert f"error: invalid zenoh option --cfg {entry!r}" in res.output and reason in res.output


def test_cfg_reaches_a_real_process(tmp_path):
    """`mcps monitor --cfg 'listen/endpoints:[...]'`: the process listens where the entry says."""
    port = free_port()
    log = open(tmp_path / "monitor.log", "wb")
    p = popen([sys.executable, "-m", "mcps", "monitor", "--room", ROOM, "--id", "cfg1",
               "--cfg", f'listen/endpoints:["tcp/127.0.0.1:{port}"]'], stdout=log, stderr=subprocess.STDOUT,
              stdin=subprocess.DEVNULL)
    try:
        def connected() -> zenoh.Session | None:
            try:
                return zenoh.open(zenoh_config(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",))))
            except zenoh.ZError:
                return None
        s = wait_for(connected, 30, "the monitor listening on the --cfg endpoint", interval_s=0.2)
        try:
            wait_alive(s, keys.alive(ROOM, "monitor", "cfg1"), timeout_s=30)
        finally:
            s.close()
    finally:
        stop_groups([p])
    assert p.returncode == 0, (tmp_path / "monitor.log").read_text()


# -- one exception root -------------------------------------------------------------------------------------
def test_the_cli_ends_a_project_error_with_its_message_and_exit_code_2():
    res = subprocess.run([sys.executable, "-m", "mcps", "patient", "--patient", "99"], capture_output=True,
                         text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert res.returncode == 2
    assert "error: unknown patient id 99: Table 1 has patients 1-13" in res.stderr
    assert "Traceback" not in res.stderr
    for args, message in ((["monitor", "--room", "a/b"], "invalid room 'a/b'"),
                          (["pump", "--max-rate-ml-per-h", "0"], "max_rate_ml_per_h must be positive"),
                          (["pump", "--lease-s", "0"], "lease and watchdog times must be positive"),
                          (["cmd", "fly"], "unknown action 'fly'"),
                          (["replay", "/nonexistent.mcap"], "no such file"),
                          (["monitor", "--config", "/nonexistent.json5"], "zenoh config file not found")):
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2, (args, res.output)
        assert "error: " in res.output and message in res.output, (args, res.output)


def test_project_errors_derive_from_the_one_root():
    from controller.base import ControllerError
    from devices.monitor.model import MonitorError
    from devices.pump.model import PumpError
    from mcps.app.operator import OperatorError
    from mcps.app.up import CaseError
    from mcps.core.messages import MessageError
    from mcps.core.pkpd import PatientError
    from recorder.reading import RecordingError
    for cls in (keys.InvalidKey, NetError, ZenohConfigError, UndeclaredQueryable, OperatorError, CaseError,
                secure.SecureConfigError, MessageError, PatientError, MonitorError, PumpError, ControllerError,
                RecordingError):
        assert issubclass(cls, McpsError), cls


# -- configuration by keyword, each default once ---------------------------------------------------------------
def test_configs_are_built_by_keyword():
    for cls in (MonitorNodeConfig, PumpNodeConfig, ControllerNodeConfig, CaseSpec, SimulateConfig, ZenohOptions,
                DrugLibraryEntry, SafetyConfig):
        with pytest.raises(TypeError):
            cls("or1")
    # the one subject of a patient's and a recorder's configuration stays positional
    assert PatientNodeConfig(patient_by_id(3), room="x").traits.id == "3"
    assert RecorderConfig(Path("f.mcap"), room="x").out == Path("f.mcap")
    with pytest.raises(TypeError):
        PatientNodeConfig(patient_by_id(3), "x")  # type: ignore[misc]


def test_every_default_is_the_configurations_own():
    assert DEFAULT_PATIENT_ID == 13
    assert param_default("patient", "--patient") == DEFAULT_PATIENT_ID
    assert param_default("up", "--patient") == CaseSpec().patient == DEFAULT_PATIENT_ID
    assert param_default("simulate", "--patient") == SimulateConfig().patient == str(DEFAULT_PATIENT_ID)
    assert CaseConfig().patient_ids == (DEFAULT_PATIENT_ID,)
    minutes = DEFAULT_DURATION_S / 60.0
    assert param_default("patient", "--duration-min") == param_default("up", "--duration-min") == minutes
    assert param_default("simulate", "--duration-min") == SimulateConfig().duration_min == minutes
    drug, safety, pump = DrugLibraryEntry(), SafetyConfig(), PumpNodeConfig()
    # the drug limits default to the --drug's library entry, and propofol's entry is the default one
    assert param_default("pump", "--drug") == drug.drug and DRUG_LIBRARY[drug.drug] == drug
    for option in ("--max-rate-ml-per-h", "--max-bolus-ml", "--concentration-mg-per-ml", "--max-dose-mg-per-h"):
        assert param_default("pump", option) is None, option
    for option, value in (("--syringe-ml", pump.syringe_ml),
                          ("--lease-s", safety.lease_s), ("--watchdog-s", safety.watchdog_s),
                          ("--hold-s", safety.hold_s), ("--fallback-ml-per-h", safety.fallback_rate_ml_per_h),
                          ("--id", pump.dev_id), ("--room", pump.room), ("--dt", pump.dt_s)):
        assert param_default("pump", option) == value, option
    mon = MonitorNodeConfig()
    assert param_default("monitor", "--noise-std") == mon.noise_std_bis
    assert param_default("patient", "--disturbance") == PatientNodeConfig.disturbance == CaseSpec().disturbance
    assert param_default("controller", "--algorithm") == ControllerNodeConfig().algorithm == CaseSpec().algorithm
    rec = RecorderConfig(Path("x"))
    for option, value in (("--flush-s", rec.flush_s), ("--compression", rec.compression), ("--id", rec.dev_id),
                          ("--room", rec.room)):
        assert param_default("record", option) == value, option
    rooms = {PatientNodeConfig(patient_by_id(1)).room, mon.room, pump.room, ControllerNodeConfig().room,
             rec.room, CaseSpec().room, param_default("cmd", "--room")}
    assert rooms == {keys.DEFAULT_ROOM}


# -- the queryables the nodes declare are the table the access control is rendered from ------------------------
def test_nodes_declare_exactly_the_tables_queryables_and_the_acl_allows_them(net, tmp_path):
    nodes: dict[str, Node] = {}
    made: list = []
    try:
        made.append(PatientNode(PatientNodeConfig(patient_by_id(13), room=ROOM, clock="sim", net=net)))
        made.append(MonitorNode(MonitorNodeConfig(room=ROOM, clock="sim", net=net)))
        made.append(PumpNode(PumpNodeConfig(room=ROOM, clock="sim", net=net)))
        made.append(ControllerNode(ControllerNodeConfig(room=ROOM, clock="sim", net=net)))
        made.append(Recorder(RecorderConfig(tmp_path / "r.mcap", room=ROOM, net=net)))
        made.append(Node("operator", "op1", ROOM, net))
        for m in made:
            node = m if isinstance(m, Node) else m.node
            nodes[node.kind] = node
        assert set(nodes) == set(keys.KINDS)
        identities = [secure.Identity(name=f"id-{n.dev_id}", role=n.kind, dev_id=n.dev_id, rooms=(ROOM,))
                      for n in nodes.values()]
        acl = secure.acl_for(identities, "mtls")
        rules = {r["id"]: r for r in acl["rules"]}
        for kind, node in nodes.items():
            declared = [keys.parse(k) for k in node.queryables]
            assert all((room, k, dev) == (ROOM, kind, node.dev_id) for room, k, dev, _ in declared), node.queryables
            assert sorted(name for *_, name in declared) == sorted(keys.QUERYABLES[kind]), kind
            allowed = rules[f"id-{node.dev_id}/queryable"]
            replies = rules[f"id-{node.dev_id}/reply"]
            assert allowed["messages"] == ["declare_queryable"] and replies["messages"] == ["reply"]
            for key in node.queryables:
                assert any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(key)) for e in allowed["key_exprs"]), key
                assert any(zenoh.KeyExpr(e).includes(zenoh.KeyExpr(key)) for e in replies["key_exprs"]), key
    finally:
        for m in reversed(made):
            (m if isinstance(m, Node | Recorder) else m.node).close()


def test_a_node_serves_only_its_own_listed_queryables(net):
    with Node("monitor", "q1", ROOM, net) as node:
        for key, why in ((keys.pump_history(ROOM, "q1").replace("/pump/", "/monitor/"), "keys.QUERYABLES lists info"),
                         (keys.info(ROOM, "monitor", "other"), "not its own key space"),
                         (keys.info("elsewhere", "monitor", "q1"), "not its own key space"),
                         ("not/a/key", "not an mcps key")):
            with pytest.raises(UndeclaredQueryable, match=why):
                node.serve(key, lambda: [])
        assert node.queryables == (keys.info(ROOM, "monitor", "q1"),)
    with pytest.raises(keys.InvalidKey, match="serves no 'history'"):
        keys.queryable(ROOM, "monitor", "m", "history")


def test_case_runner_children_get_the_hubs_network_as_arguments(tmp_path):
    from mcps.app.up import CaseRunner
    r = CaseRunner(CaseSpec(out_dir=tmp_path, room=ROOM), net=ZenohOptions(cfg=(("transport/link/tx/lease", "5000"),)))
    try:
        args = r.child_net.to_args()
        assert args == ["--connect", f"tcp/127.0.0.1:{r.port}", "--listen", "tcp/127.0.0.1:0",
                        "--cfg", "transport/link/tx/lease:5000"]
        child = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{r.port}",)))  # the hub listens there
        child.close()
    finally:
        r.stop()


def test_mcps_cmd_is_a_client_of_its_hub_unless_told_otherwise(tmp_path):
    from mcps.app.operator import command_session
    from mcps.core.net import DEFAULT_PORT
    assert command_session(ZenohOptions()).mode == "client"  # not a peer of the room's mesh (no gossip)
    assert command_session(ZenohOptions()).connect == (f"tcp/127.0.0.1:{DEFAULT_PORT}",)
    given = command_session(ZenohOptions(connect=("tcp/127.0.0.1:7500",)))
    assert given.mode == "client" and given.connect == ("tcp/127.0.0.1:7500",)
    assert command_session(ZenohOptions(mode="peer", connect=("tcp/127.0.0.1:7500",))).mode == "peer"
    (tmp_path / "room.json5").write_text("{}")
    assert command_session(ZenohOptions(config_file=str(tmp_path / "room.json5"))).mode is None  # the file's own
    assert ("connect/exit_on_failure", "false") in command_session(ZenohOptions()).cfg
