"""Benchmark: the recorder's zero-loss throughput and memory, beside the raw mcap Writer, in one run.

    .venv/bin/python bench/bench_recorder.py [--pubs 2] [--count 300000] [--repeat 3]
                                             [--mem-count 1000000] [--compression zstd] [--express]

(a) Throughput. A fresh recorder process (`python -m mcps record --room bench`) listens on a free
loopback port; N publisher processes (this file with `--role pub`) connect to it, wait until the
recorder's liveliness token is visible and their publisher matches it, then on "go" send
BisMeasurements (mcps.core.messages.encode, seq from 0) on `mcps/bench/monitor/benchI/bis` as fast
as they can, RELIABLE + CongestionControl.BLOCK (nothing dropped silently). The bench then waits
until the recorder is idle again (its CPU time stops growing: the writer thread has drained its
queue), stops it with SIGINT and reads the file back: messages per key, sequence completeness and
RecorderEvent "gap" count. Two rates are printed:
  - recorded/s: messages / (drained time - first message's log_time): what the recorder sustains
    end to end including its write backlog (the honest figure);
  - received/s: messages / (last - first log_time): the rate its Zenoh callback took them in.
Beside them, the raw mcap Writer's rate on the same payloads (same compression and chunk size)
in this process. Targets: >= 50,000 msg/s recorded with zero gaps and >= half the raw rate.

(b) Memory. One more recorder: a warm-up of 100,000 messages, then --mem-count messages; VmRSS
of the recorder process (from /proc/PID/status) after the warm-up and at the end (both after the
queue drained). Target: growth < 20 MB.

Not a test: it prints the figures side by side (medians over --repeat) and one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mcps.core.messages import now_us

REPO = Path(__file__).resolve().parents[1]
ROOM = "bench"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_key(i: int) -> str:
    return f"mcps/{ROOM}/monitor/bench{i}/bis"


def payload(i: int, seq: int) -> bytes:
    from mcps.core.messages import BisMeasurement, encode
    return encode(BisMeasurement(source=f"bench{i}", seq=seq, stamp_us=now_us(), t_s=seq * 0.01, step=seq,
                                 bis=50.0 + (seq % 37) * 0.5, signal_quality_pct=98.0, valid=True))


# -- publisher process -----------------------------------------------------------------------------
def run_publisher(port: int, idx: int, express: bool) -> None:
    import zenoh

    from mcps.core import keys
    from mcps.core.messages import BisMeasurement, encode
    from mcps.core.net import ZenohOptions, open_session

    session = open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",)))
    try:
        key = bench_key(idx)
        pub = session.declare_publisher(key, reliability=zenoh.Reliability.RELIABLE,
                                        congestion_control=zenoh.CongestionControl.BLOCK, express=express)
        deadline = time.monotonic() + 60
        alive = keys.alive(ROOM, "recorder", "*")
        while not (any(r.ok is not None for r in session.liveliness().get(alive, timeout=1.0))
                   and pub.matching_status.matching):
            if time.monotonic() > deadline:
                raise SystemExit("publisher: no recorder visible")
            time.sleep(0.02)
        print("ready", flush=True)
        seq = 0
        src = f"bench{idx}"
        enc = encode
        put = pub.put
        for line in sys.stdin:
            cmd = line.split()
            if not cmd or cmd[0] == "quit":
                break
            n = int(cmd[1])
            t0 = time.perf_counter()
            for s in range(seq, seq + n):
                put(enc(BisMeasurement(source=src, seq=s, stamp_us=now_us(), t_s=s * 0.01, step=s,
                                       bis=50.0 + (s % 37) * 0.5, signal_quality_pct=98.0, valid=True)))
            seq += n
            print(f"done {time.perf_counter() - t0:.6f}", flush=True)
    finally:
        session.close()


def run_alt_recorder(alt: str, port: int, out: str, compression: str) -> None:
    import importlib.util

    from mcps.core.net import ZenohOptions
    spec = importlib.util.spec_from_file_location("writer_alt", alt)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["writer_alt"] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    mod.main(mod.RecorderConfig(Path(out), room=ROOM, compression=compression,
                                net=ZenohOptions(listen=(f"tcp/127.0.0.1:{port}",))))


# -- helpers ---------------------------------------------------------------------------------------
def cpu_ticks(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        parts = f.read().rsplit(")", 1)[1].split()
    return int(parts[11]) + int(parts[12])  # utime + stime


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return -1


def wait_idle(pid: int, quiet_s: float = 0.4, poll_s: float = 0.01, timeout_s: float = 600) -> int:
    """Wait until the process's CPU time stops growing for quiet_s; returns time.time_ns() of the last growth.

    A 2-core machine's background zenoh threads tick a little; a growth of <= 1 tick per poll counts as idle."""
    last = cpu_ticks(pid)
    last_busy = time.time_ns()
    deadline = time.monotonic() + timeout_s
    quiet_since = time.monotonic()
    while time.monotonic() - quiet_since < quiet_s:
        if time.monotonic() > deadline:
            raise RuntimeError("recorder never went idle")
        time.sleep(poll_s)
        now = cpu_ticks(pid)
        if now - last > 1:
            last_busy = time.time_ns()
            quiet_since = time.monotonic()
        last = now
    return last_busy


