"""A controller of another maker: Zenoh and the Python standard library only, written from the protocol
(PROTOCOL.md, schemas/*.json), importing nothing of the project.

It finds the room's devices by their liveliness tokens and DeviceInfo, binds the room's only patient, the
monitor announcing that patient and the first compatible pump (wall clock, the same sample time, propofol
with a rate limit, schema versions it speaks), then closes the loop with a proportional law: on every
valid BIS sample of its monitor newer than the last one, rate = gain * (BIS - target) mL/h within
0 and the pump's maximum, as a PumpCommand in its own name (its liveliness token is declared before its
first command), and a ControllerState with the sample's t_s and step and the BIS it acted on. It counts the pump's answers naming it; on SIGINT/SIGTERM it stops the pump and releases
its lease.

    python foreign_controller.py --room or1 --id vendor-ctl --connect tcp/127.0.0.1:7447
"""
from __future__ import annotations

import argparse
import json
import logging
import signal
import threading
import time

import zenoh

log = logging.getLogger("vendor-ctl")
SPEAKS = {"BisMeasurement": 2, "PumpCommand": 2, "PumpAnswer": 2, "PumpStatus": 3, "DeviceInfo": 2,
          "ControllerState": 4}


def session(connect: list[str], listen: list[str]) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    if listen:  # of two listening peers only the greater id dials the other (PROTOCOL.md, "Joining")
        conf.insert_json5("scouting/gossip/autoconnect_strategy", '{peer: {to_router: "always", to_peer: "greater-zid"}}')
    return zenoh.open(conf)


def compatible(info: dict, kind: str, dt_s: float) -> str:
    """'' when a device's information fits this loop, else why not."""
    versions = info.get("schema_versions")
    if info.get("kind") != kind:
        return f"kind {info.get('kind')!r} on a {kind} key"
    if not isinstance(versions, dict) or not versions:
        return "no schema versions"
    other = [f"{n} v{v}" for n, v in versions.items() if n in SPEAKS and SPEAKS[n] != v]
    if other:
        return "speaks " + ", ".join(other)
    if info.get("clock") != "wall":
        return f"clock {info.get('clock')}"
    if kind in ("monitor", "pump") and info.get("dt_s") != dt_s:
        return f"sample time {info.get('dt_s')} s"
    if kind == "pump" and (info.get("drug") != "propofol" or not info.get("max_rate_ml_per_h", 0) > 0
                           or not info.get("concentration_mg_per_ml", 0) > 0):
        return "not a propofol pump with a rate limit"
    return ""


