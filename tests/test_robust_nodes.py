"""No message stops a process: real processes on real Zenoh, hostile inputs from a session on the network.

- Samples on keys that are not ours (a wildcard key such as `mcps/**`, another shape, an invalid id) and
  liveliness tokens with an invalid id, sent while a whole loop runs: every process stays alive, the loop
  keeps closing, a recorder started while the bad token exists runs too, and the files finish on SIGINT.
- A 512 MB message at a pump: Zenoh refuses to reassemble it (max message size), the pump's memory stays
  where it was and its status keeps coming.
- A flood of 10,000 junk and refused commands at a pump writes a bounded number of log lines.
"""
from __future__ import annotations

import functools
import json
from pathlib import Path
from typing import Any

import pytest
import zenoh
from conftest import Inbox, free_port, wait_alive, wait_for

from mcps.core import keys
from mcps.core.messages import (
    BisMeasurement,
    ControllerState,
    Message,
    MessageError,
    PumpAnswer,
    PumpCommand,
    PumpStatus,
    decode,
    encode,
    now_us,
)
from mcps.core.net import ZenohOptions, open_session
from recorder.reading import load

ROOM = "or1"
SPEED = "5"
# keys a hostile peer may put on that every subscriber of the room intersects, or that have our shape but
# are not ours: wildcards, another shape, invalid ids
ODD_KEYS = ("mcps/**", f"mcps/{ROOM}/**", f"mcps/{ROOM}/monitor/x/y/z", f"mcps/{ROOM}/monitor/*/bis",
            f"mcps/{ROOM}/pump/*/status", f"mcps/{ROOM}/*/*/*", f"mcps/{ROOM}/monitor/bad:id/bis",
            f"mcps/{ROOM}/pump/bad:id/status", f"mcps/{ROOM}/monitor/x", "mcps/**/bis")
BAD_TOKENS = (f"mcps/{ROOM}/monitor/bad:id/alive", f"mcps/{ROOM}/pump/bad:id/alive",
              f"mcps/{ROOM}/controller/bad:id/alive", f"mcps/{ROOM}/recorder/bad:id/alive")


def bis_payload(seq: int) -> bytes:
    return encode(BisMeasurement(source="monitor1", seq=seq, stamp_us=now_us(), t_s=1.0, step=-1, bis=5.0,
                                 signal_quality_pct=99.0, valid=True))


def status_payload(seq: int) -> bytes:
    return encode(PumpStatus(source="pump1", seq=seq, stamp_us=now_us(), t_s=1.0, step=-1, state="infusing",
                             rate_ml_per_h=1200.0, delivered_mg_per_s=3.3, infused_ml=1.0, infused_mg=10.0,
                             remaining_ml=400.0, bolus_remaining_ml=0.0, lease_holder="controller1", alarms=[],
                             drug="propofol", concentration_mg_per_ml=10.0))


class Valid(Inbox):
    """The valid messages of one type on concrete keys of ours matching `key_expr` (what the devices act on);
    the attacker's samples on odd keys and undecodable payloads are left out, counted in `other`."""

    def __init__(self, session: Any, key_expr: str, msg_type: type[Message]) -> None:
        self.other = 0
        super().__init__(session, key_expr, msg_type)

    def _on_sample(self, sample: Any) -> None:
        key = str(sample.key_expr)
        try:
            m = decode(sample.payload.to_bytes(), self.msg_type, key) if keys.device_key(key) else None
        except MessageError:
            m = None
        with self._cv:
            if m is None:
                self.other += 1
            else:
                self.items.append(m)
            self._cv.notify_all()

    def wait(self, pred: Any, since: int = 0, timeout_s: float = 30.0, what: str = "a message") -> Any:
        return super().wait(pred, since, timeout_s, what)