class Case:
    """One recorder process and N publisher processes."""

    def __init__(self, tmp: Path, pubs: int, compression: str, express: bool, tag: str, alt: str | None = None) -> None:
        self.port = free_port()
        self.out = tmp / f"{tag}.mcap"
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        log = open(tmp / f"{tag}-recorder.log", "wb")
        if alt:  # another version of recorder/writer.py, for A/B comparisons while optimising it
            cmd = [sys.executable, __file__, "--role", "rec-alt", "--alt", alt, "--port", str(self.port), "--out", str(self.out),
                   "--compression", compression]
        else:
            cmd = [sys.executable, "-m", "mcps", "record", "--room", ROOM, "--out", str(self.out), "--compression", compression,
                   "--listen", f"tcp/127.0.0.1:{self.port}"]
        self.rec = subprocess.Popen(
            cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, start_new_session=True, env=env)
        self.pubs = []
        for i in range(pubs):
            args = [sys.executable, __file__, "--role", "pub", "--port", str(self.port), "--idx", str(i)]
            if express:
                args.append("--express")
            p = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=open(tmp / f"{tag}-pub{i}.log", "wb"),
                                 start_new_session=True, env=env, text=True, cwd=REPO)
            self.pubs.append(p)
        for p in self.pubs:
            line = p.stdout.readline()
            if line.strip() != "ready":
                self.stop()
                raise RuntimeError(f"publisher did not come up: {line!r}; see {tmp}")
        time.sleep(0.3)
        wait_idle(self.rec.pid, quiet_s=0.3)

    def send(self, per_pub: int) -> tuple[int, list[float]]:
        """All publishers send per_pub messages; returns (go time ns, each publisher's send seconds)."""
        t_go = time.time_ns()
        for p in self.pubs:
            p.stdin.write(f"go {per_pub}\n")
            p.stdin.flush()
        secs = []
        for p in self.pubs:
            line = p.stdout.readline().split()
            if not line or line[0] != "done":
                raise RuntimeError(f"publisher failed: {line}")
            secs.append(float(line[1]))
        return t_go, secs

    def stop(self) -> int:
        for p in self.pubs:
            try:
                p.stdin.write("quit\n")
                p.stdin.flush()
            except (BrokenPipeError, ValueError):
                pass
        for p in self.pubs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        if self.rec.poll() is None:
            os.killpg(self.rec.pid, signal.SIGINT)
            try:
                self.rec.wait(30)
            except subprocess.TimeoutExpired:
                os.killpg(self.rec.pid, signal.SIGKILL)
                self.rec.wait()
        return self.rec.returncode


