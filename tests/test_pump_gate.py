"""The pump's command gate as a pure core (devices/pump/safety.py): identity, bounded sequence numbers,
who the lease passes to after its holder's death, and latched alarms.

The attacks measured on the network (spoofed holder id with a huge sequence number, the lease race
after a kill -9, floods of refused commands) replayed against the core, command by command."""
from __future__ import annotations

import copy

import msgspec
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from devices.pump.model import DrugLibraryEntry, PumpError
from devices.pump.safety import MAX_SEQ_STEP, AlarmLatch, CommandGate, SafetyConfig, Watchdog
from mcps.core.messages import PumpCommand
from mcps.core.signing import SigningKey, Verifier

KEYS = {c: SigningKey.generate(c) for c in ("controller1", "controller2", "controller3")}
VERIFIER = Verifier({c: k.public for c, k in KEYS.items()})
CFG = SafetyConfig(lease_s=5.0, watchdog_s=3.0, hold_s=10.0, standby_controllers=("controller2",),
                   takeover_grace_s=10.0, alarm_clear_s=5.0)


def gate(signed: bool = True, cfg: SafetyConfig = CFG) -> CommandGate:
    return CommandGate(DrugLibraryEntry(), cfg, VERIFIER if signed else None)


def cmd(controller: str = "controller1", seq: int = 0, action: str = "rate", rate: float = 100.0, *,
        sign: bool = True, **over) -> PumpCommand:
    fields: dict = dict(source=controller, seq=seq, stamp_us=1_700_000_000_000_000, controller_id=controller,
                        t_s=0.0, step=-1, action=action, rate_ml_per_h=rate, ttl_s=3.0)
    fields.update(over)
    c = PumpCommand(**fields)
    return KEYS[controller].sign(c) if sign and controller in KEYS else c


def send(g: CommandGate, c: PumpCommand, now_s: float, **kw):
    return g.check_command(c, age_s=0.0, now_s=now_s, **kw)


def state(g: CommandGate) -> tuple:
    return (g.lease_holder, g.lease_renewed_s, dict(g.last_seq), g.previous_holder, g.vacated_s, g.takeover_by,
            g.dose_limited, g.dose_last_hour_mg)


def alarm_changes(g: CommandGate) -> list[tuple[str, str, bool, int]]:
    return [(c.condition, c.priority, c.active, c.count) for c in g.alarms.drain()]


# -- (a) identity --------------------------------------------------------------------------------
def test_signed_holder_commands_are_accepted_and_forgeries_refused_first_without_any_state_change():
    g = gate()
    assert send(g, cmd(seq=0), 0.0).accepted and g.lease_holder == "controller1"
    before = state(g)
    forgeries = [
        cmd(seq=1, sign=False),                                            # unsigned, holder's id
        msgspec.structs.replace(cmd(seq=1), rate_ml_per_h=1200.0),          # signed, then altered
        msgspec.structs.replace(cmd(seq=1), signature=KEYS["controller3"].sign(cmd("controller3", 1)).signature),
        cmd(seq=1, action="release", sign=False),                          # the spoofed release
        cmd(seq=1, action="bolus", bolus_ml=5000.0, sign=False),           # refused before any range check
    ]
    for f in forgeries:
        d = send(g, f, 0.5)
        assert not d.accepted and d.alarm == "command-identity" and d.priority == "high", d
        assert state(g) == before
    d = send(g, cmd("intruder", 0, sign=False), 0.6)
    assert not d.accepted and "unknown controller id" in d.reason and d.priority == "medium"
    assert send(g, cmd(seq=1), 1.0).accepted  # the real holder keeps control


