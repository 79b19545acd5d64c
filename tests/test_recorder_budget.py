"""A recorder nothing can break: 70,000 distinct keys (more than MCAP's 16-bit channel ids) published at a
real recorder process, then an announced device's messages. The file finishes, the device's keys have
their own channels with every message, every junk message is on a channel of its own key or on the
catch-all channel with its key, the file's `recorder` metadata accounts for it, and SIGINT stops it."""
from __future__ import annotations

import json
from typing import Any

import zenoh
from conftest import wait_alive, wait_for
from mcap.reader import make_reader

from mcps.core import keys
from mcps.core.messages import BisMeasurement, PumpStatus, encode, now_us
from mcps.core.net import ZenohOptions, open_session
from recorder.reading import load
from recorder.writer import CATCH_ALL_TOPIC, MAX_CHANNELS, split_catch_all

ROOM = "rb"
N_JUNK = 70_000
N_LEGIT = 300


def bis(src: str, seq: int) -> bytes:
    return encode(BisMeasurement(source=src, seq=seq, stamp_us=now_us(), t_s=float(seq), step=-1, bis=50.0,
                                 signal_quality_pct=99.0, valid=True))


def status(seq: int) -> bytes:
    return encode(PumpStatus(source="pump1", seq=seq, stamp_us=now_us(), t_s=float(seq), step=-1,
                             state="infusing", rate_ml_per_h=100.0, delivered_mg_per_s=0.3, infused_ml=1.0,
                             infused_mg=10.0, remaining_ml=400.0, bolus_remaining_ml=0.0, lease_holder="c1",
                             alarms=[], drug="propofol", concentration_mg_per_ml=10.0))


def junk(i: int) -> tuple[str, bytes]:
    """Distinct keys: valid BIS samples of monitors nobody announced, undecodable payloads on our shape, and
    keys of another shape."""
    if i % 3 == 0:
        return f"mcps/{ROOM}/monitor/junk{i}/bis", bis(f"junk{i}", 0)
    if i % 3 == 1:
        return f"mcps/{ROOM}/pump/junk{i}/status", b"not a message %d" % i
    return f"mcps/{ROOM}/toaster/t{i}/crumbs", b"%d" % i


def test_70000_keys_then_announced_devices_file_finishes_and_accounts_for_everything(procs, hub, tmp_path):
    out = tmp_path / "budget.mcap"
    rec = procs.start("recorder", "record", "--room", ROOM, "--out", str(out), "--flush-s", "0.2")
    wait_alive(hub[1], keys.alive(ROOM, "recorder", "*"), proc=rec)
    s = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{hub[0]}",)))
    try:
        wait_alive(s, keys.alive(ROOM, "recorder", "*"), proc=rec)
        probe: Any = s.declare_publisher(f"mcps/{ROOM}/toaster/probe/crumbs")
        wait_for(lambda: probe.matching_status.matching, what="the recorder's subscription")
        probe.undeclare()
        block = zenoh.CongestionControl.BLOCK
        sent = {}
        for i in range(N_JUNK):
            key, payload = junk(i)
            s.put(key, payload, congestion_control=block)
            sent[key] = payload
        # then devices that announce themselves: their keys get channels of their own, budget spent or not
        devices = (("monitor", "monitor1"), ("pump", "pump1"))
        asked: set[str] = set()
        infos = [s.declare_queryable(keys.info(ROOM, kind, dev), lambda q: asked.add(str(q.key_expr)))
                 for kind, dev in devices]
        tokens = [s.liveliness().declare_token(keys.alive(ROOM, kind, dev)) for kind, dev in devices]
        # a token is a declaration, not a sample: it may overtake or trail the samples. The recorder asks a
        # device that joined for its information once it has handled the token: from then on it is announced
        wait_for(lambda: len(asked) == len(devices), timeout_s=60, what="the recorder to see the devices' tokens")
        legit = {keys.bis(ROOM, "monitor1"): lambda q: bis("monitor1", q), keys.pump_status(ROOM, "pump1"): status}
        pubs = {k: s.declare_publisher(k, congestion_control=block) for k in legit}
        for seq in range(N_LEGIT):
            for k, make in legit.items():
                pubs[k].put(make(seq))
        assert rec.poll() is None, procs.log("recorder")[-3000:]

        def recorded_all() -> bool:
            assert rec.poll() is None, procs.log("recorder")[-3000:]
            try:
                r = load(out)
            except Exception:  # noqa: BLE001 - a file being written: try again
                return False
            return sum(m.topic in legit for m in r.messages) == N_LEGIT * len(legit)
        wait_for(recorded_all, timeout_s=60, what="every announced device's message in the file", interval_s=1.0)
        declared: list[Any] = [*tokens, *infos]
        for t in declared:
            t.undeclare()
    finally:
        s.close()
    assert procs.stop("recorder", timeout_s=15.0) == 0, procs.log("recorder")[-3000:]

    with open(out, "rb") as f:  # a finished file: summary and its channel table
        summary = make_reader(f).get_summary()
    assert summary is not None
    channels = summary.channels
    topics = {c.topic: c for c in channels.values()}
    catch_all = {c.id: c for c in channels.values() if c.metadata.get("catch_all") == "true"}
    assert {c.topic for c in catch_all.values()} == {f"{CATCH_ALL_TOPIC}/json", f"{CATCH_ALL_TOPIC}/octet-stream"}
    assert len(channels) <= MAX_CHANNELS + len(catch_all) + 8  # the budget, the catch-alls, the announced keys

    r = load(out)
    for k in legit:  # own channels, every message, in order
        assert topics[k].metadata.get("catch_all") is None
        assert [m.sequence for m in r.messages if m.topic == k] == list(range(N_LEGIT))
    # every junk message is in the file exactly once: on its key's own channel, or on a catch-all with its key
    seen: dict[str, bytes] = {}
    for m in r.messages:
        if m.topic.startswith(CATCH_ALL_TOPIC):
            key, data = split_catch_all(m.data, m.encoding == "json")
        elif m.topic in sent:
            key, data = m.topic, m.data
        else:
            continue
        assert key not in seen, key
        seen[key] = data
    assert seen.keys() == sent.keys()
    assert all(json.loads(seen[k]) == json.loads(sent[k]) if k.endswith("/bis") else seen[k] == sent[k] for k in sent)
    acct = r.meta("recorder")
    on_own = sum(1 for k in sent if k in topics)
    assert int(acct["catch_all"]) == N_JUNK - on_own > 60_000
    assert int(acct["channels_unannounced"]) == MAX_CHANNELS
    assert int(acct["dropped_queue_full"]) == int(acct["not_recorded_at_stop"]) == 0
