"""MCAP -> Rerun conversion speed on a 2-hour case, side by side with mcap's own reader.

    python bench/bench_convert.py               # records a 120-min lockstep case first (~15-25 s)
    python bench/bench_convert.py --file X.mcap

Times (best of --repeat) (a) `mcap.reader.make_reader(f).iter_messages()` touching every message,
and (b) `recorder.view.convert(path, out.rrd)` (read + decode + send_columns + write). Targets:
convert < 2 s and within 3x of mcap's read. Module imports (rerun takes ~1-2 s) are outside both.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from mcap.reader import make_reader

from recorder.view import convert

TARGET_S = 2.0
TARGET_RATIO = 3.0


def record_case(out: Path, minutes: float) -> Path:
    t = time.perf_counter()
    subprocess.run([sys.executable, "-m", "mcps", "up", "--duration-min", str(minutes), "--out", str(out)],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    (path,) = out.glob("*/session.mcap")
    print(f"recorded a {minutes:g}-min case in {time.perf_counter() - t:.1f} s: {path}")
    return path


def mcap_read(path: Path) -> int:
    n = 0
    with open(path, "rb") as f:
        for _schema, _channel, message in make_reader(f).iter_messages():
            n += len(message.data) > 0
    return n


def best(fn, repeat: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--file", type=Path, help="an existing session.mcap (default: record a new case)")
    ap.add_argument("--duration-min", type=float, default=120.0)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-convert-") as tmp:
        path = args.file or record_case(Path(tmp), args.duration_min)
        rrd = Path(tmp) / "out.rrd"
        t_read, n = best(lambda: mcap_read(path), args.repeat)
        t_conv, rows = best(lambda: convert(path, rrd), args.repeat)
        mb = path.stat().st_size / 1e6
        print(f"file: {mb:.1f} MB, {n} messages -> {sum(rows.values())} rows in {len(rows)} entities "
              f"({rrd.stat().st_size / 1e6:.1f} MB .rrd)")
        print(f"(a) mcap iter_messages : {t_read:6.3f} s")
        print(f"(b) convert to .rrd    : {t_conv:6.3f} s")
        ratio = t_conv / t_read
        print(f"ratio convert/read     : {ratio:6.2f}x")
        ok = t_conv < TARGET_S and ratio <= TARGET_RATIO
        print(f"target (< {TARGET_S:g} s and <= {TARGET_RATIO:g}x): {'met' if ok else 'NOT met'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
