"""Reading recordings: bounded, checked, and clear about what a file does not hold.

`load` walks the file's records itself (the mcap library's readers decompress whole chunks unchecked
and stop silently at damage): every record's length is checked against the file, every chunk's
declared and actual uncompressed size against `ReadLimits`, decompression has a bounded output, and
chunk, attachment and summary CRCs are checked. A file whose writer was killed (no footer) is read up
to its last complete record and marked partial; a damaged file (CRC mismatch, undecodable chunk,
malformed record) is refused with a `RecordingError` naming what and where, unless the caller asks
for what came before the damage (`partial_ok`, as `recover` does); a file beyond the limits (a
decompression bomb, a flood of channels or messages) is always refused.

Times: `Rec.log_time` and `publish_time` are as the recorder wrote them, in the file's time base
(`Recording.time_base`, the `session` metadata's `time_base`): "case" (a lockstep session: both are the
message's case time in ns from 0) or "wall" (receive time and sender's stamp, ns since the Unix epoch; also
every file written before the time base was recorded). Messages are in log-time order, and in recorded
order among equal times (many messages share one case-time step).

`Recording.typed(MsgType)` is the one way the project reads recorded messages: every payload goes
through `McpsDecoderFactory` (mcap's decoder-factory pattern), i.e. the validating decoder the devices
use on the wire plus the reader's check for duplicate JSON keys (`decode_recorded`).
"""
from __future__ import annotations

import json
import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO, Generic, TypeVar, cast

from mcap.data_stream import ReadDataStream
from mcap.decoder import DecoderFactory as _McapDecoderFactory
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Footer, Metadata, Schema

from mcps.core.errors import McpsError
from mcps.core.messages import (
    MAX_RECORDING_CHANNELS,
    MESSAGE_TYPES,
    MessageError,
    decode_recorded,
    json_schema,
    schema_name,
)
from mcps.core.messages import Message as McpsMessage

MAGIC = b"\x89MCAP0\r\n"
RECOVERED = "recovered"  # metadata of a file `recover` wrote from a partial one: {"source", "problem"}
CLOCK_CONFLICT = "clock-conflict"  # metadata `clock-conflict/<key>` of a device that named another clock than
#                                    the recorder's: {"key", "device_clock", "recorder_clock", "detail"}
MIB = 1 << 20


class RecordingError(McpsError, ValueError):
    """A file that is not a readable MCAP recording, or one this reader refuses (damaged, beyond its limits)."""

    def __init__(self, path: Path, why: str) -> None:
        self.path, self.why = path, why
        super().__init__(f"{path}: {why}")


@dataclass(frozen=True)
class ReadLimits:
    """What a reader takes from one file: decompressed bytes and messages bounded in proportion to the
    file's size (a genuine zstd recording expands about 5x), below absolute maxima."""

    max_chunk_bytes: int = 64 * MIB          # a chunk's declared and actual uncompressed size
    expansion_per_file_byte: int = 64        # decompressed bytes per byte of file, on top of the floor
    floor_total_bytes: int = 128 * MIB
    max_total_bytes: int = 8 << 30
    messages_per_file_byte: float = 0.125    # at least 8 bytes of file per message (genuine: about 35)
    floor_messages: int = 200_000
    max_messages: int = 50_000_000
    max_channels: int = MAX_RECORDING_CHANNELS  # what the recorder writes at most (catch-all channels included)
    max_schemas: int = 1024
    max_metadata_records: int = 65_536
    max_attachment_bytes: int = 64 * MIB

    def total_bytes(self, file_bytes: int) -> int:
        return min(self.max_total_bytes, self.floor_total_bytes + self.expansion_per_file_byte * file_bytes)

    def messages(self, file_bytes: int) -> int:
        return min(self.max_messages, self.floor_messages + int(self.messages_per_file_byte * file_bytes))


DEFAULT_LIMITS = ReadLimits()


@dataclass(frozen=True)
class Rec:
    topic: str
    encoding: str
    schema_name: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    channel_metadata: dict  # shared by every message of its channel: read it, never change it


M = TypeVar("M", bound=McpsMessage)

_BY_SCHEMA: dict[str, type[McpsMessage]] = {schema_name(t): t for t in MESSAGE_TYPES}


