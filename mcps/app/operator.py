"""`mcps cmd`: one operator command, published for the room's controller (or a simulated fault).

With `--signing-key <id>.key` the command is signed (mcps.core.signing) in that operator's name; a
controller started with `--keys DIR` obeys only commands signed by one of its configured operators
(and publishes the refusal of any other as an `operator-command-refused` alarm). Fault injections are
a test facility and are not signed."""
from __future__ import annotations

import dataclasses
import time
from typing import Any, cast

import zenoh

from mcps.core import keys
from mcps.core.errors import McpsError
from mcps.core.messages import FaultInjection, Message, OperatorCommand, encode, now_us
from mcps.core.net import DEFAULT_PORT, EndpointUnreachable, ZenohOptions, matched, open_session, token_seen
from mcps.core.signing import SigningKey

DEFAULT_OPERATOR = "operator1"
RECEIVER_WAIT_S = 5.0  # how long `mcps cmd` looks for the command's receiver before it gives up

ACTIONS = ("set-target-bis", "set-target-ce", "bolus", "pause", "resume", "switch-algorithm", "ack-alarm", "fault")


class OperatorError(McpsError, ValueError):
    """An operator command that cannot be sent: unknown action, bad arguments, or nobody to receive it."""


class NobodyToReceive(OperatorError):
    """No receiver of the command (its liveliness token) was seen: says where it looked and what to check."""

    def __init__(self, who: str, room: str, net: ZenohOptions) -> None:
        self.who, self.room = who, room
        where = (", ".join(net.connect) if net.connect else net.config_file or
                 f"the default loopback network (tcp/127.0.0.1:{DEFAULT_PORT})")
        super().__init__(
            f"nobody received the command: no {who} seen in room {room!r} through {where} within "
            f"{RECEIVER_WAIT_S:g} s. Check the endpoint (`mcps up` prints it: mcps cmd --connect ENDPOINT), "
            f"the room (--room) and that the case's {who} is running")


def build(action: str, args: list[str], dev_id: str) -> tuple[str, Message]:
    """(signal kind, message) for an action and its arguments; OperatorError on bad input."""
    now = now_us()
    if action not in ACTIONS:
        raise OperatorError(f"unknown action {action!r}; use one of {', '.join(ACTIONS)}")
    if action == "fault":
        if len(args) != 3 or args[2] not in ("on", "off") or "/" not in args[0]:
            raise OperatorError("usage: mcps cmd fault KIND/ID FAULT on|off (e.g. monitor/monitor1 electrode-off on)")
        if args[1] not in ("electrode-off", "artefact", "occlusion", "syringe-empty"):
            raise OperatorError(f"unknown fault {args[1]!r}")
        return args[0], FaultInjection(source=dev_id, seq=0, stamp_us=now, fault=cast(Any, args[1]),
                                       active=args[2] == "on")  # fault and action: checked against their lists above
    fields: dict = {}
    if action in ("set-target-bis", "set-target-ce", "bolus"):
        if len(args) != 1:
            raise OperatorError(f"{action} needs one number")
        try:
            value = float(args[0])
        except ValueError:
            raise OperatorError(f"{action}: {args[0]!r} is not a number") from None
        lim = {"set-target-bis": (1, 99), "set-target-ce": (0, 15), "bolus": (0, 500)}[action]
        if not lim[0] <= value <= lim[1]:
            raise OperatorError(f"{action}: {value} outside {lim[0]}-{lim[1]}")
        fields["value"] = value
    elif action == "switch-algorithm":
        from controller.base import available
        if len(args) != 1 or args[0] not in available():
            raise OperatorError(f"switch-algorithm needs one of {', '.join(available())}")
        fields["algorithm"] = args[0]
    elif action == "ack-alarm":
        if len(args) != 1:
            raise OperatorError("ack-alarm needs an alarm id")
        fields["alarm_id"] = args[0]
    # one message per invocation: a publisher of its own, numbered from 0 like every publisher
    return "operator", OperatorCommand(source=dev_id, seq=0, stamp_us=now, action=cast(Any, action), **fields)


def operator_id(dev_id: str | None, signer: SigningKey | None) -> str:
    """The id the command is sent as: `--id`, else the signing key's, else operator1; a key of another id
    cannot sign it (OperatorError)."""
    if signer is None:
        return dev_id or DEFAULT_OPERATOR
    if dev_id and dev_id != signer.key_id:
        raise OperatorError(f"the signing key is {signer.key_id!r}'s: it cannot sign commands of {dev_id!r}")
    return signer.key_id


def command_session(net: ZenohOptions) -> ZenohOptions:
    """The network of a command's own session. Unless told otherwise (`--mode`, `--config`), a client of the
    hub it connects to (default: the loopback one), not a peer of the room's mesh: a peer takes part in the
    mesh's gossip and dials every device, and such a session was seen deadlocked inside Zenoh's gossip
    handling (about one `mcps cmd` in 90 on a loaded machine, hung until killed). An endpoint nobody listens
    on ends, either way, in NobodyToReceive: a client's session does not open (EndpointUnreachable), a peer's
    opens without it (`exit_on_failure` false) and sees no receiver."""
    if net.mode is None and not net.config_file:
        net = dataclasses.replace(net, mode="client", connect=net.connect or (f"tcp/127.0.0.1:{DEFAULT_PORT}",))
    return dataclasses.replace(net, cfg=(("connect/exit_on_failure", "false"), *net.cfg))


def send(action: str, args: list[str], room: str, dev_id: str | None, net: ZenohOptions,
         signing_key: str = "") -> None:
    signer = SigningKey.load(signing_key) if signing_key else None  # KeyFileError (an McpsError) if unusable
    dev_id = operator_id(dev_id, signer)
    target, msg = build(action, args, dev_id)
    if signer is not None and isinstance(msg, OperatorCommand):
        msg = signer.sign(msg)
    if target == "operator":
        key = keys.operator_command(room, dev_id)
        receiver, who = keys.alive(room, "controller", "*"), "controller"
    else:
        kind, dev = target.split("/", 1)
        key = keys.fault(room, kind, dev)
        receiver, who = keys.alive(room, kind, dev), f"{kind} {dev}"
    deadline = time.monotonic() + RECEIVER_WAIT_S
    try:
        s = open_session(command_session(net), connect_wait_s=RECEIVER_WAIT_S)
    except EndpointUnreachable:
        raise NobodyToReceive(who, room, net) from None
    try:
        # A fresh session knows no routes yet. Wait until the receiver's liveliness token is visible (it
        # declared its subscriptions before its token), then until this session has been told of a subscriber.
        if not token_seen(s, receiver, deadline):
            raise NobodyToReceive(who, room, net)
        # blocking, not dropped, where a queue on its way is full (a link flooded by someone else)
        pub = s.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        # seeing the token is not enough (seen: a command lost while `mcps cmd` exited 0)
        if not matched(pub, deadline):
            raise NobodyToReceive(who, room, net)
        pub.put(encode(msg))
        time.sleep(0.05)
    finally:
        s.close()
