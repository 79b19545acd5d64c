"""Hostile recordings: every reading tool (`info`, `audit`, `view --save`, `replay`, `recover`) either works
within bounded memory and time or refuses with a clear error and exit code 2, never a traceback; `audit`
never says "verified" of a damaged or partial file.

The files are built here: a flipped bit in a genuine recording, zstd bombs (a huge zero chunk in a small
file, declared honestly and declared small; many chunks under the per-chunk cap), 65,535 channels,
a non-JSON payload, 100,000-deep JSON, and a duplicate key. Each tool runs as its own process (the memory
peak is the child's VmHWM from `resource.getrusage(RUSAGE_CHILDREN)` of a one-shot wrapper); the timeout
is only a deadline.
"""
from __future__ import annotations

import struct
import subprocess
import sys
import zlib
from pathlib import Path

import pytest
import zstandard
from conftest import free_port
from mcap.writer import CompressionType, Writer

from mcps.app.audit import audit
from mcps.app.up import CaseRunner, CaseSpec
from mcps.core import keys
from mcps.core.messages import BisMeasurement, MessageError, decode, decode_recorded, encode
from recorder.reading import DEFAULT_LIMITS, RecordingError, load, recover

MIB = 1 << 20
RSS_LIMIT_MB = 900  # every tool on every file; unbounded, these files cost 1.4-6 GB
DEADLINE_S = 120

# runs one mcps command and reports its own peak RSS (ru_maxrss of the finished child, in KiB on Linux)
_WRAPPER = """
import resource, subprocess, sys
p = subprocess.run([sys.executable, "-m", "mcps", *sys.argv[1:]], capture_output=True, text=True)
sys.stdout.write(p.stdout); sys.stderr.write(p.stderr)
sys.stderr.write("\\nPEAK_RSS_KIB=%d\\n" % resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
sys.exit(p.returncode)
"""


def run_tool(*args: str) -> tuple[int, str, str, float]:
    """(exit code, stdout, stderr, peak RSS in MB) of `mcps ARGS` in a process of its own."""
    p = subprocess.run([sys.executable, "-c", _WRAPPER, *args], capture_output=True, text=True, timeout=DEADLINE_S)
    peak = [ln for ln in p.stderr.splitlines() if ln.startswith("PEAK_RSS_KIB=")]
    assert peak, p.stderr
    return p.returncode, p.stdout, p.stderr, int(peak[-1].split("=")[1]) / 1024


# -- building hostile files ------------------------------------------------------------------------------


def _bis(i: int, bis: float = 50.0) -> bytes:
    return encode(BisMeasurement(source="monitor1", seq=i, stamp_us=1_000_000_000 + i, t_s=float(i), step=i, bis=bis,
                                 signal_quality_pct=95.0, valid=True))


def _small_recording(path: Path, payloads: list[bytes], n_channels: int = 1) -> Path:
    """A finished MCAP with BisMeasurement channels (mcap's own writer) holding `payloads` round-robin."""
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        sid = w.register_schema("mcps.BisMeasurement/2", "jsonschema", b"{}")
        cids = [w.register_channel(keys.bis("or1", f"monitor{i}"), "json", sid, {"type": "BisMeasurement"})
                for i in range(n_channels)]
        w.add_metadata("session", {"room": "or1", "session_id": "hostile"})
        for i, data in enumerate(payloads):
            w.add_message(cids[i % n_channels], 1_000_000_000 + i, data, 1_000_000_000 + i, i)
        w.finish()
    return path


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _chunk(compressed: bytes, uncompressed_size: int, crc: int = 0, compression: str = "zstd") -> bytes:
    name = compression.encode()
    return _record(0x06, struct.pack("<QQQII", 0, 0, uncompressed_size, crc, len(name)) + name
                   + struct.pack("<Q", len(compressed)) + compressed)


def _zeros_zstd(n_bytes: int, prefix: bytes = b"") -> bytes:
    """zstd of `prefix` and then zero bytes, n in all, compressed piecewise (the zeros never exist whole)."""
    c = zstandard.ZstdCompressor(level=3).compressobj()
    out = [c.compress(prefix)]
    left = n_bytes - len(prefix)
    while left > 0:
        out.append(c.compress(bytes(min(MIB, left))))
        left -= MIB
    return b"".join(out) + c.flush()


def _huge_message_chunk(size: int) -> bytes:
    """A chunk of `size` bytes declared honestly: a schema, a channel and one message of zeros filling it."""
    schema = _record(0x03, struct.pack("<H", 1) + struct.pack("<I", 21) + b"mcps.BisMeasurement/2"
                     + struct.pack("<I", 10) + b"jsonschema" + struct.pack("<I", 0))
    topic = keys.bis("or1", "monitor1").encode()
    channel = _record(0x04, struct.pack("<HH", 1, 1) + struct.pack("<I", len(topic)) + topic
                      + struct.pack("<I", 4) + b"json" + struct.pack("<I", 0))
    body_len = size - len(schema) - len(channel) - 9
    message_head = struct.pack("<BQ", 0x05, body_len) + struct.pack("<HIQQ", 1, 0, 1, 1)
    return _chunk(_zeros_zstd(size, schema + channel + message_head), size)