class McpsDecoderFactory(_McapDecoderFactory):
    """mcap's decoder-factory pattern for this project's channels: JSON payloads whose schema is one of
    our message types decode to the typed, validated message (`mcps.core.messages.decode`)."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], McpsMessage] | None:
        if message_encoding != "json" or schema is None or schema.name not in _BY_SCHEMA:
            return None
        t = _BY_SCHEMA[schema.name]
        return lambda data: decode_recorded(data, t, schema.name)


_FACTORY = McpsDecoderFactory()


def _schema(name: str) -> Schema:
    """A schema record naming one of our message types (the decoder needs only its name)."""
    return Schema(id=0, name=name, encoding="jsonschema", data=b"")


@dataclass(frozen=True)
class Decoded(Generic[M]):
    """A recorded message and its typed, validated decoding."""

    rec: Rec
    msg: M


@dataclass
class Recording:
    path: Path
    messages: list[Rec]
    metadata: list[tuple[str, dict]]
    attachments: list[tuple[str, str, bytes]]
    complete: bool  # False: the file ends before its footer (writer killed), or damage ended the read
    problem: str = ""  # why it is not complete: where the file ends or what is damaged, at which offset
    damaged: bool = False  # the read ended at damage (CRC mismatch, undecodable chunk, malformed record)
    schemas: dict[str, bytes] = field(default_factory=dict)  # schema name -> its recorded schema data

    def of_type(self, type_name: str) -> list[Rec]:
        """The raw records of one message type (by the channel's `type`), valid or not; `typed` decodes."""
        return [m for m in self.messages if m.channel_metadata.get("type") == type_name and m.encoding == "json"]

    def typed(self, msg_type: type[M]) -> list[Decoded[M]]:
        """Every recorded message of `msg_type` in receive order, decoded and validated by the one decoder
        of the project (`McpsDecoderFactory`); a payload that does not validate is skipped (`invalid`
        lists it)."""
        name = schema_name(msg_type)
        dec = _FACTORY.decoder_for("json", _schema(name))
        assert dec is not None, name  # every message type has a decoder
        out: list[Decoded[M]] = []
        for m in self.messages:
            if m.schema_name == name and m.encoding == "json":
                try:
                    out.append(Decoded(m, cast(M, dec(m.data))))
                except MessageError:
                    pass
        return out

    def invalid(self) -> list[Rec]:
        """Recorded payloads that do not decode as the message type their channel's schema names."""
        bad = []
        decoders = {n: _FACTORY.decoder_for("json", _schema(n)) for n in _BY_SCHEMA}
        for m in self.messages:
            dec = decoders.get(m.schema_name) if m.encoding == "json" else None
            if dec is None:
                continue
            try:
                dec(m.data)
            except MessageError:
                bad.append(m)
        return bad

    @property
    def time_base(self) -> str:
        """"case" (log and publish times are case time, ns from 0: a lockstep session) or "wall"."""
        return "case" if self.meta("session").get("time_base") == "case" else "wall"

    def meta(self, name: str) -> dict:
        for n, d in self.metadata:
            if n == name:
                return d
        return {}


def check_magic(path: Path) -> None:
    if not path.is_file():
        raise RecordingError(path, "no such file" if not path.exists() else "not a regular file")
    with open(path, "rb") as f:
        head = f.read(8)
    if head != MAGIC:
        raise RecordingError(path, "not an MCAP file (bad magic bytes)")


class _Damage(McpsError):
    """The read ends here: the file is damaged at this point (CRC, compression, a malformed record)."""


class _Truncated(McpsError):
    """The read ends here: the file ends before its footer."""


class _Refused(McpsError):
    """The file is beyond the reader's limits: refused whole."""


_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_RECORD_HEAD = struct.Struct("<BQ")     # opcode, length
_CHUNK_HEAD = struct.Struct("<QQQII")   # start, end, uncompressed size, uncompressed crc, compression length
_KNOWN = {int(o) for o in Opcode}


def _parse(opcode: int, body: bytes, reader: Callable[[ReadDataStream], object], where: str) -> object:
    """One record's fields from exactly its body (never reading past it)."""
    stream = ReadDataStream(BytesIO(body))
    try:
        rec = reader(stream)
    except (McapError, struct.error, ValueError, OverflowError) as e:  # EndOfFile, short fields, bad UTF-8, huge counts
        raise _Damage(f"malformed {Opcode(opcode).name.lower()} record at {where}: {e or type(e).__name__}") from None
    if stream.count > len(body):
        raise _Damage(f"malformed {Opcode(opcode).name.lower()} record at {where}: fields run past its length")
    return rec


def _decompress(chunk_compression: str, data: bytes, size: int, where: str) -> bytes:
    """A chunk's records, with the output bounded by its declared size (one byte more shows a lie)."""
    try:
        if chunk_compression == "":
            out = data
        elif chunk_compression == "zstd":
            import zstandard
            with zstandard.ZstdDecompressor().stream_reader(data) as r:
                parts, got = [], 0
                while got <= size:
                    part = r.read(size + 1 - got)
                    if not part:
                        break
                    parts.append(part)
                    got += len(part)
                out = b"".join(parts)
        elif chunk_compression == "lz4":
            import lz4.frame
            out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
        else:
            raise _Damage(f"chunk at {where}: unknown compression {chunk_compression[:32]!r}")
    except _Damage:
        raise
    except Exception as e:  # noqa: BLE001 - zstandard.ZstdError, lz4's RuntimeError: the data does not decompress
        raise _Damage(f"chunk at {where} does not decompress ({chunk_compression}): {e}") from None
    if len(out) != size:
        raise _Damage(f"chunk at {where} decompresses to {'more' if len(out) > size else len(out)} bytes, "
                      f"declared {size}")
    return out


class _Walk:
    """The records of one file in order, within the limits; collects what a Recording holds."""

    def __init__(self, path: Path, f: BinaryIO, size: int, limits: ReadLimits) -> None:
        self.path, self.f, self.size, self.limits = path, f, size, limits
        self.max_total, self.max_messages = limits.total_bytes(size), limits.messages(size)
        self.total = 0  # decompressed (and uncompressed) bytes taken so far
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, tuple[Channel, str, dict]] = {}  # id -> channel, schema name, metadata
        self.msgs: list[Rec] = []
        self.meta: list[tuple[str, dict]] = []
        self.atts: list[tuple[str, str, bytes]] = []
        self.footer = False

    def _take(self, n: int, what: str) -> None:
        self.total += n
        if self.total > self.max_total:
            raise _Refused(f"{what} brings the decompressed size over {self.max_total} bytes, the limit for a "
                           f"file of {self.size} bytes (a decompression bomb?)")

    def run(self) -> None:
        pos = len(MAGIC)
        self.f.seek(pos)
        summary_crc = 0  # of the summary section, from the record after DataEnd to the footer's crc field
        after_data_end = False
        while not self.footer:
            head = self.f.read(_RECORD_HEAD.size)
            if len(head) < _RECORD_HEAD.size:
                raise _Truncated(f"the file ends at offset {pos + len(head)} before its footer")
            opcode, length = _RECORD_HEAD.unpack(head)
            if length > self.size - pos - len(head):
                raise _Truncated(f"the record at offset {pos} ({length} bytes) runs past the end of the file "
                                 f"({self.size} bytes)")
            if opcode not in _KNOWN and opcode < 0x80:  # 0x80-0xFF: user opcodes, skipped
                raise _Damage(f"invalid record opcode 0x{opcode:02x} at offset {pos}")
            if opcode == Opcode.CHUNK and length > self.limits.max_chunk_bytes + 1024 or \
                    opcode not in (Opcode.CHUNK, Opcode.ATTACHMENT) and length > self.limits.max_chunk_bytes:
                raise _Refused(f"the record at offset {pos} is {length} bytes, over the limit of "
                               f"{self.limits.max_chunk_bytes}")
            if opcode == Opcode.ATTACHMENT and length > self.limits.max_attachment_bytes + 1024:
                raise _Refused(f"the attachment at offset {pos} is {length} bytes, over the limit of "
                               f"{self.limits.max_attachment_bytes}")
            body = self.f.read(length)
            where = f"offset {pos}"
            if after_data_end:
                summary_crc = zlib.crc32(head, summary_crc)
                if opcode == Opcode.FOOTER:
                    summary_crc = zlib.crc32(body[:16], summary_crc)
                else:
                    summary_crc = zlib.crc32(body, summary_crc)
            self._record(opcode, body, where, summary_crc)
            if opcode == Opcode.DATA_END:
                after_data_end = True
            pos += len(head) + length
        if self.f.read(len(MAGIC)) != MAGIC:
            raise _Truncated(f"the file ends at offset {pos} without its closing magic bytes")

    def _record(self, opcode: int, body: bytes, where: str, summary_crc: int) -> None:
        if opcode == Opcode.CHUNK:
            self._chunk(body, where)
        elif opcode == Opcode.MESSAGE:
            self._message(body, where)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            self._inner(opcode, body, where)
        elif opcode == Opcode.METADATA:
            self._take(len(body), f"the metadata at {where}")
            md = cast(Metadata, _parse(opcode, body, Metadata.read, where))
            if len(self.meta) >= self.limits.max_metadata_records:
                raise _Refused(f"more than {self.limits.max_metadata_records} metadata records")
            self.meta.append((md.name, dict(md.metadata)))
        elif opcode == Opcode.ATTACHMENT:
            self._take(len(body), f"the attachment at {where}")
            att = cast(Attachment, _parse(opcode, body, Attachment.read, where))
            crc = struct.unpack_from("<I", body, len(body) - 4)[0] if len(body) >= 4 else 0
            if crc != 0 and zlib.crc32(body[:-4]) != crc:
                raise _Damage(f"CRC mismatch in the attachment at {where}")
            self.atts.append((att.name, att.media_type, att.data))
        elif opcode == Opcode.FOOTER:
            footer = cast(Footer, _parse(opcode, body, Footer.read, where))
            if footer.summary_start != 0 and footer.summary_crc != 0 and footer.summary_crc != summary_crc:
                raise _Damage(f"CRC mismatch in the summary section (footer at {where})")
            self.footer = True
        # header, data end, indexes, statistics, summary offsets, user records: nothing a reader keeps

    def _inner(self, opcode: int, body: bytes, where: str) -> None:
        """A schema or channel (a summary repeats the data section's: the first of each id counts)."""
        if opcode == Opcode.SCHEMA:
            sc = cast(Schema, _parse(opcode, body, Schema.read, where))
            if sc.id not in self.schemas:
                if len(self.schemas) >= self.limits.max_schemas:
                    raise _Refused(f"more than {self.limits.max_schemas} schemas")
                self._take(len(body), f"the schema at {where}")
                self.schemas[sc.id] = sc
            return
        ch = cast(Channel, _parse(opcode, body, Channel.read, where))
        if ch.id not in self.channels:
            if len(self.channels) >= self.limits.max_channels:
                raise _Refused(f"more than {self.limits.max_channels} channels (at {where})")
            self._take(len(body), f"the channel at {where}")
            known = self.schemas.get(ch.schema_id)
            self.channels[ch.id] = (ch, known.name if known is not None else "", dict(ch.metadata))

    def _message(self, body: bytes | memoryview, where: str) -> None:
        if len(body) < _MESSAGE_HEAD.size:
            raise _Damage(f"malformed message record at {where}: {len(body)} bytes")
        cid, seq, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body)
        entry = self.channels.get(cid)
        if entry is None:
            return  # a message of a channel never declared: nothing to name it by
        if len(self.msgs) >= self.max_messages:
            raise _Refused(f"more than {self.max_messages} messages, the limit for a file of {self.size} bytes")
        ch, sname, md = entry
        self.msgs.append(Rec(ch.topic, ch.message_encoding, sname, log_time, publish_time, seq,
                             bytes(body[_MESSAGE_HEAD.size:]), md))

    def _chunk(self, body: bytes, where: str) -> None:
        if len(body) < _CHUNK_HEAD.size:
            raise _Damage(f"malformed chunk record at {where}: {len(body)} bytes")
        _, _, size, crc, clen = _CHUNK_HEAD.unpack_from(body)
        if size > self.limits.max_chunk_bytes:
            raise _Refused(f"the chunk at {where} declares {size} uncompressed bytes, over the limit of "
                           f"{self.limits.max_chunk_bytes} (a decompression bomb?)")
        self._take(size, f"the chunk at {where}")
        off = _CHUNK_HEAD.size
        if clen > len(body) - off - 8:
            raise _Damage(f"malformed chunk record at {where}: compression name of {clen} bytes")
        try:
            compression = body[off:off + clen].decode("utf-8")
        except UnicodeDecodeError:
            raise _Damage(f"malformed chunk record at {where}: compression name not UTF-8") from None
        off += clen
        (dlen,) = struct.unpack_from("<Q", body, off)
        off += 8
        if dlen > len(body) - off:
            raise _Damage(f"malformed chunk record at {where}: {dlen} bytes of data in a record of {len(body)}")
        data = _decompress(compression, body[off:off + dlen], size, where)
        if crc != 0 and zlib.crc32(data) != crc:
            raise _Damage(f"CRC mismatch in the chunk at {where}")
        view = memoryview(data)
        p = 0
        while p < len(data):
            inner = f"{where} + {p} (inside the chunk)"
            if len(data) - p < _RECORD_HEAD.size:
                raise _Damage(f"malformed record at {inner}: {len(data) - p} bytes left")
            opcode, length = _RECORD_HEAD.unpack_from(data, p)
            p += _RECORD_HEAD.size
            if length > len(data) - p:
                raise _Damage(f"the record at {inner} ({length} bytes) runs past the end of its chunk")
            if opcode == Opcode.MESSAGE:
                self._message(view[p:p + length], inner)
            elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
                self._inner(opcode, bytes(view[p:p + length]), inner)
            elif opcode < 0x80:
                raise _Damage(f"invalid record opcode 0x{opcode:02x} at {inner}")
            p += length


