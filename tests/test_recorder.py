"""Recorder, replay, audit and recovery on real processes and real MCAP files."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import jsonschema
import numpy as np
import pytest
from conftest import Inbox, wait_for
from mcap.exceptions import McapError
from mcap.reader import make_reader

from mcps.app.audit import audit
from mcps.app.up import CaseRunner, CaseSpec
from mcps.core import keys
from mcps.core.messages import BisMeasurement, PumpAnswer, RecorderEvent
from mcps.core.net import ZenohOptions
from recorder.reading import RecordingError, load, rewrite
from recorder.replay import ReplayOptions, replay


@pytest.fixture(scope="module")
def lockstep_recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("case")
    r = CaseRunner(CaseSpec(out_dir=out, patient=13, duration_min=5.0, noise_seed=3, disturbance="step"))
    try:
        r.start()
        r.wait_end(timeout_s=120)
    finally:
        r.stop()
    return r.mcap_path


def test_whole_case_recorded_without_gaps_and_every_message_valid(lockstep_recording):
    with open(lockstep_recording, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        validators: dict[int, jsonschema.Draft202012Validator] = {}
        seqs: dict[str, list[int]] = {}
        for schema, channel, msg in reader.iter_messages():
            if channel.message_encoding != "json":
                continue
            assert schema is not None and schema.encoding == "jsonschema"
            v = validators.get(schema.id)
            if v is None:
                v = validators[schema.id] = jsonschema.Draft202012Validator(json.loads(schema.data))
            payload = json.loads(msg.data)
            v.validate(payload)  # raises on any message that does not match its channel's schema
            assert msg.publish_time == payload["stamp_ns"] and msg.sequence == payload["seq"] & 0xFFFFFFFF
            seqs.setdefault(channel.topic, []).append(payload["seq"])
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count > 6 * 300
    for topic, s in seqs.items():
        assert sorted(s) == list(range(len(s))), f"{topic}: sequence numbers not complete"
    rec = load(lockstep_recording)
    events = [d.msg for d in rec.typed(RecorderEvent)]
    assert not [e for e in events if e.kind == "gap"]
    joined = {keys.parse(e.key)[1] for e in events if e.kind == "device-joined"}
    assert {"patient", "monitor", "pump", "controller", "recorder"} <= joined
    assert rec.meta("session")["room"] == "or1" and rec.meta("case")["patient"] == "13"
    assert any(n.startswith("config/") and d.get("detail.algorithm") == "model-based" for n, d in rec.metadata)
    assert any(name == "case-config.json" for name, _, _ in rec.attachments)


def test_audit_verifies_genuine_session_and_finds_an_altered_command(lockstep_recording, tmp_path):
    rec = load(lockstep_recording)
    ok = audit(rec)
    assert ok.verified and ok.samples >= 300, ok.first_divergence
    target_step = 123

    def alter(m):
        if m.channel_metadata.get("type") == "PumpCommand":
            d = json.loads(m.data)
            if d["step"] == target_step:
                d["rate_ml_per_h"] = d["rate_ml_per_h"] + 1.0
                return json.dumps(d).encode()
        return m.data
    bad = tmp_path / "altered.mcap"
    rewrite(rec, bad, alter)
    res = audit(load(bad))
    assert not res.verified
    assert f"step {target_step}" in res.first_divergence and "recorded command" in res.first_divergence
    p = subprocess.run([sys.executable, "-m", "mcps", "audit", str(bad)], capture_output=True, text=True)
    assert p.returncode == 1 and "NOT verified" in p.stdout


def test_info_reports_channels_gaps_devices_and_metrics(lockstep_recording):
    p = subprocess.run([sys.executable, "-m", "mcps", "info", str(lockstep_recording)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    for text in ("mcps/or1/monitor/monitor1/bis", "gaps: 0", "TT<55", "device-joined", "or1/pump/pump1"):
        assert text in p.stdout


def recorders_visible(session, room: str = "or1") -> int:
    return sum(r.ok is not None for r in session.liveliness().get(keys.alive(room, "recorder", "*"), timeout=1.0))


def test_recorder_killed_keeps_everything_older_than_one_second(procs, hub, tmp_path):
    ref, victim = tmp_path / "ref.mcap", tmp_path / "victim.mcap"
    procs.start("ref", "record", "--out", str(ref), "--id", "ref")
    procs.start("victim", "record", "--out", str(victim), "--id", "victim")
    wait_for(lambda: recorders_visible(hub[1]) == 2, what="both recorders", timeout_s=60)
    wall = ["--clock", "wall", "--await-recorder"]
    for name, args in (("monitor", ["monitor", *wall]), ("pump", ["pump", *wall, "--speed", "10"]),
                       ("controller", ["controller", *wall]),
                       ("patient", ["patient", *wall, "--speed", "10", "--duration-min", "60"])):
        procs.start(name, *args)
    # the loop closed (the pump accepts the controller's commands), then enough of the case to be recorded
    answers = Inbox(hub[1], keys.pump_answer("or1", "pump1"), PumpAnswer)
    bis = Inbox(hub[1], keys.bis("or1", "monitor1"), BisMeasurement)
    first = answers.wait(lambda a: a.accepted and a.command_source == "controller1", what="an accepted command",
                         timeout_s=60)
    n = len(bis)
    bis.wait(lambda m: m.t_s >= first.t_s + 40.0, since=n, what="40 s of case after the loop closed", timeout_s=60)
    answers.close()
    bis.close()
    wait_for(lambda: victim.exists() and victim.stat().st_size > 20000, what="flushed chunks", timeout_s=60)
    kill_ns = time.time_ns()
    procs.kill9("victim")
    for name in ("patient", "controller", "monitor", "pump", "ref"):
        procs.stop(name)
    with pytest.raises(McapError):
        with open(victim, "rb") as f:
            make_reader(f).get_summary()  # no summary: the writer never finished
    got = load(victim)
    assert not got.complete
    have = {(m.topic, m.sequence) for m in got.messages}
    old = [(m.topic, m.sequence) for m in load(ref).messages
           if m.encoding == "json" and m.publish_time < kill_ns - 1_000_000_000 and "/recorder/" not in m.topic]
    assert len(old) > 100
    missing = [k for k in old if k not in have]
    assert missing == []
    fixed = tmp_path / "fixed.mcap"
    p = subprocess.run([sys.executable, "-m", "mcps", "recover", str(victim), "-o", str(fixed)], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    with open(fixed, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(got.messages)


def test_replay_into_another_room_keeps_payloads_order_and_timing(procs, hub, tmp_path):
    src = tmp_path / "wall.mcap"
    procs.start("rec", "record", "--out", str(src))
    wall = ["--clock", "wall", "--await-recorder"]
    for name, args in (("monitor", ["monitor", *wall]), ("pump", ["pump", *wall, "--speed", "4"]),
                       ("controller", ["controller", *wall]),
                       ("patient", ["patient", *wall, "--speed", "4", "--duration-min", "60"])):
        procs.start(name, *args)
    bis_key = keys.bis("or1", "monitor1")

    def recorded_bis() -> int:  # BIS samples in the file so far (its chunks are flushed every 0.5 s)
        try:
            return sum(m.topic == bis_key for m in load(src, partial_ok=True).messages)
        except RecordingError:
            return 0
    wait_for(lambda: src.exists() and recorded_bis() >= 20, what="20 BIS samples recorded", timeout_s=90)
    for name in ("patient", "controller", "monitor", "pump", "rec"):
        procs.stop(name)
    rec = load(src)
    recorded = [m for m in rec.messages if m.topic == bis_key]
    assert len(recorded) >= 15
    _, session = hub
    got = []
    sub = session.declare_subscriber(keys.bis("replay1", "monitor1"),
                                     lambda s: got.append((time.perf_counter(), s.payload.to_bytes())))
    speed = 10.0
    t = threading.Thread(target=replay, args=(rec, ReplayOptions(speed=speed, room="replay1", key_filter=bis_key),
                                              ZenohOptions(connect=(f"tcp/127.0.0.1:{procs.hub_port}",))))
    t.start()
    t.join(60)
    wait_for(lambda: len(got) == len(recorded), what="every replayed sample", timeout_s=10)
    sub.undeclare()
    assert [p for _, p in got] == [m.data for m in recorded]  # same payloads, same order
    # the recorded timing is kept: no sample goes out before its time (recorded offset / speed) after the
    # first; a loaded machine can only make it later, so this holds whatever the load (no speed is asserted)
    due = (np.array([m.log_time for m in recorded]) - recorded[0].log_time) / 1e9 / speed
    arrived = np.array([t for t, _ in got]) - got[0][0]
    assert np.all(arrived >= due - 0.005), (due, arrived)


@pytest.mark.parametrize("content", [b"", b"hello, not an mcap", b"\x89MCAP0\r\n" + b"\x00" * 50])
def test_bad_recordings_give_a_clear_error(tmp_path, content):
    f = tmp_path / "bad.mcap"
    f.write_bytes(content)
    with pytest.raises(RecordingError):
        load(f)
    for cmd in (["info", str(f)], ["replay", str(f)], ["audit", str(f)]):
        p = subprocess.run([sys.executable, "-m", "mcps", *cmd], capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "error:" in p.stderr and "Traceback" not in p.stderr, (cmd, p.stderr)


def test_truncated_recording_is_read_up_to_its_last_complete_chunk(lockstep_recording, tmp_path):
    full = load(lockstep_recording)
    cut = tmp_path / "cut.mcap"
    data = lockstep_recording.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    part = load(cut)
    assert not part.complete and 0 < len(part.messages) < len(full.messages)
    assert {(m.topic, m.sequence) for m in part.messages} <= {(m.topic, m.sequence) for m in full.messages}


def test_split_by_size_writes_a_series_of_complete_files(tmp_path):
    """--split-mb: each part is a finished MCAP with the session metadata; together they hold every message."""
    from mcps.core.messages import BisMeasurement, encode
    from recorder.writer import McapSession, RecorderConfig
    cfg = RecorderConfig(out=tmp_path / "s.mcap", split_bytes=30_000, chunk_size=4096, case_config='{"patient": 13}')
    s = McapSession(cfg)
    key = keys.bis("or1", "monitor1")
    n = 3000
    for i in range(n):
        data = encode(BisMeasurement(source="monitor1", seq=i, stamp_ns=i + 1, t_s=float(i), step=i, bis=50.0,
                                     signal_quality_pct=95.0, valid=True))
        s.write(key, "BisMeasurement", True, data, i + 1, i + 1, i)
    s.finish()
    s.finish()  # idempotent
    assert len(s.paths) >= 3
    seqs = []
    for p in s.paths:
        part = load(p)
        assert part.complete and part.meta("session")["session_id"] == s.session_id
        assert part.meta("case")["patient"] == "13"
        seqs += [m.sequence for m in part.messages]
    assert seqs == list(range(n))


def test_typed_reading_skips_what_does_not_validate_and_info_and_replay_leave_it_out(tmp_path):
    """A payload on a valid channel that no longer validates (a damaged or altered file) is skipped by
    Recording.typed, listed by invalid(), counted by info and never replayed."""
    from mcps.core.messages import Alarm, encode
    from recorder.info import summarise
    from recorder.replay import _selected
    from recorder.writer import McapSession, RecorderConfig
    s = McapSession(RecorderConfig(out=tmp_path / "s.mcap"))
    key = keys.bis("or1", "monitor1")
    for i in range(5):
        data = encode(BisMeasurement(source="monitor1", seq=i, stamp_ns=i + 1, t_s=float(i), step=i, bis=60.0 - i,
                                     signal_quality_pct=95.0, valid=True))
        if i == 3:
            data = data.replace(b'"bis":57.0', b'"bis":300.0')  # out of range: not a BIS
        s.write(key, "BisMeasurement", True, data, 1000 + i, i + 1, i)
    s.write(keys.alarm("or1", "monitor", "monitor1"), "Alarm", True, encode(Alarm(
        source="monitor1", seq=0, stamp_ns=9, t_s=4.0, alarm_id="a1", priority="high", condition="electrode-off",
        text="check electrodes")), 1005, 9, 0)
    s.write(keys.recorder_event("or1", "recorder1"), "RecorderEvent", True, encode(RecorderEvent(
        source="recorder1", seq=0, stamp_ns=10, kind="gap", key=key, detail="2 missing", missing_from_seq=5,
        missing_count=2)), 1006, 10, 0)
    s.finish()
    rec = load(s.paths[0])
    typed = rec.typed(BisMeasurement)
    assert [d.msg.bis for d in typed] == [60.0, 59.0, 58.0, 56.0]
    assert all(isinstance(d.msg, BisMeasurement) and d.rec.topic == key for d in typed)
    assert [m.sequence for m in rec.invalid()] == [3]
    summary = summarise(rec)
    assert summary.undecodable == 1 and summary.invalid == 0
    assert [(a.priority, a.condition) for a in summary.alarms] == [("high", "electrode-off")]
    assert [(g.key, g.missing) for g in summary.gaps] == [(key, 2)]
    sent = _selected(rec, ReplayOptions(room="replay1"))
    assert len(sent) == 6 and b'"bis":300.0' not in b"".join(data for _, _, data in sent)
    assert {k for _, k, _ in sent} == {keys.bis("replay1", "monitor1"), keys.alarm("replay1", "monitor", "monitor1"),
                                       keys.recorder_event("replay1", "recorder1")}


def test_replay_announces_a_recorded_device_as_the_device_info_it_gave():
    from mcps.core.messages import DeviceInfo, schema_versions
    from recorder.replay import _device_info
    from recorder.writer import device_metadata
    info = DeviceInfo(source="pump1", seq=3, stamp_ns=5, kind="pump", room="or1", software_version="1.0", clock="sim",
                      dt_s=1.0, schema_versions=schema_versions(), drug="propofol", concentration_mg_per_ml=10.0,
                      max_rate_ml_per_h=1200.0, max_bolus_ml=20.0, detail={"library": "adult"})
    got = _device_info(device_metadata(info), "replay1")
    assert got is not None
    assert (got.room, got.kind, got.source, got.detail, got.max_rate_ml_per_h, got.schema_versions) == \
        ("replay1", "pump", "pump1", {"library": "adult"}, 1200.0, info.schema_versions)
    broken = device_metadata(info) | {"kind": "toaster"}
    assert _device_info(broken, "replay1") is None
    assert _device_info({k: v for k, v in device_metadata(info).items() if k != "dt_s"}, "replay1") is None
