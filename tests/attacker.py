"""An attacker on the room's network: a Zenoh session of its own, driven line by line over stdin/stdout.

    ip netns exec NS python tests/attacker.py --room or1 --connect tcp/10.232.9.1:7447 [--config F] [--cfg K:V]

Each request is one JSON object on a line; the answer is one JSON object on a line (`{"ok": true, ...}` or
`{"ok": false, "error": ...}`). Besides attacking, the session watches the room as any participant may
(pump status and answers, patient state, BIS, controller state, alarms), so a test running outside the
namespaces sees what happened through the same network. `Attacker` is the test side of it.

Requests (`op`):
- `send`: messages of one type (`type`, `fields`) on `key`, `n` times every `period_s` (or for `duration_s`
  as fast as it can), `vary` adding k * step to numeric fields, signed with `sign_key` if given; stamps taken at each put;
  `block`: the publisher (declared by the first send on a key) puts as the room's devices do, RELIABLE and BLOCK.
- `put`: raw bytes (`hex`, or `size` zero bytes) on `key`, `n` times; `keys`: one put on each of `n`
  distinct keys `prefix/<k>`.
- `token` / `untoken`: declare / undeclare a liveliness token.
- `race`: wait until the liveliness token on `watch` goes, then send (as `send`) at once; answers the delay.
- `info`: a device's DeviceInfo detail.
- `get`: one stream's items from `since` (at most `limit`), and the stream's length.
- `answers`: counts of the pump's answers by sender and verdict, from `since`.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import zenoh

from mcps.core import keys, messages
from mcps.core.messages import now_us
from mcps.core.net import ZenohOptions, matched, open_session, replies
from mcps.core.signing import SigningKey

STREAMS = {"status": ("pump", "status"), "answers": ("pump", "answer"), "patients": ("patient", "state"),
           "bis": ("monitor", "bis"), "states": ("controller", "state")}


class Watch:
    def __init__(self, session: zenoh.Session, room: str) -> None:
        self.lock = threading.Lock()
        self.items: dict[str, list[dict]] = {name: [] for name in [*STREAMS, "alarms"]}
        self.subs = [session.declare_subscriber(keys.any_of(room, kind, sig), self._add(name))
                     for name, (kind, sig) in STREAMS.items()]
        self.subs.append(session.declare_subscriber(f"{keys.PREFIX}/{room}/*/*/alarm", self._add("alarms")))

    def _add(self, name: str) -> Any:
        box = self.items[name]

        def on(sample: zenoh.Sample) -> None:
            try:
                d = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            if isinstance(d, dict):
                d["_key"] = str(sample.key_expr)
                with self.lock:
                    box.append(d)
        return on


class Agent:
    def __init__(self, session: zenoh.Session, room: str) -> None:
        self.session, self.room = session, room
        self.watch = Watch(session, room)
        self.tokens: dict[str, Any] = {}
        self.pubs: dict[str, Any] = {}

    def pub(self, key: str, block: bool = False) -> Any:
        """A publisher on `key`, once its session knows of a subscriber (a client drops puts until the router
        has told it of one: single commands right after the declaration would be lost on the way out).
        Zenoh's default congestion control (drop), or with `block` the room's own (RELIABLE, BLOCK)."""
        if key not in self.pubs:
            pub = self.session.declare_publisher(key, **(
                {"reliability": zenoh.Reliability.RELIABLE, "congestion_control": zenoh.CongestionControl.BLOCK}
                if block else {}))
            matched(pub, time.monotonic() + 5.0)
            self.pubs[key] = pub
        return self.pubs[key]

    def message(self, type_name: str, fields: dict, vary: dict, k: int, signer: Any = None) -> bytes:
        f = dict(fields)
        for name, step in vary.items():
            f[name] = f[name] + step * k
        f["stamp_us"] = now_us()
        msg = getattr(messages, type_name)(**f)
        return messages.encode(signer.sign(msg) if signer is not None else msg)

    def send(self, key: str, type: str, fields: dict, n: int = 1, period_s: float = 0.0,  # noqa: A002
             duration_s: float = 0.0, vary: dict | None = None, sign_key: str = "", block: bool = False) -> dict:
        pub, vary = self.pub(key, block), vary or {}
        signer = SigningKey.load(sign_key) if sign_key else None
        k, t0 = 0, time.monotonic()
        while (k < n) if not duration_s else (time.monotonic() - t0 < duration_s):
            pub.put(self.message(type, fields, vary, k, signer))
            k += 1
            if period_s:
                time.sleep(max(0.0, t0 + k * period_s - time.monotonic()))
        return {"sent": k}

    def put(self, key: str, n: int = 1, hex: str = "", size: int = 0, period_s: float = 0.0) -> dict:  # noqa: A002
        payload = bytes.fromhex(hex) if hex else bytes(size)
        for _ in range(n):
            self.session.put(key, payload)
            if period_s:
                time.sleep(period_s)
        return {"sent": n}

    def keys(self, prefix: str, n: int, hex: str = "7b7d") -> dict:  # noqa: A002
        payload = bytes.fromhex(hex)
        for k in range(n):
            self.session.put(f"{prefix}/{k}", payload)
        return {"sent": n}

    def token(self, key: str) -> dict:
        self.tokens[key] = self.session.liveliness().declare_token(key)
        return {}

    def untoken(self, key: str) -> dict:
        self.tokens.pop(key).undeclare()
        return {}

    def race(self, watch: str, timeout_s: float = 60.0, **send: Any) -> dict:
        gone = threading.Event()
        t_gone: list[float] = []

        def on(sample: zenoh.Sample) -> None:
            if sample.kind == zenoh.SampleKind.DELETE and not gone.is_set():
                t_gone.append(time.monotonic())
                gone.set()
        sub = self.session.liveliness().declare_subscriber(watch, on)
        try:
            self.pub(send["key"])
            print(json.dumps({"ok": True, "armed": True}), flush=True)  # the test may now kill the holder
            if not gone.wait(timeout_s):
                raise TimeoutError(f"the token on {watch} did not go within {timeout_s} s")
            delay_s = time.monotonic() - t_gone[0]
            out = self.send(**send)
        finally:
            sub.undeclare()
        return {**out, "first_after_s": delay_s}

    def info(self, kind: str, dev: str) -> dict:
        got = list(replies(self.session, keys.info(self.room, kind, dev), messages.DeviceInfo, 5.0))
        return {"detail": dict(got[0].detail) if got else None}

    def get(self, stream: str, since: int = 0, limit: int = 5000) -> dict:
        with self.watch.lock:
            box = self.watch.items[stream]
            return {"len": len(box), "items": box[since:since + limit]}

    def answers(self, since: int = 0) -> dict:
        with self.watch.lock:
            box = self.watch.items["answers"][since:]
            tally = Counter(f"{a.get('command_source')}:{'accepted' if a.get('accepted') else 'refused'}" for a in box)
            reasons = sorted({str(a.get("reason", "")) for a in box if not a.get("accepted")})[:20]
            return {"len": since + len(box), "tally": dict(tally), "reasons": reasons}


def serve(agent: Agent) -> None:
    print(json.dumps({"ok": True, "ready": True}), flush=True)
    for line in sys.stdin:
        try:
            req = json.loads(line)
            op = req.pop("op")
            out = {"ok": True, **getattr(agent, op)(**req)}
        except Exception as e:  # noqa: BLE001 - reported to the test, which fails on it
            out = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        print(json.dumps(out), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--room", default="or1")
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--config", default=None)
    ap.add_argument("--cfg", action="append", default=[])
    a = ap.parse_args(argv)
    cfg = tuple(tuple(c.split(":", 1)) for c in a.cfg)
    opts = ZenohOptions(mode="client", connect=tuple(a.connect), config_file=a.config, cfg=cfg)
    session = open_session(opts)
    try:
        serve(Agent(session, a.room))
    finally:
        session.close()
    return 0


class Attacker:
    """The test's handle on an attacker process: `call(op, **args)` returns its answer, failing on an error."""

    def __init__(self, cmd_prefix: list[str], room: str, connect: str, log: Path, config: str | None = None,
                 cfg: tuple[str, ...] = ()) -> None:
        from conftest import popen
        args = [*cmd_prefix, sys.executable, str(Path(__file__).resolve()), "--room", room, "--connect", connect]
        if config:
            args += ["--config", config]
        for c in cfg:
            args += ["--cfg", c]
        self.err = open(log, "ab")  # noqa: SIM115 - closed in close()
        self.proc = popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.err, text=True, bufsize=1)
        self._read(60.0)

    def _read(self, timeout_s: float) -> dict:
        box: list[str] = []
        t = threading.Thread(target=lambda: box.append(self.proc.stdout.readline()), daemon=True)  # type: ignore[union-attr]
        t.start()
        t.join(timeout_s)
        if not box or not box[0]:
            raise AssertionError(f"the attacker did not answer within {timeout_s} s (exit code {self.proc.poll()})")
        out = json.loads(box[0])
        if not out.get("ok"):
            raise AssertionError(f"the attacker failed: {out.get('error')}")
        return dict(out)

    def request(self, op: str, **args: Any) -> None:
        self.proc.stdin.write(json.dumps({"op": op, **args}) + "\n")  # type: ignore[union-attr]

    def call(self, op: str, timeout_s: float = 120.0, **args: Any) -> dict:
        self.request(op, **args)
        return self._read(timeout_s)

    def items(self, stream: str, since: int = 0) -> list[dict]:
        out: list[dict] = []
        while True:
            got = self.call("get", stream=stream, since=since + len(out))
            out += got["items"]
            if since + len(out) >= got["len"] or not got["items"]:
                return out

    def length(self, stream: str) -> int:
        return int(self.call("get", stream=stream, since=0, limit=0)["len"])

    def close(self) -> None:
        from conftest import stop_groups
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        stop_groups([self.proc])
        self.err.close()


if __name__ == "__main__":
    sys.exit(main())