def load(path: str | Path, limits: ReadLimits = DEFAULT_LIMITS, partial_ok: bool = False) -> Recording:
    """Read a recording whole, within `limits`. A file without its footer (recorder killed) is read up to its
    last complete record (`complete` False, `problem` says where it ends). Damage raises RecordingError
    naming it, unless `partial_ok`: then what came before it (`damaged` True). Beyond the limits: always
    RecordingError."""
    path = Path(path)
    check_magic(path)
    size = os.path.getsize(path)
    problem, damaged = "", False
    with open(path, "rb") as f:
        walk = _Walk(path, f, size, limits)
        try:
            walk.run()
        except _Refused as e:
            raise RecordingError(path, f"refused: {e}") from None
        except _Truncated as e:
            problem = str(e)
        except _Damage as e:
            problem, damaged = f"damaged: {e}", True
        except MemoryError:
            raise RecordingError(path, "refused: not enough memory to read it") from None
        except OverflowError as e:  # a corrupted length or count beyond what the platform can hold
            problem, damaged = f"damaged: a field out of range ({e})", True
    if not walk.msgs and not walk.meta:
        raise RecordingError(path, "no readable records (empty, corrupted or truncated before the first chunk"
                                   + (f"; {problem}" if problem else "") + ")")
    if damaged and not partial_ok:
        raise RecordingError(path, f"{problem}; {len(walk.msgs)} messages before it are readable "
                                   "(`mcps recover` writes them to a new file)")
    walk.msgs.sort(key=lambda m: m.log_time)  # stable: equal times (one case-time step) keep the recorded order
    return Recording(path, walk.msgs, walk.meta, walk.atts, complete=not problem, problem=problem, damaged=damaged,
                     schemas={s.name: s.data for s in walk.schemas.values()})


