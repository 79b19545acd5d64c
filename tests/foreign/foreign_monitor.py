"""A BIS monitor of another maker: Zenoh and the Python standard library only, written from the protocol
(PROTOCOL.md, schemas/*.json), importing nothing of the project.

It measures one patient: the one given with --patient, else the first patient whose liveliness token it
sees. Every PatientState of that patient (on its own key, naming itself as source) becomes one
BisMeasurement: the true BIS plus the stimulation the state carries plus seeded Gaussian noise, clamped to
0-100 (PROTOCOL.md, PatientState), with the t_s and step of the
state it measured (PROTOCOL.md, "Time"); on the sim clock a state re-sent for a step already measured gets
the same reading again. It answers DeviceInfo on its info key and declares its liveliness token last.

    python foreign_monitor.py --room or1 --id vendor-bis --connect tcp/127.0.0.1:7447
"""
from __future__ import annotations

import argparse
import json
import random
import signal
import threading
import time

import zenoh

SCHEMA_VERSIONS = {"BisMeasurement": 2, "DeviceInfo": 2, "PatientState": 4}


def session(connect: list[str], listen: list[str]) -> zenoh.Session:
    """A Zenoh peer with multicast scouting off and explicit endpoints (the protocol's way of joining)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    if listen:  # of two listening peers only the greater id dials the other (PROTOCOL.md, "Joining")
        conf.insert_json5("scouting/gossip/autoconnect_strategy", '{peer: {to_router: "always", to_peer: "greater-zid"}}')
    return zenoh.open(conf)


class Monitor:
    def __init__(self, args: argparse.Namespace) -> None:
        self.room, self.id, self.clock, self.dt_s = args.room, args.id, args.clock, args.dt
        self.patient = args.patient
        self.rng = random.Random(args.noise_seed)
        self.noise_std = args.noise_std
        self.seq = 0
        self.last: tuple[int, dict] | None = None  # sim: (step, fields) of the last reading
        self.lock = threading.Lock()
        self.s = session(args.connect, args.listen)
        self.bis_key = f"mcps/{self.room}/monitor/{self.id}/bis"
        self.pub = self.s.declare_publisher(self.bis_key, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        self.subs = [
            self.s.liveliness().declare_subscriber(f"mcps/{self.room}/patient/*/alive", self.on_patient, history=True),
            self.s.declare_subscriber(f"mcps/{self.room}/patient/*/state", self.on_state),
            self.s.declare_queryable(f"mcps/{self.room}/monitor/{self.id}/info", self.on_info),
        ]
        self.token = self.s.liveliness().declare_token(f"mcps/{self.room}/monitor/{self.id}/alive")

    def on_patient(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT and not self.patient and len(parts) == 5:
                self.patient = parts[3]

    def on_info(self, query: zenoh.Query) -> None:
        detail = {"bis_min": "0.0", "bis_max": "100.0"}
        with self.lock:
            if self.patient:
                detail["patient"] = self.patient
        info = {"schema": "mcps.DeviceInfo/2", "source": self.id, "seq": 0, "stamp_us": time.time_ns() // 1000,
                "kind": "monitor", "room": self.room, "software_version": "vendor-bis 0.1", "clock": self.clock,
                "dt_s": self.dt_s, "schema_versions": SCHEMA_VERSIONS, "detail": detail}
        query.reply(f"mcps/{self.room}/monitor/{self.id}/info", json.dumps(info))

    def on_state(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        try:
            st = json.loads(sample.payload.to_bytes())
            ok = (isinstance(st, dict) and st.get("schema") == "mcps.PatientState/4" and len(parts) == 5
                  and st.get("source") == parts[3] and isinstance(st.get("bis_true"), (int, float))
                  and isinstance(st.get("t_s"), (int, float)) and isinstance(st.get("step"), int))
        except ValueError:
            ok = False
        if not ok:
            return
        with self.lock:
            if self.patient and parts[3] != self.patient:
                return
            self.patient = self.patient or parts[3]
            if self.clock == "sim" and self.last is not None and st["step"] <= self.last[0]:
                if st["step"] < self.last[0]:
                    return  # an old state re-sent late
                fields = self.last[1]  # the same step re-sent: the same reading
            else:
                stimulation = st.get("stimulation_bis", 0.0)
                stimulation = float(stimulation) if isinstance(stimulation, (int, float)) else 0.0
                bis = min(100.0, max(0.0, float(st["bis_true"]) + stimulation + self.rng.gauss(0.0, self.noise_std)))
                fields = {"t_s": float(st["t_s"]), "step": st["step"], "bis": bis,
                          "signal_quality_pct": 95.0, "valid": True}
                self.last = (st["step"], fields)
            msg = {"schema": "mcps.BisMeasurement/2", "source": self.id, "seq": self.seq, "stamp_us": time.time_ns() // 1000,
                   **fields}
            self.seq += 1
            self.pub.put(json.dumps(msg))

    def close(self) -> None:
        self.token.undeclare()
        self.s.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--room", default="or1")
    p.add_argument("--id", default="vendor-bis")
    p.add_argument("--patient", default="", help="the patient's id (default: the first one seen)")
    p.add_argument("--clock", default="wall", choices=("wall", "sim"))
    p.add_argument("--dt", type=float, default=1.0, help="sample period announced, case seconds")
    p.add_argument("--noise-seed", type=int, default=1)
    p.add_argument("--noise-std", type=float, default=1.0)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    args = p.parse_args()
    stopping: list[int] = []  # a plain flag: a signal handler must not take a lock the main thread may hold
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    m = Monitor(args)
    try:
        while not stopping:
            time.sleep(0.1)
    finally:
        m.close()


if __name__ == "__main__":
    main()
