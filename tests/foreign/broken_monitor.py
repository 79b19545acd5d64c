"""A BIS monitor that breaks the protocol on purpose, for the conformance kit to catch (Zenoh and the
standard library only, importing nothing of the project).

It publishes a BisMeasurement every --period-s wall seconds without any patient, with the faults chosen
by --faults (comma-separated, default all of them):

- seq-jump: its sequence numbers go 0, 2, 4, ... (the protocol: +1 per message per key);
- stamp-ms: stamp_us carries milliseconds since the epoch (the protocol: microseconds);
- step-back: its steps count down (the protocol: a monitor copies its patient's step, which never goes back);
- empty-schemas: its DeviceInfo lists no schema versions;
- kind-pump: its DeviceInfo says kind "pump" on a monitor's info key;
- other-source: its messages name another device as their source.
"""
from __future__ import annotations

import argparse
import json
import signal
import time

import zenoh

FAULTS = ("seq-jump", "stamp-ms", "step-back", "empty-schemas", "kind-pump", "other-source")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--room", default="or1")
    p.add_argument("--id", default="broken-bis")
    p.add_argument("--faults", default=",".join(FAULTS))
    p.add_argument("--period-s", type=float, default=0.1)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    args = p.parse_args()
    faults = {f for f in args.faults.split(",") if f}
    unknown = faults - set(FAULTS)
    if unknown:
        p.error(f"unknown faults {sorted(unknown)}; choose from {', '.join(FAULTS)}")
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.listen:
        conf.insert_json5("scouting/gossip/autoconnect_strategy", '{peer: {to_router: "always", to_peer: "greater-zid"}}')
    s = zenoh.open(conf)
    base = f"mcps/{args.room}/monitor/{args.id}"
    source = "someone-else" if "other-source" in faults else args.id

    def on_info(query: zenoh.Query) -> None:
        info = {"schema": "mcps.DeviceInfo/2", "source": args.id, "seq": 0, "stamp_us": time.time_ns() // 1000,
                "kind": "pump" if "kind-pump" in faults else "monitor", "room": args.room,
                "software_version": "broken 0.0", "clock": "wall", "dt_s": 1.0,
                "schema_versions": {} if "empty-schemas" in faults else {"BisMeasurement": 2, "DeviceInfo": 2},
                "drug": "propofol", "concentration_mg_per_ml": 10.0, "max_rate_ml_per_h": 1200.0,
                "detail": {"patient": "patient1"}}
        query.reply(f"{base}/info", json.dumps(info))

    queryable = s.declare_queryable(f"{base}/info", on_info)
    pub = s.declare_publisher(f"{base}/bis", congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    token = s.liveliness().declare_token(f"{base}/alive")
    stopping: list[int] = []
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    k = 0
    try:
        while not stopping:
            stamp = time.time_ns() // 10**6 if "stamp-ms" in faults else time.time_ns() // 1000
            msg = {"schema": "mcps.BisMeasurement/2", "source": source, "seq": 2 * k if "seq-jump" in faults else k,
                   "stamp_us": stamp, "t_s": float(k), "step": 10**6 - k if "step-back" in faults else k, "bis": 90.0,
                   "signal_quality_pct": 95.0, "valid": True}
            pub.put(json.dumps(msg))
            k += 1
            time.sleep(args.period_s)
    finally:
        token.undeclare()
        queryable.undeclare()
        s.close()


if __name__ == "__main__":
    main()