def recover(src: str | Path, dst: str | Path) -> tuple[int, Recording]:
    """Rewrite every readable message of `src` (up to its end or its first damage) into a valid, finished MCAP
    file `dst`: (messages written, the recording read)."""
    rec = load(src, partial_ok=True)
    out = rec
    if not rec.complete:  # the new file says it holds only part of a session (audit never verifies it whole)
        out = Recording(rec.path, rec.messages, [*rec.metadata, (RECOVERED, {"source": str(src), "problem": rec.problem})],
                        rec.attachments, rec.complete, rec.problem, rec.damaged, rec.schemas)
    return rewrite(out, dst, schema_data=rec.schemas), rec


def rewrite(rec: Recording, dst: str | Path, transform: Callable[[Rec], bytes] | None = None,
            schema_data: dict[str, bytes] | None = None) -> int:
    """Write `rec` as a finished MCAP file; `transform(Rec) -> bytes` may change payloads (tests, redaction)."""
    from mcap.writer import CompressionType, Writer
    if schema_data is None:
        schema_data = {schema_name(t): json.dumps(json_schema(t)).encode() for t in MESSAGE_TYPES}
    with open(dst, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="anesthesia-mcps")
        schema_ids: dict[str, int] = {}
        chan_ids: dict[tuple[str, str, str], int] = {}
        for name, meta in rec.metadata:
            w.add_metadata(name, meta)
        for name, media, blob in rec.attachments:
            w.add_attachment(create_time=0, log_time=0, name=name, media_type=media, data=blob)
        for m in rec.messages:
            ck = (m.topic, m.encoding, m.schema_name)
            cid = chan_ids.get(ck)
            if cid is None:
                sid = 0
                if m.schema_name:
                    if m.schema_name not in schema_ids:
                        schema_ids[m.schema_name] = w.register_schema(m.schema_name, "jsonschema",
                                                                      schema_data.get(m.schema_name, b"{}"))
                    sid = schema_ids[m.schema_name]
                cid = chan_ids[ck] = w.register_channel(m.topic, m.encoding, sid, m.channel_metadata)
            w.add_message(cid, m.log_time, transform(m) if transform else m.data, m.publish_time, m.sequence)
        w.finish()
    return len(rec.messages)