def test_spoofed_holder_with_huge_sequence_is_refused_and_the_real_holder_keeps_control():
    """The measured attack: the holder's id, seq 2^53 - 10^6, 1200 mL/h every 0.2 s."""
    for signed in (True, False):
        g = gate(signed)
        for k in range(5):
            assert send(g, cmd(seq=k), 0.2 * k).accepted
        for i in range(100):
            now = 1.0 + 0.2 * i
            d = send(g, cmd(seq=2**53 - 10**6 + i, rate=1200.0, sign=False), now)
            assert not d.accepted and d.priority == "high"
            assert d.alarm == ("command-identity" if signed else "command-sequence-jump")
            assert g.last_seq["controller1"] == 4 + i and g.lease_holder == "controller1"  # unchanged
            # the real controller is never locked out: its next command is accepted
            assert send(g, cmd(seq=5 + i, rate=80.0), now + 0.1).accepted
        assert g.last_seq["controller1"] == 104


def test_check_by_fields_in_signed_mode_refuses():
    d = gate().check(controller="controller1", seq=0, action="rate", rate_ml_per_h=1.0, bolus_ml=0.0, age_s=0.0,
                     ttl_s=3.0, now_s=0.0)
    assert not d.accepted and d.alarm == "command-identity"


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["controller1", "controller2", "controller3", "x"]),
                          st.integers(0, (1 << 53) - 1), st.sampled_from(["rate", "bolus", "stop", "release"]),
                          st.floats(0.0, 5000.0)), max_size=30))
def test_property_no_unsigned_command_changes_any_state(attacks):
    g = gate()
    assert send(g, cmd(seq=0), 0.0).accepted
    before = state(g)
    for i, (who, seq, action, rate) in enumerate(attacks):
        d = send(g, cmd(who, seq, action, rate, sign=False), 0.01 * i)
        assert not d.accepted and d.alarm == "command-identity"
    assert state(g) == before


# -- (b) sequence numbers ------------------------------------------------------------------------
def test_sequence_numbers_are_bounded_and_a_refused_one_leaves_last_seq():
    g = gate()
    d = send(g, cmd(seq=MAX_SEQ_STEP), 0.0)  # the first of an incarnation must be below the step
    assert not d.accepted and d.alarm == "command-sequence-jump" and "first command" in d.reason
    assert "controller1" not in g.last_seq and g.lease_holder == ""
    assert send(g, cmd(seq=MAX_SEQ_STEP - 1), 0.0).accepted
    last = MAX_SEQ_STEP - 1
    d = send(g, cmd(seq=last + MAX_SEQ_STEP + 1), 0.1)
    assert not d.accepted and d.alarm == "command-sequence-jump" and g.last_seq["controller1"] == last
    d = send(g, cmd(seq=last), 0.2)  # a duplicate: low priority, it happens on a lossy network
    assert not d.accepted and d.alarm == "command-out-of-sequence" and d.priority == "low"
    assert g.last_seq["controller1"] == last
    assert send(g, cmd(seq=last + MAX_SEQ_STEP), 0.3).accepted  # exactly the largest step
    assert g.last_seq["controller1"] == last + MAX_SEQ_STEP
    g.new_incarnation("controller1")  # its token came back: numbered from 0 again
    assert send(g, cmd(seq=0), 0.4).accepted


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 5 * MAX_SEQ_STEP), min_size=1, max_size=40))
def test_property_accepted_exactly_when_strictly_after_and_within_the_step(seqs):
    g = gate(signed=False)
    last: int | None = None
    for i, s in enumerate(seqs):
        d = send(g, cmd(seq=s, sign=False), 0.1 * i)
        expected = (s < MAX_SEQ_STEP) if last is None else (last < s <= last + MAX_SEQ_STEP)
        assert d.accepted == expected
        if expected:
            last = s
        assert g.last_seq.get("controller1") == last  # refused: unchanged


def test_dose_limit_refusals_use_up_the_sequence_so_a_long_spell_does_not_lock_the_holder_out():
    g = gate()
    assert send(g, cmd(seq=0), 0.0).accepted
    for t in range(3000):
        g.record_delivery(float(t), 1.0)  # 3000 mg in the hour: the limit
    assert g.dose_limited
    for k in range(1, 2 * MAX_SEQ_STEP):
        now = 3000.0 + 0.5 * k
        d = send(g, cmd(seq=k), now)
        assert not d.accepted and d.alarm == "dose-limit"
        assert send(g, cmd(seq=k + 2 * MAX_SEQ_STEP, rate=0.0), now).accepted is False  # too far ahead
    assert send(g, cmd(seq=2 * MAX_SEQ_STEP, rate=0.0), 4100.0).accepted  # stopping is always allowed


