"""Reading recordings: tolerant of a missing summary (crash), with clear errors for bad files.

`Recording.typed(MsgType)` is the one way the project reads recorded messages: every payload goes
through `McpsDecoderFactory` (mcap's decoder-factory pattern), i.e. the same validating decoder the
devices use on the wire.
"""
from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Generic, TypeVar, cast

from mcap.decoder import DecoderFactory as _McapDecoderFactory
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from mcps.core.errors import McpsError
from mcps.core.messages import MESSAGE_TYPES, MessageError, decode, json_schema, schema_name
from mcps.core.messages import Message as McpsMessage

MAGIC = b"\x89MCAP0\r\n"


class RecordingError(McpsError, ValueError):
    """A file that is not a readable MCAP recording."""

    def __init__(self, path: Path, why: str) -> None:
        super().__init__(f"{path}: {why}")


@dataclass(frozen=True)
class Rec:
    topic: str
    encoding: str
    schema_name: str
    log_time: int
    publish_time: int
    sequence: int
    data: bytes
    channel_metadata: dict


M = TypeVar("M", bound=McpsMessage)

_BY_SCHEMA: dict[str, type[McpsMessage]] = {schema_name(t): t for t in MESSAGE_TYPES}


class McpsDecoderFactory(_McapDecoderFactory):
    """mcap's decoder-factory pattern for this project's channels: JSON payloads whose schema is one of
    our message types decode to the typed, validated message (`mcps.core.messages.decode`)."""

    def decoder_for(self, message_encoding: str, schema: Schema | None) -> Callable[[bytes], McpsMessage] | None:
        if message_encoding != "json" or schema is None or schema.name not in _BY_SCHEMA:
            return None
        t = _BY_SCHEMA[schema.name]
        return lambda data: decode(data, t, schema.name)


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
    complete: bool  # False: summary missing (recovered from a crash) or truncated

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


def stream_records(path: Path) -> Iterator[object]:
    """Every complete record, in file order; stops quietly at a truncated tail."""
    with open(path, "rb") as f:
        try:
            yield from StreamReader(f, skip_magic=False, validate_crcs=True).records
        except Exception:  # noqa: BLE001 - McapError, struct, zstd/lz4, OSError, Overflow/MemoryError from lengths
            return


def load(path: str | Path) -> Recording:
    """Read a recording whole; a file without its summary (recorder killed) is read up to its last chunk."""
    path = Path(path)
    check_magic(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    msgs: list[Rec] = []
    meta: list[tuple[str, dict]] = []
    atts: list[tuple[str, str, bytes]] = []
    complete = False
    try:
        with open(path, "rb") as f:
            r = make_reader(f, validate_crcs=True)
            r.get_summary()
            for schema, channel, m in r.iter_messages(log_time_order=False):
                msgs.append(Rec(channel.topic, channel.message_encoding, schema.name if schema else "", m.log_time,
                                m.publish_time, m.sequence, m.data, dict(channel.metadata)))
            meta = [(x.name, dict(x.metadata)) for x in r.iter_metadata()]
            atts = [(a.name, a.media_type, a.data) for a in r.iter_attachments()]
            complete = True
    except Exception:  # noqa: BLE001 - any failure of the indexed read: fall back to the stream
        msgs, meta, atts = [], [], []
        for rec in stream_records(path):
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None:
                    continue
                sc = schemas.get(ch.schema_id)
                msgs.append(Rec(ch.topic, ch.message_encoding, sc.name if sc else "", rec.log_time, rec.publish_time,
                                rec.sequence, rec.data, dict(ch.metadata)))
            elif isinstance(rec, Metadata):
                meta.append((rec.name, dict(rec.metadata)))
            elif isinstance(rec, Attachment):
                atts.append((rec.name, rec.media_type, rec.data))
    if not msgs and not meta:
        raise RecordingError(path, "no readable records (empty, corrupted or truncated before the first chunk)")
    msgs.sort(key=lambda m: m.log_time)
    return Recording(path, msgs, meta, atts, complete)


def recover(src: str | Path, dst: str | Path) -> tuple[int, bool]:
    """Rewrite every readable message of `src` into a valid, finished MCAP file `dst`."""
    rec = load(src)
    return rewrite(rec, dst, schema_data={s.name: s.data for s in _schemas(Path(src))}), rec.complete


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


def _schemas(path: Path) -> list[Schema]:
    return [r for r in stream_records(path) if isinstance(r, Schema)]