def _bomb(path: Path, chunks: list[bytes]) -> Path:
    """A file: magic, header, the given chunk records, data end, footer, magic (no summary)."""
    header = _record(0x01, struct.pack("<I", 0) + struct.pack("<I", 4) + b"test")
    footer = _record(0x02, struct.pack("<QQI", 0, 0, 0))
    path.write_bytes(b"\x89MCAP0\r\n" + header + b"".join(chunks) + _record(0x0F, struct.pack("<I", 0))
                     + footer + b"\x89MCAP0\r\n")
    return path


@pytest.fixture(scope="module")
def genuine(tmp_path_factory) -> Path:
    """A genuine lockstep recording (real processes): 3 minutes of case."""
    out = tmp_path_factory.mktemp("genuine")
    r = CaseRunner(CaseSpec(out_dir=out, patient=13, duration_min=3.0, noise_seed=1))
    try:
        r.start()
        r.wait_end(timeout_s=120)
    finally:
        r.stop()
    return Path(r.mcap_path)


def _chunks(data: bytes) -> list[tuple[int, int]]:
    """(offset, length) of every chunk record of a file's data section."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06:
            out.append((pos, length))
        if op == 0x0F:
            break
        pos += 9 + length
    return out


def _flip_in_a_chunk(src: Path, dst: Path) -> int:
    """Flip one bit in the middle of the genuine file's largest chunk's compressed data; its offset."""
    data = bytearray(src.read_bytes())
    pos, best = 8, (0, 0)
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        if op == 0x06 and length > best[1]:
            best = (pos, length)
        if op == 0x0F:
            break
        pos += 9 + length
    start, length = best
    assert length > 1000, "the genuine recording has a chunk"
    at = start + 9 + length // 2
    data[at] ^= 0x10
    dst.write_bytes(bytes(data))
    return start


@pytest.fixture(scope="module")
def hostile(genuine, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("hostile")
    files: dict[str, Path] = {}
    files["bit-flip"] = d / "bit-flip.mcap"
    _flip_in_a_chunk(genuine, files["bit-flip"])
    big = _zeros_zstd(1 << 30)  # 1 GiB of zeros in ~34 KB
    files["bomb-declared"] = _bomb(d / "bomb-declared.mcap", [_chunk(big, 1 << 30)])
    files["bomb-lying"] = _bomb(d / "bomb-lying.mcap", [_chunk(big, 4096)])
    files["bomb-many"] = _bomb(d / "bomb-many.mcap", [_huge_message_chunk(60 * MIB)] * 40)  # 2.4 GB in 80 KB
    files["channels-65k"] = _small_recording(d / "channels-65k.mcap", [_bis(i) for i in range(65_535)], 65_535)
    files["non-json"] = _small_recording(d / "non-json.mcap", [_bis(0), b"\xff\xfe\x00 not json {", _bis(2)])
    deep = b'{"schema":"mcps.BisMeasurement/2","x":' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    files["deep-json"] = _small_recording(d / "deep-json.mcap", [_bis(0), deep, _bis(2)])
    dup = _bis(1, 50.0)[:-1] + b',"bis":99.0}'
    files["duplicate-key"] = _small_recording(d / "duplicate-key.mcap", [_bis(0), dup, _bis(2)])
    return files


# -- the reader itself -----------------------------------------------------------------------------------


def test_a_flipped_bit_is_refused_naming_the_chunk_and_recover_keeps_what_came_before(genuine, tmp_path):
    bad = tmp_path / "flip.mcap"
    at = _flip_in_a_chunk(genuine, bad)
    with pytest.raises(RecordingError, match=f"damaged: .*chunk at offset {at}") as e:
        load(bad)
    assert "mcps recover" in str(e.value)
    part = load(bad, partial_ok=True)
    assert part.damaged and not part.complete and f"offset {at}" in part.problem
    whole = load(genuine)
    assert 0 < len(part.messages) < len(whole.messages)
    n, src = recover(bad, tmp_path / "fixed.mcap")
    fixed = load(tmp_path / "fixed.mcap")
    assert n == len(part.messages) == len(fixed.messages) and fixed.complete and src.damaged
    res = audit(part)
    assert not res.verified and "partial" in res.first_divergence
    res = audit(fixed)  # a finished file, but of part of a session: never verified whole
    assert not res.verified and "recovered from" in res.first_divergence


def test_bombs_and_floods_are_refused_before_they_cost_memory(hostile):
    cases = {"bomb-declared": "declares 1073741824 uncompressed bytes, over the limit",
             "bomb-many": "brings the decompressed size over",
             "channels-65k": f"more than {DEFAULT_LIMITS.max_channels} channels"}
    for name, why in cases.items():
        with pytest.raises(RecordingError, match="refused: ") as e:
            load(hostile[name])
        assert why in str(e.value), (name, str(e.value))
    with pytest.raises(RecordingError, match="decompresses to more bytes than declared|declared 4096"):
        load(hostile["bomb-lying"])


def test_chunk_crc_is_checked(tmp_path):
    records = _record(0x03, struct.pack("<H", 1) + struct.pack("<I", 5) + b"mcps." + struct.pack("<I", 0)
                      + struct.pack("<I", 0))
    good = zstandard.ZstdCompressor().compress(records)
    ok = _bomb(tmp_path / "ok.mcap", [_chunk(good, len(records), zlib.crc32(records))])
    bad = _bomb(tmp_path / "bad.mcap", [_chunk(good, len(records), zlib.crc32(records) ^ 1)])
    with pytest.raises(RecordingError, match="no readable records"):  # a schema, no message: nothing to read
        load(ok)
    with pytest.raises(RecordingError, match="CRC mismatch in the chunk at offset"):
        load(bad)


def test_a_file_cut_anywhere_in_its_last_chunk_is_read_as_partial(genuine, tmp_path):
    data = genuine.read_bytes()
    whole = load(genuine)
    chunks = _chunks(data)
    assert len(chunks) >= 2, "the genuine recording has several chunks (flushed every 0.5 s)"
    start, length = chunks[-1]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: start + 9 + length // 2])
    part = load(cut)
    assert not part.complete and not part.damaged and "runs past the end of the file" in part.problem
    assert 0 < len(part.messages) < len(whole.messages)
    assert not audit(part).verified


def test_duplicate_keys_deep_and_non_json_payloads_are_invalid_to_readers(hostile):
    dup = _bis(1, 50.0)[:-1] + b',"bis":99.0}'
    assert isinstance(decode(dup, BisMeasurement), BisMeasurement)  # the wire decoder reads it last-wins
    with pytest.raises(MessageError, match="duplicate key 'bis'"):
        decode_recorded(dup, BisMeasurement)
    deep_state = b'{"x":' + b"[" * 20_000 + b"]" * 20_000 + b"}"
    with pytest.raises(MessageError):
        decode_recorded(deep_state, BisMeasurement)
    for name in ("duplicate-key", "deep-json", "non-json"):
        rec = load(hostile[name])
        assert [d.msg.seq for d in rec.typed(BisMeasurement)] == [0, 2], name
        assert [m.sequence for m in rec.invalid()] == [1], name


# -- every tool, as a process ----------------------------------------------------------------------------


def _check(tool: list[str], name: str, path: Path, tmp: Path) -> tuple[int, str, str, float]:
    args = [*tool, str(path)]
    if tool == ["view"]:
        args += ["--save", str(tmp / f"{name}.rrd")]
    if tool == ["recover"]:
        args += ["-o", str(tmp / f"{name}-recovered.mcap")]
    if tool == ["replay"]:
        args += ["--speed", "1000", "--listen", f"tcp/127.0.0.1:{free_port()}", "--cfg",
                 "scouting/multicast/enabled:false"]
    code, out, err, peak = run_tool(*args)
    assert "Traceback" not in err, (tool, name, err[-2000:])
    assert peak < RSS_LIMIT_MB, (tool, name, f"{peak:.0f} MB")
    return code, out, err, peak


REFUSED = ("bit-flip", "bomb-declared", "bomb-lying", "bomb-many", "channels-65k")
TOOLS = (["info"], ["audit"], ["view"], ["replay"], ["recover"])


@pytest.mark.parametrize("tool", TOOLS, ids=lambda t: t[0])
def test_every_tool_refuses_or_works_within_bounds_on_every_hostile_file(tool, hostile, tmp_path):
    peaks = {}
    for name, path in hostile.items():
        code, out, err, peaks[name] = _check(tool, name, path, tmp_path)
        if name in REFUSED and not (tool == ["recover"] and name == "bit-flip"):
            assert code == 2 and "error:" in err, (tool, name, code, err[-800:])
            assert "refused" in err or "damaged" in err, (tool, name, err[-800:])
        elif tool == ["audit"]:
            assert code in (1, 2) and "verified:" not in out, (name, out, err[-800:])  # never "verified"
        else:
            assert code == 0, (tool, name, code, err[-800:])
        if tool == ["recover"] and name == "bit-flip":
            assert code == 0 and "partial source: damaged" in out, out
    print(tool[0], {k: f"{v:.0f} MB" for k, v in peaks.items()})


def test_audit_of_the_genuine_file_says_how_much_it_verified(genuine):
    code, out, err, _ = run_tool("audit", str(genuine))
    assert code == 0, out + err
    line = out.strip().splitlines()[-1]
    n = load(genuine)
    states = sum(1 for m in n.of_type("ControllerState"))
    assert line.startswith(f"verified: {states} of {states} recorded controller states"), line
    assert "case time 0.0-" in line or "case time 1.0-" in line, line