# -- (c) who the lease passes to -----------------------------------------------------------------
def _held_then_dead(g: CommandGate, death_s: float = 10.0) -> None:
    t, k = 0.0, 0
    while t <= death_s:
        assert send(g, cmd(seq=k), t).accepted
        t, k = t + 1.0, k + 1
    g.expire(now_s=death_s + 0.023)  # kill -9: its token disappears 23 ms later


def test_after_the_holders_death_the_first_claimant_is_refused_and_the_designated_standby_takes_it_at_once():
    g = gate()
    _held_then_dead(g)
    assert g.lease_holder == "" and g.vacancy(10.05) == ("controller1", 10.023)
    for i in range(50):  # a third controller racing for the lease
        d = send(g, cmd("controller3", i, rate=1200.0), 10.046 + 0.1 * i)
        assert not d.accepted and d.alarm == "command-without-lease" and "only controller1, controller2" in d.reason
    assert g.lease_holder == ""
    d = send(g, cmd("controller2", 0, rate=90.0), 15.1)
    assert d.accepted and d.alarm == "" and g.lease_holder == "controller2"
    assert not send(g, cmd("controller3", 50), 30.0).accepted  # held, by whom it should be
    assert not g.alarms.is_active("lease-takeover")


def test_the_dead_holder_restarted_takes_its_lease_back_at_once():
    g = gate()
    _held_then_dead(g)
    g.new_incarnation("controller1")
    assert send(g, cmd(seq=0), 11.0).accepted and g.lease_holder == "controller1"


def test_another_controller_only_after_the_grace_period_and_with_a_high_alarm_until_it_lets_go():
    g = gate()
    _held_then_dead(g)
    alarm_changes(g)
    assert not send(g, cmd("controller3", 0), 10.023 + 9.99).accepted
    d = send(g, cmd("controller3", 1), 10.023 + 10.0)
    assert d.accepted and d.alarm == "lease-takeover" and d.priority == "high" and g.lease_holder == "controller3"
    assert ("lease-takeover", "high", True, 1) in alarm_changes(g)
    for k in range(2, 40):  # its own accepted commands never clear it
        assert send(g, cmd("controller3", k), 20.0 + k).accepted
    assert g.alarms.is_active("lease-takeover")
    g.expire(now_s=60.0)  # it dies in turn; the designated standby takes over: the condition is over
    assert send(g, cmd("controller2", 0), 60.5).accepted
    assert not g.alarms.is_active("lease-takeover")
    assert [c for c in alarm_changes(g) if c[0] == "lease-takeover"] == [("lease-takeover", "high", False, 1)]


def test_a_lease_run_out_by_silence_passes_by_the_same_rule():
    g = gate()
    assert send(g, cmd(seq=0), 0.0).accepted
    # no expire(): the holder fell silent (hung); its lease ran out at t = 5
    assert not send(g, cmd("controller3", 0), 6.0).accepted
    assert send(g, cmd("controller3", 1), 15.0).accepted and g.alarms.is_active("lease-takeover")


def test_after_a_release_by_its_holder_the_lease_is_free_for_any_controller():
    g = gate()
    assert send(g, cmd(seq=0), 0.0).accepted
    assert not send(g, cmd("controller3", 0, action="release"), 1.0).accepted
    assert send(g, cmd(seq=1, action="release"), 1.0).accepted and g.lease_holder == ""
    d = send(g, cmd("controller3", 1), 1.5)
    assert d.accepted and d.alarm == "" and g.lease_holder == "controller3"


def test_expire_without_a_time_counts_the_grace_from_when_the_lease_would_run_out():
    g = gate()
    assert send(g, cmd(seq=0), 0.0).accepted
    g.expire()
    assert g.vacancy(0.1) == ("controller1", 5.0)
    assert not send(g, cmd("controller3", 0), 14.9).accepted
    assert send(g, cmd("controller3", 1), 15.0).accepted


