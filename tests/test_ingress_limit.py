"""The router's ingress limit (mcps.core.net.ingress_limits, `mcps router --ingress-limit-hz`, the secured
template): real Zenoh sessions on loopback, a router with the limit and three clients. One client floods the
BIS key as fast as it can; another puts on the same key well under the limit; a subscriber counts what the
router routed. The flood is cut to the limit, the other client's samples all pass, and a key no rule names
is not limited."""
from __future__ import annotations

import json
import time

import zenoh
from conftest import free_port, wait_for

from mcps.app import secure
from mcps.core import keys
from mcps.core.net import DEFAULT_INGRESS_LIMIT_HZ, INGRESS_LIMITED, ZenohOptions, ingress_limits, zenoh_config

HZ = 50.0


def _session(mode: str, port: int, limit_hz: float = 0.0) -> zenoh.Session:
    ep = f"tcp/127.0.0.1:{port}"
    opts = ZenohOptions(mode=mode, listen=(ep,) if mode == "router" else (), connect=() if mode == "router" else (ep,),
                        cfg=(("downsampling", json.dumps(ingress_limits(limit_hz))),) if limit_hz else ())
    return zenoh.open(zenoh_config(opts))


def test_a_flooding_client_is_cut_to_the_limit_and_nobody_else_is():
    port = free_port()
    router = _session("router", port, HZ)
    sub, flooder, honest = (_session("client", port) for _ in range(3))
    got: dict[str, int] = {}

    def on(s: zenoh.Sample) -> None:
        k = f"{s.key_expr}:{len(s.payload.to_bytes())}"
        got[k] = got.get(k, 0) + 1
    try:
        subs = [sub.declare_subscriber("mcps/**", on)]
        bis = keys.bis("or1", "monitor1")
        flood, slow, junk = (flooder.declare_publisher(bis), honest.declare_publisher(bis),
                             flooder.declare_publisher("mcps/or1/junk/1"))
        wait_for(lambda: flood.matching_status.matching and slow.matching_status.matching, what="the subscriber")
        t0, n_flood, n_slow, n_junk = time.monotonic(), 0, 0, 0
        while time.monotonic() - t0 < 2.0:
            flood.put(b"f" * 100)
            n_flood += 1
            if n_flood % 50 == 0:
                junk.put(b"j" * 7)
                n_junk += 1
            if time.monotonic() - t0 >= n_slow * 0.1:  # 10 a second: a wall-clock monitor at speed 10
                slow.put(b"s" * 3)
                n_slow += 1
        wait_for(lambda: got.get(f"{bis}:3", 0) >= n_slow and got.get("mcps/or1/junk/1:7", 0) >= n_junk,
                 what="the honest client's samples and the unlimited key's")
        time.sleep(0.3)
        routed = got.get(f"{bis}:100", 0)
        assert n_flood > 20 * HZ * 2.0  # a flood indeed (far above the limit)
        assert 0 < routed <= HZ * 2.0 * 1.2 + 5, (routed, n_flood)
        assert got[f"{bis}:3"] == n_slow and got["mcps/or1/junk/1:7"] == n_junk
        del subs
    finally:
        for s in (flooder, honest, sub, router):
            s.close()


def test_the_limit_names_the_loops_signals_and_the_secured_router_has_it():
    rules = ingress_limits(DEFAULT_INGRESS_LIMIT_HZ)[0]["rules"]
    assert {r["key_expr"] for r in rules} == {f"mcps/*/{k}/*/{s}" for k, s in INGRESS_LIMITED}
    rendered = secure.render([secure.Identity.parse("monitor:monitor1@or1")], "mtls")
    assert rendered["router.json5"]["downsampling"] == ingress_limits(DEFAULT_INGRESS_LIMIT_HZ)
    assert "downsampling" not in secure.render([secure.Identity.parse("monitor:monitor1@or1")], "mtls",
                                               ingress_limit_hz=0.0)["router.json5"]