class Controller:
    def __init__(self, args: argparse.Namespace) -> None:
        self.room, self.id, self.dt_s = args.room, args.id, args.dt
        self.target, self.gain = args.target_bis, args.gain_ml_per_h_per_bis
        self.lock = threading.Lock()
        self.seq = 0
        self.last_t_s = -1.0
        self.accepted = self.refused = 0
        self.bound: dict[str, dict] = {}  # kind -> DeviceInfo
        self.s = session(args.connect, args.listen)
        self.subs = [
            self.s.declare_queryable(f"mcps/{self.room}/controller/{self.id}/info", self.on_info),
            self.s.declare_subscriber(f"mcps/{self.room}/monitor/*/bis", self.on_bis),
            self.s.declare_subscriber(f"mcps/{self.room}/pump/*/answer", self.on_answer),
        ]
        self.pub: zenoh.Publisher | None = None
        self.state_pub = self.s.declare_publisher(f"mcps/{self.room}/controller/{self.id}/state",
                                                  congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        self.state_seq = 0
        # after its subscriptions and queryable, before its first command
        self.token = self.s.liveliness().declare_token(f"mcps/{self.room}/controller/{self.id}/alive")

    def info(self, kind: str, dev: str) -> dict | None:
        for r in self.s.get(f"mcps/{self.room}/{kind}/{dev}/info", timeout=2.0):
            if r.ok is not None:
                try:
                    d = json.loads(r.ok.payload.to_bytes())
                except ValueError:
                    continue
                if isinstance(d, dict) and d.get("schema") == "mcps.DeviceInfo/2" and d.get("source") == dev:
                    return d
        return None

    def ids(self, kind: str) -> list[str]:
        out = []
        for r in self.s.liveliness().get(f"mcps/{self.room}/{kind}/*/alive", timeout=1.0):
            if r.ok is not None:
                parts = str(r.ok.key_expr).split("/")
                if len(parts) == 5:
                    out.append(parts[3])
        return sorted(out)

    def discover(self) -> bool:
        """Bind patient, monitor and pump once each is there; True when all three are bound."""
        for kind in ("patient", "monitor", "pump"):
            if kind in self.bound:
                continue
            fits = []
            for dev in self.ids(kind):
                info = self.info(kind, dev)
                why = "no DeviceInfo" if info is None else compatible(info, kind, self.dt_s)
                if why:
                    log.warning("%s %s refused: %s", kind, dev, why)
                    continue
                assert info is not None
                if kind == "monitor" and info.get("detail", {}).get("patient") != self.bound["patient"]["source"]:
                    continue
                fits.append(info)
            if kind == "patient" and len(fits) != 1:
                return False
            if fits:
                with self.lock:
                    self.bound[kind] = fits[0]
                log.warning("bound %s %s", kind, fits[0]["source"])
            else:
                return False
        with self.lock:
            if self.pub is None:
                self.pub = self.s.declare_publisher(f"mcps/{self.room}/pump/{self.bound['pump']['source']}/command",
                                                   congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        return True

    def on_info(self, query: zenoh.Query) -> None:
        info = {"schema": "mcps.DeviceInfo/2", "source": self.id, "seq": 0, "stamp_us": time.time_ns() // 1000,
                "kind": "controller", "room": self.room, "software_version": "vendor-ctl 0.1", "clock": "wall",
                "dt_s": self.dt_s, "schema_versions": SPEAKS,
                "detail": {"algorithm": "vendor-proportional"}}
        query.reply(f"mcps/{self.room}/controller/{self.id}/info", json.dumps(info))

    def command(self, action: str, rate_ml_per_h: float = 0.0, t_s: float = 0.0) -> None:
        """Under the lock."""
        if self.pub is None:
            return
        cmd = {"schema": "mcps.PumpCommand/2", "source": self.id, "seq": self.seq, "stamp_us": time.time_ns() // 1000,
               "controller_id": self.id, "t_s": t_s, "step": -1, "action": action, "rate_ml_per_h": rate_ml_per_h,
               "ttl_s": 5.0}
        self.seq += 1
        self.pub.put(json.dumps(cmd))

    def on_bis(self, sample: zenoh.Sample) -> None:
        parts = str(sample.key_expr).split("/")
        with self.lock:
            monitor = self.bound.get("monitor")
            pump = self.bound.get("pump")
            if monitor is None or pump is None or len(parts) != 5 or parts[3] != monitor["source"]:
                return
            try:
                b = json.loads(sample.payload.to_bytes())
            except ValueError:
                return
            if not (isinstance(b, dict) and b.get("schema") == "mcps.BisMeasurement/2"
                    and b.get("source") == monitor["source"] and b.get("valid") is True
                    and isinstance(b.get("bis"), (int, float)) and isinstance(b.get("t_s"), (int, float))):
                return
            if b["t_s"] <= self.last_t_s:
                return  # not newer than the sample already acted on
            self.last_t_s = float(b["t_s"])
            rate = min(float(pump["max_rate_ml_per_h"]), max(0.0, self.gain * (float(b["bis"]) - self.target)))
            self.command("rate", rate, float(b["t_s"]))
            state = {"schema": "mcps.ControllerState/4", "source": self.id, "seq": self.state_seq,
                     "stamp_us": time.time_ns() // 1000, "t_s": float(b["t_s"]), "step": b.get("step", -1),
                     "algorithm": "vendor-proportional", "mode": "closed-loop", "target_bis": self.target,
                     "requested_rate_mg_per_s": rate * float(pump["concentration_mg_per_ml"]) / 3600.0,
                     "input_bis": float(b["bis"]), "input_bis_valid": True, "input_bis_seq": b.get("seq", -1)}
            self.state_seq += 1
            self.state_pub.put(json.dumps(state))

    def on_answer(self, sample: zenoh.Sample) -> None:
        try:
            a = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        if not isinstance(a, dict) or a.get("command_source") != self.id:
            return
        with self.lock:
            if a.get("accepted") is True:
                self.accepted += 1
            else:
                self.refused += 1
                log.warning("command %s refused: %s", a.get("command_seq"), a.get("reason"))

    def close(self) -> None:
        with self.lock:
            self.command("stop")
            self.command("release")
        time.sleep(0.2)  # let them go out before the session closes
        self.token.undeclare()
        self.s.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--room", default="or1")
    p.add_argument("--id", default="vendor-ctl")
    p.add_argument("--dt", type=float, default=1.0, help="its sample period, case seconds")
    p.add_argument("--target-bis", type=float, default=50.0)
    p.add_argument("--gain-ml-per-h-per-bis", type=float, default=40.0)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--listen", action="append", default=[])
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    stopping: list[int] = []  # a plain flag: a signal handler must not take a lock the main thread may hold
    signal.signal(signal.SIGINT, lambda *_: stopping.append(1))
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(1))
    c = Controller(args)
    try:
        while not stopping and not c.discover():
            time.sleep(0.2)
        while not stopping:
            time.sleep(0.1)
    finally:
        c.close()
        log.warning("answers: %d accepted, %d refused", c.accepted, c.refused)


if __name__ == "__main__":
    main()