# -- (d) latched alarms --------------------------------------------------------------------------
def test_a_flood_of_ten_thousand_refused_commands_raises_one_alarm_with_its_count():
    g = gate()
    assert send(g, cmd(seq=0), 0.0).accepted
    alarm_changes(g)
    for i in range(10_000):
        now = 0.001 * i
        d = send(g, cmd("controller3", i + 1, rate=100.0), now)  # valid, signed, but not the holder
        assert not d.accepted and d.alarm == "command-without-lease" and d.priority == "medium"
        if i % 500 == 0:
            assert send(g, cmd(seq=1 + i // 500), now).accepted  # the holder keeps its lease renewed
    assert alarm_changes(g) == [("command-without-lease", "medium", True, 1)]  # one alarm raised, not 10,000
    assert g.alarms.count("command-without-lease") == 10_000
    g.alarms.update(10.0 + CFG.alarm_clear_s)  # the flood is over: it clears by itself, with the total
    assert alarm_changes(g) == [("command-without-lease", "medium", False, 10_000)]


def test_a_high_alarm_is_not_cleared_by_another_partys_accepted_command():
    g = gate()
    assert send(g, cmd(seq=0), 0.0).accepted
    assert not send(g, cmd(seq=1, sign=False), 0.1).accepted  # a forgery in the holder's name: high
    assert g.alarms.active["command-identity"].priority == "high"
    for k in range(2, 12):  # the holder's accepted commands (and time short of the quiet period)
        assert send(g, cmd(seq=k), 0.1 + 0.4 * k).accepted
    assert g.alarms.is_active("command-identity")
    assert not send(g, cmd("controller3", 0, sign=False), 4.0).accepted  # another id: counted, stays high
    assert g.alarms.active["command-identity"].priority == "high"
    assert send(g, cmd(seq=12), 4.0 + CFG.alarm_clear_s).accepted  # quiet for the period: its condition cleared
    assert not g.alarms.is_active("command-identity")


def test_the_watchdogs_high_alarm_clears_only_when_supervision_is_restored():
    g = gate()
    w = Watchdog(CFG, alarms=g.alarms)
    _held_then_dead(g)
    alarm_changes(g)
    assert w.update(10.5, 10.0, holder_present=False, supervised=True, holder="controller1") == "safe-hold"
    for t in (11.0, 12.0, 13.0):  # raised once, however often it is checked
        w.update(t, 10.0, holder_present=False, supervised=True)
    assert alarm_changes(g) == [("controller-silent", "high", True, 1)]
    for i in range(20):  # a third controller's attempts change nothing
        assert not send(g, cmd("controller3", i), 13.0 + 0.1 * i).accepted
    assert w.update(20.6, 10.0, holder_present=False, supervised=True) == "fallback"
    assert g.alarms.active["controller-silent"].priority == "high"
    assert send(g, cmd("controller2", 0), 21.0).accepted  # the designated standby takes over
    w.restore(21.0)
    assert w.state == "running" and not g.alarms.is_active("controller-silent")


def test_dose_limit_alarm_is_sustained_until_the_hour_has_room():
    g = gate()
    assert send(g, cmd(seq=0), 0.0).accepted
    for t in range(3000):
        g.record_delivery(float(t), 1.0)
    assert g.alarms.is_active("dose-limit") and g.alarms.active["dose-limit"].priority == "high"
    assert send(g, cmd(seq=1, rate=0.0), 3000.0).accepted
    g.alarms.update(3000.0 + 100 * CFG.alarm_clear_s)
    assert g.alarms.is_active("dose-limit")  # not cleared by quiet, nor by the accepted stop
    g.record_delivery(3999.0, 0.0)  # the first 400 s have left the rolling hour: 2600 mg < 90 %
    assert not g.dose_limited and not g.alarms.is_active("dose-limit")


def test_alarm_latch_escalates_once_and_counts():
    latch = AlarmLatch(clear_s=1.0)
    assert latch.occur("c", "medium", "one", 0.0)
    assert not latch.occur("c", "low", "two", 0.1)
    assert latch.occur("c", "high", "three", 0.2)  # escalation is a change
    assert not latch.occur("c", "medium", "four", 0.3)
    latch.update(1.2)
    assert latch.is_active("c")
    latch.update(1.3)
    assert [(c.priority, c.active, c.count, c.text) for c in latch.drain()] == [
        ("medium", True, 1, "one"), ("high", True, 3, "three"), ("high", False, 4, "c: no occurrence for 1 s (4 in all)")]
    assert latch.drain() == []


# -- configuration and the behaviour kept --------------------------------------------------------
def test_bad_safety_configuration_raises_a_pump_error():
    for bad in (dict(takeover_grace_s=-1.0), dict(alarm_clear_s=0.0), dict(standby_controllers=["c2"]),
                dict(standby_controllers=("",)), dict(lease_s=0.0)):
        with pytest.raises(PumpError):
            SafetyConfig(**bad)


def test_unsigned_gate_keeps_the_old_checks():
    g = gate(signed=False)
    d = g.check(controller="c1", seq=0, action="rate", rate_ml_per_h=5000.0, bolus_ml=0.0, age_s=0.0, ttl_s=3.0,
                now_s=0.0)
    assert not d.accepted and d.alarm == "rate-limit" and d.priority == "medium"
    d = g.check(controller="c1", seq=0, action="spin", rate_ml_per_h=0.0, bolus_ml=0.0, age_s=0.0, ttl_s=3.0,
                now_s=0.0)
    assert not d.accepted and d.alarm == "" and "unknown action" in d.reason
    g2 = copy.deepcopy(g)
    assert g2.check(controller="c1", seq=0, action="rate", rate_ml_per_h=10.0, bolus_ml=0.0, age_s=0.0, ttl_s=3.0,
                    now_s=0.0).accepted


# -- no silent refusal: a command's form and its sender's presence, before lease and limits ------------
@pytest.mark.parametrize("signed", [True, False])
def test_a_command_whose_source_is_not_its_controller_is_refused_without_any_state_change(signed):
    g = gate(signed)
    before = state(g)
    d = send(g, cmd(source="controller3"), 0.0)  # signed by controller1's key, sent under another source
    assert not d.accepted and d.alarm == "command-malformed"
    assert d.reason == "source controller3 is not the command's controller_id controller1"
    assert state(g) == before


@pytest.mark.parametrize("stamp_us", [1_700_000_000, 1_700_000_000_000, 10**15 - 1])
def test_a_stamp_in_seconds_or_milliseconds_is_refused_with_a_hint(stamp_us):
    g = gate(signed=False)
    d = send(g, cmd(stamp_us=stamp_us), 0.0)
    assert not d.accepted and d.alarm == "command-malformed" and "seconds or milliseconds" in d.reason
    assert g.lease_holder == ""
    assert send(g, cmd(stamp_us=10**15), 0.0).accepted  # the first stamp in us that passes


def test_a_controller_without_a_liveliness_token_is_refused_and_takes_no_lease():
    g = gate(signed=False)
    d = send(g, cmd(), 0.0, token_alive=False)
    assert not d.accepted and d.alarm == "command-without-token"
    assert d.reason == "controller controller1 has no liveliness token"
    assert g.lease_holder == "" and "controller1" not in g.last_seq
    assert send(g, cmd(), 0.1).accepted  # its token seen: the same command (sequence 0) now takes the lease


@pytest.mark.parametrize(("restorer", "text"), [
    ("controller1", "lease holder controller1 back: supervision restored"),
    ("controller2", "controller controller2 took over from controller1: supervision restored"),
])
def test_the_end_of_controller_silent_names_who_restored_supervision(restorer, text):
    w = Watchdog(CFG, alarms=AlarmLatch(CFG.alarm_clear_s))
    assert w.update(0.0, 0.0, True, True, holder="controller1") == "running"
    assert w.update(CFG.watchdog_s + 1.0, 0.0, True, True, holder="controller1") == "safe-hold"
    w.restore(CFG.watchdog_s + 2.0, restorer)
    ended = [c for c in w.alarms.drain() if c.condition == "controller-silent" and not c.active]
    assert [c.text for c in ended] == [text]