def read_back(path: Path, pubs: int) -> dict:
    from mcap.reader import make_reader
    want = {bench_key(i) for i in range(pubs)}
    seqs: dict[str, list[int]] = {k: [] for k in want}
    log_min, log_max, gaps, invalid = None, None, 0, 0
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages():
            t = channel.topic
            if t in want and channel.message_encoding == "json":
                seqs[t].append(msg.sequence)
                lt = msg.log_time
                log_min = lt if log_min is None or lt < log_min else log_min
                log_max = lt if log_max is None or lt > log_max else log_max
            elif t.endswith("/recorder/recorder1/event"):
                ev = json.loads(msg.data)
                gaps += ev["kind"] == "gap"
                invalid += ev["kind"] == "invalid-message"
            elif channel.message_encoding != "json":
                invalid += 1
    complete = all(sorted(s) == list(range(len(s))) for s in seqs.values())
    return dict(count=sum(len(s) for s in seqs.values()), gaps=gaps, invalid=invalid, complete=complete,
                log_min=log_min, log_max=log_max)


# -- raw writer ------------------------------------------------------------------------------------
def raw_writer_rate(payloads: list[bytes], compression: str, tmp: Path) -> float:
    from mcap.writer import CompressionType, Writer
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[compression]
    with open(tmp / "raw.mcap", "wb") as f:
        w = Writer(f, chunk_size=1 << 20, compression=comp)
        w.start()
        sid = w.register_schema(name="mcps.BisMeasurement/2", encoding="jsonschema", data=b"{}")
        cids = [w.register_channel(topic=bench_key(i), message_encoding="json", schema_id=sid) for i in range(2)]
        t0 = time.perf_counter()
        now = time.time_ns()
        add = w.add_message
        for n, d in enumerate(payloads):
            add(channel_id=cids[n & 1], log_time=now + n, data=d, publish_time=now + n, sequence=n >> 1)
        w.finish()
        return len(payloads) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--role", default="bench", choices=("bench", "pub", "rec-alt"))
    ap.add_argument("--alt", default=None, help="also run each throughput run with this other writer.py (A/B)")
    ap.add_argument("--out", default="")
    ap.add_argument("--port", type=int, default=0)
    ap.add_argument("--idx", type=int, default=0)
    ap.add_argument("--pubs", type=int, default=2, help="publisher processes")
    ap.add_argument("--count", type=int, default=300_000, help="messages per throughput run, all publishers together")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--mem-count", type=int, default=1_000_000, help="messages of the memory run (0: skip)")
    ap.add_argument("--compression", default="zstd", choices=("zstd", "lz4", "none"))
    ap.add_argument("--express", action="store_true", help="publishers send express (no batching)")
    a = ap.parse_args()
    if a.role == "pub":
        run_publisher(a.port, a.idx, a.express)
        return
    if a.role == "rec-alt":
        run_alt_recorder(a.alt, a.port, a.out, a.compression)
        return

    per_pub = a.count // a.pubs
    n_total = per_pub * a.pubs
    tmp = Path(tempfile.mkdtemp(prefix="bench-recorder-"))
    payloads = [payload(i % 2, i // 2) for i in range(n_total)]
    print(f"recorder throughput: {a.pubs} publisher processes x {per_pub} BisMeasurements "
          f"({len(payloads[0])} B), compression {a.compression}, {a.repeat} runs; files in {tmp}")
    raw, rec_rates, rx_rates, tx_rates, all_gaps, all_ok = [], [], [], [], [], True
    alt_rates = []

    def one_run(r: int, alt: str | None) -> tuple[float, float, float, bool, int]:
        case = Case(tmp, a.pubs, a.compression, a.express, f"run{r}{'-alt' if alt else ''}", alt)
        try:
            cpu0 = cpu_ticks(case.rec.pid)
            t_go, secs = case.send(per_pub)
            t_drained = wait_idle(case.rec.pid)
            cpu = (cpu_ticks(case.rec.pid) - cpu0) / os.sysconf("SC_CLK_TCK") / ((t_drained - t_go) / 1e9)
        finally:
            rc = case.stop()
        got = read_back(case.out, a.pubs)
        ok = got["count"] == n_total and got["gaps"] == 0 and got["complete"] and rc == 0
        rec_rate = got["count"] / ((t_drained - got["log_min"]) / 1e9)
        rx_rate = got["count"] / ((got["log_max"] - got["log_min"]) / 1e9)
        tx_rate = n_total / max(secs)
        print(f"  run {r + 1}{' (alt writer)' if alt else ''}: recorded {got['count']}/{n_total} gaps {got['gaps']} "
              f"seq complete {got['complete']} exit {rc} | recorded {rec_rate:,.0f}/s received {rx_rate:,.0f}/s "
              f"sent {tx_rate:,.0f}/s | recorder CPU {cpu * 100:.0f} % | raw writer {raw[-1]:,.0f}/s")
        os.unlink(case.out)
        return rec_rate, rx_rate, tx_rate, ok, got["gaps"]

    for r in range(a.repeat):
        raw.append(raw_writer_rate(payloads, a.compression, tmp))
        rec_rate, rx_rate, tx_rate, ok, gaps = one_run(r, None)
        all_ok &= ok
        all_gaps.append(gaps)
        rec_rates.append(rec_rate)
        rx_rates.append(rx_rate)
        tx_rates.append(tx_rate)
        if a.alt:
            alt_rates.append(one_run(r, a.alt)[0])
    med = statistics.median
    res = dict(recorded_per_s=med(rec_rates), received_per_s=med(rx_rates), sent_per_s=med(tx_rates),
               raw_writer_per_s=med(raw), ratio_recorded_to_raw=med(rec_rates) / med(raw), gaps=sum(all_gaps),
               zero_loss=all_ok)
    print(f"\n{'':24}{'median msg/s':>14}")
    print(f"{'recorder (recorded)':24}{res['recorded_per_s']:>14,.0f}   zero loss: {all_ok}, gaps {sum(all_gaps)}")
    print(f"{'recorder (received)':24}{res['received_per_s']:>14,.0f}")
    print(f"{'publishers (sent)':24}{res['sent_per_s']:>14,.0f}")
    print(f"{'raw mcap Writer':24}{res['raw_writer_per_s']:>14,.0f}")
    if alt_rates:
        res["alt_recorded_per_s"] = statistics.median(alt_rates)
        print(f"{'alt writer (recorded)':24}{res['alt_recorded_per_s']:>14,.0f}   ({a.alt}); this / alt = "
              f"{res['recorded_per_s'] / res['alt_recorded_per_s']:.2f}")
    print(f"recorded / raw = {res['ratio_recorded_to_raw']:.2f} (target >= 0.5); "
          f"recorded >= 50,000/s: {res['recorded_per_s'] >= 50_000}")

    if a.mem_count:
        warm = 100_000 // a.pubs
        per = a.mem_count // a.pubs
        case = Case(tmp, a.pubs, a.compression, a.express, "mem")
        try:
            rss0 = rss_kb(case.rec.pid)
            case.send(warm)
            wait_idle(case.rec.pid)
            rss_warm = rss_kb(case.rec.pid)
            t_go, _ = case.send(per)
            t_drained = wait_idle(case.rec.pid)
            rss_end = rss_kb(case.rec.pid)
        finally:
            rc = case.stop()
        got = read_back(case.out, a.pubs)
        res.update(rss_start_kb=rss0, rss_warm_kb=rss_warm, rss_end_kb=rss_end, rss_growth_mb=(rss_end - rss_warm) / 1024,
                   mem_messages=got["count"], mem_gaps=got["gaps"], mem_complete=got["complete"],
                   mem_recorded_per_s=per * a.pubs / ((t_drained - t_go) / 1e9))
        print(f"\nrecorder memory over {per * a.pubs:,} messages (+{warm * a.pubs:,} warm-up): VmRSS at start "
              f"{rss0 / 1024:.1f} MB, after warm-up {rss_warm / 1024:.1f} MB, at the end {rss_end / 1024:.1f} MB: "
              f"growth {res['rss_growth_mb']:+.1f} MB (target < 20 MB); recorded {got['count']:,} gaps {got['gaps']} "
              f"complete {got['complete']} exit {rc}; {res['mem_recorded_per_s']:,.0f} msg/s go-to-drained")
        os.unlink(case.out)
    print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v) for k, v in res.items()}))


if __name__ == "__main__":
    main()