def vm_rss_kb(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    raise AssertionError(f"no VmRSS for {pid}")


def test_odd_keys_and_bad_tokens_stop_no_process_of_a_running_loop(procs, hub, tmp_path):
    session = hub[1]
    mcap, second = tmp_path / "case.mcap", tmp_path / "second.mcap"
    states = Valid(session, keys.any_of(ROOM, "controller", "state"), ControllerState)
    answers = Valid(session, keys.pump_answer(ROOM, "pump1"), PumpAnswer)
    bis = Valid(session, keys.bis(ROOM, "monitor1"), BisMeasurement)
    procs.start("recorder", "record", "--out", str(mcap), "--flush-s", "0.2")
    wait_alive(session, keys.alive(ROOM, "recorder", "*"), proc=procs.procs["recorder"])
    aw = "--await-recorder"
    procs.start("monitor", "monitor", "--clock", "wall", aw)
    procs.start("pump", "pump", "--clock", "wall", "--speed", SPEED, aw)
    procs.start("controller", "controller", "--clock", "wall", aw)
    procs.start("patient", "patient", "--clock", "wall", "--speed", SPEED, "--duration-min", "600", aw)
    states.wait(lambda s: s.mode == "closed-loop", what="the loop closed", timeout_s=90)

    # the attack, from a peer of its own: every odd key gets a BIS sample and a pump status, and tokens with
    # invalid ids appear
    attacker = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{hub[0]}",)))
    tokens = [attacker.liveliness().declare_token(k) for k in BAD_TOKENS]

    def attack() -> None:
        for seq, key in enumerate(ODD_KEYS):
            attacker.put(key, bis_payload(seq))
            attacker.put(key, status_payload(seq))

    def attacked_and_logged(name: str, text: str) -> bool:
        attack()  # again until it is seen: a fresh session's first puts may precede its routes
        return text in procs.log(name)
    # each process saw them (its rate-limited line says so) ...
    for name in ("controller", "pump", "patient", "recorder"):
        wait_for(functools.partial(attacked_and_logged, name, "ignoring liveliness token"),
                 what=f"{name} saw a bad token", interval_s=0.2)
    for name in ("controller", "patient", "monitor", "pump"):
        wait_for(functools.partial(attacked_and_logged, name, "not a key of this system"),
                 what=f"{name} saw an odd key", interval_s=0.2)
    # ... and a recorder started while the bad tokens exist runs as well
    procs.start("recorder2", "record", "--id", "recorder2", "--out", str(second), "--flush-s", "0.2")
    wait_alive(session, keys.alive(ROOM, "recorder", "recorder2"), proc=procs.procs["recorder2"])
    wait_for(lambda: "ignoring liveliness token" in procs.log("recorder2"), what="recorder2 saw a bad token")

    # the loop still closes: fresh BIS samples, fresh commands accepted from controller1, closed-loop states
    n_bis, n_ans, n_st = len(bis), len(answers), len(states)
    for _ in range(3):  # once more, now that the second recorder listens
        for seq, key in enumerate(ODD_KEYS):
            attacker.put(key, bis_payload(seq))
    bis.wait(lambda m: m.bis > 5.0, since=n_bis + 20, what="BIS samples after the attack", timeout_s=60)
    answers.wait(lambda a: a.accepted and a.command_source == "controller1", since=n_ans + 20,
                 what="the pump commanded after the attack", timeout_s=60)
    states.wait(lambda s: s.mode == "closed-loop", since=n_st + 20, what="closed loop after the attack", timeout_s=60)
    for name, p in procs.procs.items():
        assert p.poll() is None, f"{name} exited with {p.returncode}:\n{procs.log(name)[-3000:]}"
    for t in tokens:
        t.undeclare()
    attacker.close()
    for name in ("patient", "controller", "monitor", "pump", "recorder", "recorder2"):
        assert procs.stop(name) == 0, procs.log(name)[-3000:]
    for path in (mcap, second):
        rec = load(path)
        assert rec.complete, path
        assert len(rec.typed(BisMeasurement)) > 20, path
    rec = load(mcap)
    # the odd keys are kept as refused raw bytes or valid messages on their own (non-device) keys, nothing else
    recorded = {m.topic for m in rec.messages}
    assert keys.bis(ROOM, "monitor1") in recorded and keys.pump_status(ROOM, "pump1") in recorded
    events = [json.loads(m.data) for m in rec.of_type("RecorderEvent")]
    assert not any("bad:id" in e["key"] for e in events if e["kind"] == "device-joined")


def test_a_512_mb_message_leaves_the_pump_memory_and_status_as_they_were(procs, tmp_path):
    port = free_port()
    pump = procs.start("pump", "pump", "--clock", "wall", "--speed", SPEED, net=["--listen", f"tcp/127.0.0.1:{port}"])
    # the attacker: Zenoh's own defaults (1 GiB messages, fragmenting transport), connected to the pump
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    attacker = zenoh.open(conf)
    try:
        status = Inbox(attacker, keys.pump_status(ROOM, "pump1"), PumpStatus)
        status.wait(lambda s: True, since=3, what="the pump's status", timeout_s=60)
        before_kb = vm_rss_kb(pump.pid)
        big = b"x" * (512 << 20)
        for _ in range(2):
            attacker.put(keys.pump_command(ROOM, "pump1"), big, congestion_control=zenoh.CongestionControl.BLOCK)
        del big
        # the puts went out (a small message after them arrives), and the pump went on stepping
        n = len(status)
        status.wait(lambda s: True, since=n + 5, what="status after the big messages", timeout_s=60)
        after_kb = vm_rss_kb(pump.pid)
        assert pump.poll() is None, procs.log("pump")
        assert after_kb - before_kb < 10_000, f"pump RSS grew by {after_kb - before_kb} kB"
    finally:
        attacker.close()
    assert procs.stop("pump") == 0


def command(seq: int, rate_ml_per_h: float) -> bytes:
    return encode(PumpCommand(source="intruder", seq=seq, stamp_us=now_us(), controller_id="intruder", t_s=0.0,
                              step=-1, action="rate", rate_ml_per_h=rate_ml_per_h, ttl_s=5.0))


@pytest.mark.parametrize("kind", ["junk", "refused"])
def test_a_flood_of_10000_commands_writes_a_bounded_number_of_log_lines(procs, hub, kind):
    session = hub[1]
    pump = procs.start("pump", "pump", "--clock", "wall", "--speed", SPEED)
    wait_alive(session, keys.alive(ROOM, "pump", "pump1"), proc=pump)
    answers = Inbox(session, keys.pump_answer(ROOM, "pump1"), PumpAnswer)
    pub = session.declare_publisher(keys.pump_command(ROOM, "pump1"), congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for(lambda: pub.matching_status.matching, what="the pump's subscription")
    n = 10_000
    for seq in range(n):
        # junk: not a command at all; refused: a valid command over the drug library's rate limit
        pub.put(b'{"junk": %d}' % seq if kind == "junk" else command(seq, 50_000.0))
    if kind == "refused":  # every command is answered: all of them have arrived and were refused
        answers.wait(lambda a: a.command_seq == n - 1, what="the last answer", timeout_s=120)
        assert all(not a.accepted for a in answers.items)
        assert len(answers) == n
    else:
        # a valid marker after the junk: answered once every junk sample before it was handled
        pub.put(command(0, 50_000.0))
        answers.wait(lambda a: a.command_source == "intruder", what="the marker's answer", timeout_s=120)
    assert pump.poll() is None
    assert procs.stop("pump") == 0
    text = procs.log("pump")
    lines = [ln for ln in text.splitlines() if "refused" in ln]
    assert 1 <= len(lines) <= 20, f"{len(lines)} refusal lines for {n} commands:\n" + "\n".join(lines[:30])
    assert len(text.splitlines()) < 60, text[-4000:]


def test_zenoh_config_caps_messages_unless_the_file_sets_its_own(tmp_path):
    from mcps.core.net import MAX_MESSAGE_BYTES, MAX_MESSAGE_KEY, zenoh_config
    assert json.loads(zenoh_config(ZenohOptions()).get_json(MAX_MESSAGE_KEY)) == MAX_MESSAGE_BYTES
    plain = tmp_path / "plain.json5"
    plain.write_text('{mode: "peer", scouting: {multicast: {enabled: false}}}')
    assert json.loads(zenoh_config(ZenohOptions(config_file=str(plain))).get_json(MAX_MESSAGE_KEY)) == MAX_MESSAGE_BYTES
    own = tmp_path / "own.json5"
    own.write_text('{mode: "peer", transport: {link: {rx: {max_message_size: 2097152}}}}')
    assert json.loads(zenoh_config(ZenohOptions(config_file=str(own))).get_json(MAX_MESSAGE_KEY)) == 2097152
    cfg = ZenohOptions(cfg=((MAX_MESSAGE_KEY, "4194304"),))
    assert json.loads(zenoh_config(cfg).get_json(MAX_MESSAGE_KEY)) == 4194304
    # a session opens with it (the value is one Zenoh accepts)
    s = open_session(ZenohOptions(listen=(f"tcp/127.0.0.1:{free_port()}",)))
    s.close()


def test_rate_limited_log_bounds_lines_and_counts_every_occurrence():
    import logging

    from mcps.core.ratelimit import OTHER_REASONS, RateLimitedLog
    now = [0.0]
    records: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record.getMessage())
    logger = logging.getLogger("test.ratelimit")
    logger.propagate = False
    logger.addHandler(Keep())
    rl = RateLimitedLog(logger, interval_s=10.0, max_reasons=3, clock=lambda: now[0])
    for i in range(10_000):
        now[0] = i * 0.001  # 10 s in all
        rl("a", logging.WARNING, "refused %d", i)
    assert records == ["refused 0"]
    now[0] = 10.0
    assert rl("a", logging.WARNING, "refused %d", 10_000)
    assert records[-1] == "refused 10000 (9999 more like it suppressed in the last 10 s)"
    for r in ("b", "c", "d", "e"):
        rl(r, logging.WARNING, "reason %s", r)
    assert rl.count("a") == 10_001 and rl.count("b") == 1 and rl.count(OTHER_REASONS) == 2
    assert rl.total == 10_005 and rl.lines == 5  # a twice, b, c, and one line for d and e together


def test_device_key_refuses_what_is_not_a_key_of_ours():
    assert keys.device_key("mcps/or1/monitor/monitor1/bis") == ("or1", "monitor", "monitor1", "bis")
    for bad in ("mcps/**", "mcps/or1/monitor/*/bis", "mcps/or1/monitor/bad:id/alive", "mcps/or1/monitor/x/y/z",
                "mcps/or1/toaster/t1/state", "other/or1/monitor/m/bis", "mcps/or1/monitor/m", "mcps/$*/monitor/m/bis",
                "mcps/or1/monitor/" + "x" * 65 + "/bis", ""):
        assert keys.device_key(bad) is None, bad

