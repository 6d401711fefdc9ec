"""Random access to the messages of one MCAP file: an index of every message, built from the summary, and recovery.

An MCAP file (https://mcap.dev/spec) is a sequence of records; messages usually sit in compressed Chunk records
(zstd or lz4), each followed by MessageIndex records (per channel: log time and offset of each message in the
decompressed chunk), and the file ends with a summary section (schemas, channels, statistics, one ChunkIndex per
chunk) and a footer pointing at it. :class:`McapIndex` turns this into a flat table of every message (channel,
log time, chunk, offset in the decompressed chunk), so that message ``k`` of a topic is read by decompressing one
chunk (kept in a small LRU cache) instead of scanning the file:

- a file with an intact summary is indexed from its summary (read with the ``mcap`` library's
  :func:`mcap.reader.make_reader` / ``get_summary``) and the MessageIndex records that follow each chunk; no chunk
  is decompressed. Nothing in them is taken on trust: the summary's CRC (when the writer stored one), each
  ChunkIndex against the header of the chunk it points at, each MessageIndex record against its ChunkIndex
  (opcode, channel, length, every entry inside the chunk's log-time range and size, no two messages overlapping),
  and the totals against the summary's statistics;
- a file without a summary (a recorder that did not finish), without message indexes, or truncated is scanned once,
  record by record, and the index is cached beside it (``<file>.nsmae-index.npz``, NumPy arrays and a JSON header,
  loaded with ``allow_pickle=False``; where that folder is read-only, under ``$NSMAE_CACHE_DIR`` or
  ``~/.cache/nsmae/mcap-index``). The cache is keyed on the file's content (a hash of its size and its first and
  last 64 KiB: cheap, and a file rewritten in place with its mtime restored no longer matches an old cache) and is
  checked for consistency when loaded; a cache that does not match or fails any check is ignored (logged) and the
  file indexed again.

Three kinds of fault are told apart, because they cost different things:

- a *damaged index* (summary section, ChunkIndex or MessageIndex records) costs no message: a chunk whose
  MessageIndex records are damaged is decompressed and indexed from its own records, and a summary that fails its
  checks is replaced by a scan. The damage is listed in :attr:`McapIndex.damage` (:class:`DamageReport`);
- a *corrupt chunk* (its records fail the chunk's CRC32, or do not decompress) is skipped, and so is a record that
  is no valid record (the scan resynchronises on the next plausible one: a Chunk whose header fields agree, any
  record whose successor is plausible too). :class:`DamageReport` counts the messages lost per topic: exactly when
  the summary's statistics survive (their per-channel counts minus what was read), else from the MessageIndex
  records that follow a skipped chunk, and says so when nothing counts them;
- a *truncated* file (no footer at its end) is read as far as it is intact; a chunk cut short is decompressed as far
  as its bytes go (zstd and lz4 both stream) and its complete messages are kept. :class:`TruncationReport` says
  where the file was cut, which message the cut went through (topic, log time, bytes read), how many messages were
  recovered from the cut chunk, and an estimate per topic of the rest of that chunk (each topic's rate over the
  lost log-time span); what was written after the cut chunk is unknown, and the report says so.

Every read is checked too: the record at an indexed position must be a Message of the indexed channel and log time,
and a chunk's records must match its CRC. A wrong index entry (a damaged MessageIndex the checks above let through,
a stale cache) makes the index be rebuilt by a scan: when the rebuilt index holds the same messages, reading goes
on (positions keep their meaning); otherwise a :class:`~nsmae.errors.DataError` says so. The scan never reads past
the end of the file and every step advances, so it cannot hang on a corrupt length.

Derived per-message data (header stamps, decoded TF) can be cached in the same file with
:meth:`McapIndex.cache_get` / :meth:`McapIndex.cache_put`.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import logging
import os
import struct
import zlib
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nsmae.errors import DataError
from nsmae.fileio import atomic_open

__all__ = ["McapIndex", "SchemaInfo", "ChannelInfo", "TruncationReport", "DamageReport", "MAGIC", "INDEX_SUFFIX"]

logger = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
INDEX_SUFFIX = ".nsmae-index.npz"
_INDEX_VERSION = 2  # 2: keyed by content; chunk CRCs; damage report

# Record opcodes of the MCAP specification.
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_DATA_END = 0x07, 0x08, 0x0F
OP_ATTACHMENT, OP_ATTACHMENT_INDEX, OP_STATISTICS, OP_METADATA = 0x09, 0x0A, 0x0B, 0x0C
OP_METADATA_INDEX, OP_SUMMARY_OFFSET = 0x0D, 0x0E
_OP_NAMES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
             0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex",
             0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd"}
_REC = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # message_start_time, message_end_time, uncompressed_size, uncompressed_crc
_MIN_MESSAGE = 9 + _MSG.size  # the smallest Message record: header and the four fixed fields
_FOOTER_RECORD = 9 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
_LEAST_CHUNK = 9 + 40 + 1  # no Chunk record holding a message is shorter: a skipped range below it held none
_COMPRESSIONS = (b"", b"zstd", b"lz4")
#: the least body length of each record (fixed fields, empty strings, maps and arrays)
_MIN_LEN = {OP_HEADER: 8, OP_FOOTER: 20, OP_SCHEMA: 14, OP_CHANNEL: 16, OP_MESSAGE: _MSG.size, OP_CHUNK: 40,
            OP_MESSAGE_INDEX: 6, OP_CHUNK_INDEX: 64, OP_ATTACHMENT: 40, OP_ATTACHMENT_INDEX: 48,
            OP_STATISTICS: 46, OP_METADATA: 8, OP_METADATA_INDEX: 20, OP_SUMMARY_OFFSET: 17, OP_DATA_END: 4}
_EMPTY = np.zeros(0, np.int64)


def _op_name(op: int) -> str:
    return _OP_NAMES.get(op, f"opcode {op:#04x}")


def _a_record(op: int) -> str:
    """``a Chunk record``, ``an Attachment record``, ``a record with opcode 0xf8``."""
    name = _OP_NAMES.get(op)
    if name is None:
        return f"a record with opcode {op:#04x}"
    return f"{'an' if name[0] in 'AEIOU' else 'a'} {name} record"


def _t(ns: int) -> str:
    return f"{ns / 1e9:.6f}"


@dataclass(frozen=True)
class SchemaInfo:
    """An MCAP Schema record: ``name`` (e.g. ``sensor_msgs/msg/PointCloud2``), ``encoding`` (``ros1msg``,
    ``ros2msg``, ``protobuf``, ``jsonschema``) and the schema text or FileDescriptorSet bytes."""

    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    """An MCAP Channel record: ``topic``, ``message_encoding`` (``ros1``, ``cdr``, ``protobuf``, ``json``), schema."""

    id: int
    topic: str
    message_encoding: str
    schema_id: int
    metadata: dict = field(default_factory=dict)


def _by_count(counts: dict) -> str:
    return ", ".join(f"{t} {n}" for t, n in sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


@dataclass
class TruncationReport:
    """Where an MCAP file ends early and what was lost (:class:`McapIndex.truncation`).

    Attributes:
        file_size: bytes on disk.
        intact_bytes: offset of the first record that is incomplete (everything before it was read).
        cut_record: name of that record (``Chunk``, ``Message``, ...), or ``""`` when the file ends at a record
            boundary without a footer; ``problem``: what is wrong with it (declares more bytes than remain, ...).
        cut_record_length: the length that record declares.
        chunk_time_range: ``(start, end)`` log times (ns) of the cut chunk, from its header.
        chunk_uncompressed_size: what the cut chunk would decompress to; ``chunk_recovered_bytes``: what did.
        recovered_from_cut: complete messages recovered from the cut chunk.
        cut_message: the message the cut went through, ``{"topic", "log_time", "length", "read"}`` (its record's
            declared length and the bytes of it that exist), or None when the cut is not inside a message's record
            (or the record's header is cut too).
        messages_recovered: all messages readable in the file.
        lost_min: messages certainly lost (1 when a message was cut or the cut chunk ends early, else 0).
        lost_certain: ``{topic: n}`` of those certain losses (the cut message's topic).
        lost_estimate: estimated messages lost from the cut chunk: the certain ones, and each topic's mean rate over
            the log-time span read times the span the cut chunk still had to cover; ``lost_by_topic`` breaks it
            down (every topic of ``lost_certain`` is in it). What followed the cut chunk cannot be known (the
            summary that would count it is lost too).
        lost_time_range: ``(start, end)`` log times (ns) of the lost span.
        summary_lost: the summary section / footer is missing.
        data_complete: the data section is complete (its DataEnd record was read): only the summary is cut.
    """

    file_size: int
    intact_bytes: int
    cut_record: str = ""
    cut_record_length: int = 0
    chunk_time_range: tuple[int, int] | None = None
    chunk_uncompressed_size: int = 0
    chunk_recovered_bytes: int = 0
    recovered_from_cut: int = 0
    messages_recovered: int = 0
    lost_min: int = 0
    lost_estimate: int = 0
    lost_by_topic: dict = field(default_factory=dict)
    lost_time_range: tuple[int, int] | None = None
    summary_lost: bool = True
    path: str = ""
    problem: str = ""
    cut_message: dict | None = None
    lost_certain: dict = field(default_factory=dict)
    data_complete: bool = False

    def __str__(self) -> str:
        where = (f"{self.path}: truncated at byte {self.intact_bytes} of {self.file_size}"
                 if self.intact_bytes < self.file_size else f"{self.path}: ends after {self.file_size} bytes")
        if self.data_complete:
            cut = f", inside a {self.cut_record} record" if self.cut_record else ""
            return (f"{where}{cut}, in the summary section: the data section is complete (its DataEnd record was "
                    f"read), all {self.messages_recovered} messages are readable; only the summary is lost")
        if not self.cut_record:
            return (f"{where} at a record boundary without a summary or footer; {self.messages_recovered} messages "
                    f"read, none cut (what the recorder had not written yet is unknown)")
        text = f"{where}, inside a {self.cut_record} record (declared {self.cut_record_length} bytes"
        text += f": {self.problem})" if self.problem and "remain" not in self.problem else ")"
        if self.chunk_time_range is not None:
            t0, t1 = self.chunk_time_range
            text += (f" holding log times {_t(t0)}..{_t(t1)} s; {self.recovered_from_cut} messages recovered from "
                     f"its first {self.chunk_recovered_bytes} of {self.chunk_uncompressed_size} decompressed bytes")
        text += f"; {self.messages_recovered} messages readable in all"
        if self.lost_min:
            what = "the cut chunk" if self.chunk_time_range is not None else "the cut"
            lost = []
            m = self.cut_message
            if m is not None:
                lost.append(f"the {m['topic']} message at log time {_t(m['log_time'])} s (cut after {m['read']} of "
                            f"its {m['length']} bytes)")
            elif self.chunk_time_range is not None:
                lost.append("at least 1 message (the chunk ends early)")
            certain = max(sum(self.lost_certain.values()), 1)
            more = {t: n - self.lost_certain.get(t, 0) for t, n in self.lost_by_topic.items()}
            more = {t: n for t, n in more.items() if n > 0}
            if more and self.lost_time_range is not None:
                a, b = self.lost_time_range
                top = sorted(more.items(), key=lambda kv: -kv[1])
                lost.append(f"by the topics' rates about {self.lost_estimate - certain} more over log times {_t(a)}.."
                            f"{_t(b)} s (" + ", ".join(f"{t} ~{n}" for t, n in top[:6])
                            + (f", {len(top) - 6} more topics" if len(top) > 6 else "") + ")")
            text += f"; lost from {what}: " + ", and ".join(lost)
        text += ("; the summary section is lost, so how many messages were written after the cut"
                 + (" chunk" if self.chunk_time_range is not None else "") + " is unknown")
        return text


@dataclass
class DamageReport:
    """What is damaged inside an MCAP file and what it cost (:attr:`McapIndex.damage`); None there when nothing is.

    Attributes:
        path / file_size: the file. ``complete``: it ends with its footer (else see :class:`TruncationReport`).
        index: damaged index records (summary section, ChunkIndex, MessageIndex, statistics), one sentence each:
            they cost no message (the chunks' own records were read instead), only the time to decompress them.
        corrupt_chunks: the chunks skipped: ``{"offset", "length", "reason", "time_range", "lost_by_topic"}``
            (``lost_by_topic`` from the MessageIndex records that follow the chunk, when any survive).
        skipped: byte ranges that are no valid record, skipped to the next plausible one: ``{"offset", "end",
            "reason", "lost_by_topic", "index_only"}`` (``index_only``: the range lay among the MessageIndex
            records of a chunk that was read whole, in the summary section, or is too short for a chunk holding a
            message: nothing lost).
        unknown_channels: ``{channel id: n}`` messages that are intact but on channels no surviving Channel record
            declares (the chunk that declared them was skipped, and no summary repeats them): they cannot be read.
        messages_read: messages readable in the file.
        lost_by_topic: ``{topic: n}`` messages lost. ``lost_how``: ``"statistics"`` (exact: the summary's
            per-channel message counts minus the messages read), ``"message indexes"`` (counted from the
            MessageIndex records of the skipped chunks: a lower bound) or ``""`` (none counted).
        lost_unknown: a skipped chunk or byte range may hold messages that nothing counts.
    """

    path: str
    file_size: int
    complete: bool = True
    index: list = field(default_factory=list)
    corrupt_chunks: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    unknown_channels: dict = field(default_factory=dict)
    messages_read: int = 0
    lost_by_topic: dict = field(default_factory=dict)
    lost_how: str = ""
    lost_unknown: bool = False

    @property
    def lost(self) -> int:
        """Messages known to be lost (a lower bound unless ``lost_how == "statistics"``)."""
        return int(sum(self.lost_by_topic.values()))

    def __str__(self) -> str:
        parts = [f"damaged index: {s}" for s in self.index]
        itemise = sum(bool(c.get("lost_by_topic")) for c in self.corrupt_chunks + self.skipped) > 1
        for c in self.corrupt_chunks:
            span = f", log times {_t(c['time_range'][0])}..{_t(c['time_range'][1])} s" if c.get("time_range") else ""
            text = f"corrupt chunk at byte {c['offset']} ({c['length']} bytes{span}): {c['reason']}; skipped"
            if c.get("lost_by_topic") and itemise:
                text += f" (its MessageIndex records list {_by_count(c['lost_by_topic'])})"
            parts.append(text)
        for s in self.skipped:
            text = (f"bytes {s['offset']}..{s['end']} are no valid record ({s['reason']}); skipped to the next "
                    f"plausible record")
            if s.get("lost_by_topic") and itemise:
                text += f" (the MessageIndex records after them list {_by_count(s['lost_by_topic'])})"
            elif s.get("index_only"):
                text += " (index records only: no message in them)"
            parts.append(text)
        if self.unknown_channels:
            parts.append(f"{sum(self.unknown_channels.values())} intact messages on channels "
                         f"{', '.join(self.unknown_channels)}, which no surviving Channel record declares (the chunk "
                         f"that did was skipped, no summary repeats it): not readable")
        state = "complete" if self.complete else "also truncated"
        text = f"{self.path} ({self.file_size} bytes, {state}) is damaged: " + "; ".join(parts)
        if self.lost_by_topic:
            text += f"; {self.lost} messages lost: {_by_count(self.lost_by_topic)}"
            text += (" (exact: the summary's per-channel message counts minus the messages read)"
                     if self.lost_how == "statistics" else
                     " (counted from the surviving MessageIndex records: at least this many)")
            if self.lost_unknown:
                text += ", and an unknown number in the skipped bytes nothing indexes"
        elif self.lost_unknown:
            text += "; whether messages were lost there is unknown (no summary statistics or message index counts them)"
        else:
            text += "; no message lost" + (" (the summary's statistics agree)" if self.lost_how == "statistics" else "")
        return text + f"; {self.messages_read} messages readable"


def _read_str(buf, off: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, off)
    if off + 4 + n > len(buf):
        raise struct.error(f"a string of {n} bytes at offset {off} runs past its record ({len(buf)} bytes)")
    return bytes(buf[off + 4: off + 4 + n]).decode("utf-8", "replace"), off + 4 + n


def _parse_schema(body) -> SchemaInfo:
    (sid,) = struct.unpack_from("<H", body, 0)
    name, off = _read_str(body, 2)
    enc, off = _read_str(body, off)
    (n,) = struct.unpack_from("<I", body, off)
    return SchemaInfo(int(sid), name, enc, bytes(body[off + 4: off + 4 + n]))


def _parse_channel(body) -> ChannelInfo:
    cid, sid = struct.unpack_from("<HH", body, 0)
    topic, off = _read_str(body, 4)
    enc, off = _read_str(body, off)
    (n,) = struct.unpack_from("<I", body, off)
    end, off, meta = min(off + 4 + n, len(body)), off + 4, {}
    while off < end:
        k, off = _read_str(body, off)
        v, off = _read_str(body, off)
        meta[k] = v
    return ChannelInfo(int(cid), topic, enc, int(sid), meta)


class _CorruptChunk(DataError):
    """A chunk's bytes do not decompress (as opposed to a missing decompression package)."""


def _decompress(compression: str, data: bytes, size: int, partial: bool, where: str) -> bytes:
    """The records of a chunk; ``partial``: as much as a cut chunk's bytes give (never raises for the cut).

    zstd is always decompressed as a stream: its output grows with what the frame really holds, so a damaged
    ``uncompressed_size`` (or a frame without a content size, as the Go writer makes them) never allocates more.
    """
    try:
        if compression == "":
            return bytes(data)
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompressobj().decompress(data)
        if compression == "lz4":
            import lz4.frame

            if partial:
                return lz4.frame.LZ4FrameDecompressor().decompress(data)
            return lz4.frame.decompress(data)
    except ImportError as e:
        raise DataError(f"{where}: chunk compression {compression!r} needs the {e.name} package "
                        f"(pip install {'zstandard' if compression == 'zstd' else 'lz4'})") from e
    except Exception as e:  # the compression libraries raise their own error types
        if partial:
            return b""
        raise _CorruptChunk(f"{where}: cannot decompress a {compression} chunk: {e}") from e
    raise DataError(f"{where}: unsupported chunk compression {compression!r} (supported: zstd, lz4, none)")


def _chunk_records(compression: str, data: bytes, size: int, crc: int, where: str) -> tuple[bytes | None, str, str]:
    """``(records, problem, note)`` of a whole chunk: ``records`` None and ``problem`` set when it is corrupt
    (does not decompress, or fails its CRC); ``note``: a damaged header field the CRC proves harmless."""
    try:
        buf = _decompress(compression, data, size, False, where)
    except _CorruptChunk as e:
        return None, f"it does not decompress as {compression} ({e.__cause__ or e})", ""
    got = zlib.crc32(buf) if crc else 0
    if crc and got != crc:
        return None, f"CRC mismatch: its records' CRC32 is {got:#010x}, its header says {crc:#010x}", ""
    if len(buf) != size:
        if crc:  # the CRC vouches for the records: only the size field is wrong
            return buf, "", (f"{where}: its header says {size} decompressed bytes, the records (CRC ok) take "
                             f"{len(buf)}")
        return None, f"it decompresses to {len(buf)} bytes, its header says {size} (and it has no CRC)", ""
    return buf, "", ""


def _walk_chunk(buf: bytes, chunk_id: int, out: list, schemas: dict, channels: dict) -> tuple[int, int]:
    """Append ``(channel, log_time, chunk, offset, length)`` of each complete message of a chunk's records.

    Returns ``(complete_messages, bytes_parsed)``; stops at the first incomplete record. A Schema or Channel record
    that does not parse (possible only in the unverified prefix of a cut chunk) is passed over.
    """
    off, n, size = 0, 0, len(buf)
    view = memoryview(buf)
    while off + 9 <= size:
        op, length = _REC.unpack_from(buf, off)
        if off + 9 + length > size:
            break
        if op == OP_MESSAGE and length >= _MSG.size:
            cid, _, log_time, _ = _MSG.unpack_from(buf, off + 9)
            out.append((cid, log_time, chunk_id, off, length))
            n += 1
        elif op in (OP_SCHEMA, OP_CHANNEL):
            try:
                if op == OP_SCHEMA:
                    s = _parse_schema(view[off + 9: off + 9 + length])
                    schemas.setdefault(s.id, s)
                else:
                    c = _parse_channel(view[off + 9: off + 9 + length])
                    channels.setdefault(c.id, c)
            except struct.error:
                pass
        off += 9 + length
    return n, off


class _Window:
    """Small reads of a file through one cached block: a scan peeks at record headers, mostly close together."""

    def __init__(self, f, block: int = 1 << 16):
        self.f, self.block, self.start, self.buf = f, block, 0, b""

    def __call__(self, off: int, n: int) -> bytes:
        if off < 0 or n <= 0:
            return b""
        s = self.start
        if s <= off and off + n <= s + len(self.buf):
            return self.buf[off - s: off - s + n]
        self.f.seek(off)
        self.buf, self.start = self.f.read(max(n, self.block)), off
        return self.buf[:n]


def _prefixed_end(peek: Callable[[int, int], bytes], off: int, count: int, limit: int) -> int:
    """The offset after ``count`` consecutive u32-length-prefixed fields (strings, maps, byte arrays) at ``off``,
    or -1 when they run past ``limit``."""
    for _ in range(count):
        h = peek(off, 4)
        if len(h) < 4:
            return -1
        off += 4 + struct.unpack("<I", h)[0]
        if off > limit:
            return -1
    return off


def _record_problem(peek: Callable[[int, int], bytes], pos: int, end: int) -> tuple[int, int, str, bool]:
    """``(opcode, length, problem, beyond)`` of the record at ``pos``: ``problem`` is ``""`` when its fields agree
    with each other (lengths of its strings and arrays add up to its length, a Chunk names a known compression,
    ...); ``beyond``: the only thing wrong is that it runs past ``end`` (what a cut file looks like)."""
    head = peek(pos, 9)
    if len(head) < 9 or pos + 9 > end:
        return -1, 0, f"only {max(0, end - pos)} bytes are left for a 9-byte record header", True
    op, length = _REC.unpack_from(head, 0)
    body, remain = pos + 9, end - pos - 9
    a_rec = _a_record(op)
    if op == 0 or 0x10 <= op < 0x80:
        return op, length, f"opcode {op:#04x} is no MCAP record (length field {length})", False
    least = _MIN_LEN.get(op, 0)
    if length < least:
        return op, length, f"{a_rec} of {length} bytes, shorter than its fixed fields ({least})", False
    beyond = f"{a_rec} declaring {length} bytes where {remain} remain"
    if op == OP_CHUNK:  # the header fields are checked first: a cut chunk still has a consistent header
        h = peek(body, 48)
        if len(h) < 32:
            return op, length, beyond, True
        t0, t1, _, _ = _CHUNK_HEAD.unpack_from(h, 0)
        (clen,) = struct.unpack_from("<I", h, 28)
        if clen > 8:
            return op, length, f"a Chunk whose compression name would take {clen} bytes", False
        if len(h) < 40 + clen:
            return op, length, beyond, True
        comp = h[32: 32 + clen]
        if comp not in _COMPRESSIONS:
            return op, length, f"a Chunk with unknown compression {comp!r}", False
        (rlen,) = struct.unpack_from("<Q", h, 32 + clen)
        if 40 + clen + rlen != length:
            return op, length, f"a Chunk of {length} bytes whose records would take {rlen} (+{40 + clen} header)", False
        if t0 > t1:
            return op, length, f"a Chunk whose message start time {t0} is after its end time {t1}", False
        return (op, length, beyond, True) if length > remain else (op, length, "", False)
    if length > remain:
        return op, length, beyond, True
    stop = body + length
    if op == OP_MESSAGE_INDEX:
        _, nbytes = struct.unpack("<HI", peek(body, 6))
        if nbytes != length - 6 or nbytes % 16:
            return op, length, f"a MessageIndex of {length} bytes declaring {nbytes} bytes of 16-byte entries", False
    elif op == OP_SCHEMA:
        if struct.unpack("<H", peek(body, 2))[0] == 0:
            return op, length, "a Schema with id 0 (reserved)", False
        if _prefixed_end(peek, body + 2, 3, stop) != stop:
            return op, length, f"a Schema whose fields do not add up to its {length} bytes", False
    elif op == OP_CHANNEL:
        if _prefixed_end(peek, body + 4, 3, stop) != stop:
            return op, length, f"a Channel whose fields do not add up to its {length} bytes", False
    elif op in (OP_HEADER, OP_METADATA):
        if _prefixed_end(peek, body, 2, stop) != stop:
            return op, length, f"{a_rec} whose fields do not add up to its {length} bytes", False
    elif op in (OP_DATA_END, OP_FOOTER, OP_SUMMARY_OFFSET):
        want = {OP_DATA_END: 4, OP_FOOTER: 20, OP_SUMMARY_OFFSET: 17}[op]
        if length != want:
            return op, length, f"{a_rec} of {length} bytes (it has {want})", False
    elif op == OP_STATISTICS:
        if _prefixed_end(peek, body + 42, 1, stop) != stop:
            return op, length, f"a Statistics record whose fields do not add up to its {length} bytes", False
    elif op == OP_CHUNK_INDEX:
        e = _prefixed_end(peek, body + 32, 1, stop)
        if e < 0 or _prefixed_end(peek, e + 8, 1, stop) != stop - 16:
            return op, length, f"a ChunkIndex whose fields do not add up to its {length} bytes", False
    elif op == OP_ATTACHMENT:
        e = _prefixed_end(peek, body + 16, 2, stop)
        h = peek(e, 8) if e >= 0 else b""
        if len(h) < 8 or e + 8 + struct.unpack("<Q", h)[0] + 4 != stop:
            return op, length, f"an Attachment whose fields do not add up to its {length} bytes", False
    elif op in (OP_ATTACHMENT_INDEX, OP_METADATA_INDEX):
        fixed, count = (40, 2) if op == OP_ATTACHMENT_INDEX else (16, 1)
        if _prefixed_end(peek, body + fixed, count, stop) != stop:
            return op, length, f"{a_rec} whose fields do not add up to its {length} bytes", False
    return op, length, "", False


def _chunk_head(h: bytes) -> tuple[int, int, int, int, str, int, int]:
    """``(start_time, end_time, uncompressed_size, crc, compression, records_length, header_bytes)`` from the
    first 48 bytes of a Chunk's body (checked by :func:`_record_problem` first)."""
    t0, t1, usize, crc = _CHUNK_HEAD.unpack_from(h, 0)
    (clen,) = struct.unpack_from("<I", h, _CHUNK_HEAD.size)
    comp = h[32: 32 + clen].decode()
    (rlen,) = struct.unpack_from("<Q", h, 32 + clen)
    return t0, t1, usize, crc, comp, rlen, 40 + clen


_NO_ROWS = np.zeros((0, 2), np.int64)


def _sorted_rows(a: np.ndarray) -> np.ndarray:
    """The rows of an (n, 2) array in lexicographic order."""
    return a[np.lexsort((a[:, 1], a[:, 0]))] if len(a) else _NO_ROWS


def _rows_in(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Which rows of the (n, k) array ``a`` are rows of ``b``."""
    if not len(a) or not len(b):
        return np.zeros(len(a), bool)
    _, inv = np.unique(np.concatenate([a, b]), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    in_b = np.zeros(int(inv.max()) + 1, bool)
    in_b[inv[len(a):]] = True
    return in_b[inv[: len(a)]]


def _match_messages(ch_a: np.ndarray, t_a: np.ndarray, ch_b: np.ndarray, t_b: np.ndarray) -> np.ndarray:
    """For each message of index a (channel, log time), its position in index b, or -1: the k-th of the messages
    with equal channel and log time in a is matched to the k-th in b (both in file order)."""
    def ranked(ch: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        order = np.lexsort((t, ch))  # stable: file order among equal keys
        c, tt = ch[order].astype(np.int64), t[order].astype(np.int64)
        first = np.ones(len(order), bool)
        first[1:] = (c[1:] != c[:-1]) | (tt[1:] != tt[:-1])
        idx = np.arange(len(order))
        return order, np.stack([c, tt, idx - np.maximum.accumulate(np.where(first, idx, 0))], 1)

    out = np.full(len(ch_a), -1, np.int64)
    if not len(ch_a) or not len(ch_b):
        return out
    oa, ka = ranked(ch_a, t_a)
    ob, kb = ranked(ch_b, t_b)
    _, inv = np.unique(np.concatenate([ka, kb]), axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    in_b = np.full(int(inv.max()) + 1, -1, np.int64)
    in_b[inv[len(ka):]] = ob
    out[oa] = in_b[inv[: len(ka)]]
    return out


_KNOWN_OP = np.zeros(256, bool)
_KNOWN_OP[sorted(_OP_NAMES)] = True


def _resync(peek: Callable[[int, int], bytes], f, start: int, end: int, messages: bool) -> int:
    """The offset of the first plausible record in ``[start, end)``, or ``end``.

    Plausible: its fields agree (:func:`_record_problem`), it is not a Header (only the first record is) nor a
    private record, and the record after it is plausible too (or it ends at ``end``). Message records count only
    when ``messages`` (a file whose messages are not in chunks): inside an uncompressed chunk they would be taken
    for the file's own. Candidates (a known opcode and a length that fits) are found with NumPy, block by block,
    so skipping megabytes of compressed data is quick.
    """
    step = 1 << 20
    a = start
    while a < end - 8:
        f.seek(a)
        block = f.read(min(step + 8, end - a))
        n = len(block) - 8
        if n <= 0:
            break
        ops = np.frombuffer(block, np.uint8, count=n)
        lengths = np.ndarray((n,), dtype="<u8", buffer=block, offset=1, strides=(1,))
        cand = np.flatnonzero(_KNOWN_OP[ops] & (lengths <= np.uint64(end - a)))
        for i in cand.tolist():
            p = a + i
            op, length, problem, _ = _record_problem(peek, p, end)
            if problem or op == OP_HEADER or (op == OP_MESSAGE and not messages):
                continue
            if op == OP_FOOTER and p + _FOOTER_RECORD != end:
                continue
            nxt = p + 9 + length
            if nxt == end:
                return p
            op2, _, problem2, _ = _record_problem(peek, nxt, end)
            if not problem2 and 1 <= op2 <= 0x0F:
                return p
        a += n
    return end


def _writable(folder: Path) -> bool:
    """A folder we may add files to: writable for us *and* not marked read-only (root ignores the mode bits)."""
    try:
        return os.access(folder, os.W_OK) and bool(folder.stat().st_mode & 0o222)
    except OSError:
        return False


def _default_cache_dir() -> Path:
    env = os.environ.get("NSMAE_CACHE_DIR")
    return Path(env) / "mcap-index" if env else Path.home() / ".cache" / "nsmae" / "mcap-index"


class _CacheMismatch(Exception):
    """The cache file was made for another version of the file (or of the index format)."""


_KEY_BYTES = 1 << 16  # the head and the tail of a file that key its index cache


class McapIndex:
    """Every message of one MCAP file, addressable by position; reads one message by decompressing one chunk.

    Args:
        path: the ``.mcap`` file.
        cache: where to keep the index of a file that had to be scanned (and derived data such as header
            stamps): ``"beside"`` (``<file>.nsmae-index.npz``, falling back to the user cache folder when that
            folder is read-only), a folder path, or None (never written).
        chunk_cache_mb: decompressed chunks kept in memory (LRU, at least the last one).
        verify: index by a scan that decompresses every chunk and checks its CRC, whatever the summary says and
            without reading the cache (an integrity check; ``data_tools/inspect_mcap.py --verify``).

    Attributes:
        schemas / channels: ``{id: SchemaInfo}`` / ``{id: ChannelInfo}``.
        profile / library: from the Header record.
        has_summary: the index came from the summary (checked; see the module doc).
        loaded_from_cache: the index was read from the cache file (no summary read, no scan).
        truncation: a :class:`TruncationReport` when the file ends early, else None.
        damage: a :class:`DamageReport` when index records, chunks or other records are damaged, else None.
        statistics: the summary's Statistics record (``message_count``, ``channel_message_counts``, ...) or None.
        msg_channel, msg_log_time: (M,) arrays over all messages (file order), with ``msg_chunk``,
            ``msg_offset`` (offset of the record in the decompressed chunk, or in the file when ``msg_chunk`` is
            -1) and ``msg_length`` (record length, -1 where unknown until read).
    """

    def __init__(self, path: str | os.PathLike, cache: str | os.PathLike | None = "beside",
                 chunk_cache_mb: float = 256.0, verify: bool = False):
        self.path = Path(path)
        if self.path.is_dir():
            raise DataError(f"{self.path} is a directory, not an MCAP file")
        if not self.path.is_file():
            raise DataError(f"MCAP file {self.path} does not exist")
        st = self.path.stat()
        self.size, self.mtime_ns = int(st.st_size), int(st.st_mtime_ns)
        self.verify = bool(verify)
        self._cache_setting = cache
        self._chunk_cache_bytes = int(chunk_cache_mb * 2 ** 20)
        self._file = None
        self._pid = None
        self._chunks_lru: OrderedDict[int, bytes] = OrderedDict()
        self._lru_bytes = 0
        self._extra: dict[str, dict[str, np.ndarray]] = {}
        self._stale = ""
        self._lost: np.ndarray | None = None  # messages of this index a rescan did not find (see _reindex)
        self._no_save = False
        self._reset()
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
        if head != MAGIC:
            raise DataError(f"{self.path} is not an MCAP file: it starts with {head!r}, not the MCAP magic {MAGIC!r}")
        self.content_key = self._content_key()
        self.loaded_from_cache = not self.verify and self._load_cache()
        if not self.loaded_from_cache:
            self._build()
        self._finish()

    def _reset(self) -> None:
        self.schemas: dict[int, SchemaInfo] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self.profile = self.library = ""
        self.has_summary = False
        self.truncation: TruncationReport | None = None
        self.damage: DamageReport | None = None
        self.statistics: dict | None = None
        self._notes: list[str] = []  # damaged index records, as sentences
        self._events: list[dict] = []  # corrupt chunks and skipped byte ranges
        self._dropped: dict[int, int] = {}  # messages on channels no Channel record declares
        self._evidence: list[tuple[dict | None, np.ndarray]] = []  # (damage, (n, 2) channel / log time) lost
        self._walked = False
        self._tail = {"complete": False, "summary_start": 0, "summary_crc": 0, "footer": self.size}

    def _content_key(self) -> str:
        """A hash of the size and the first and last 64 KiB: what the index cache is keyed on (a rewritten file
        keeps neither its chunk headers nor its summary and footer where they were, nor their bytes)."""
        h = hashlib.sha256(str(self.size).encode())
        with open(self.path, "rb") as f:
            h.update(f.read(_KEY_BYTES))
            if self.size > _KEY_BYTES:
                f.seek(max(_KEY_BYTES, self.size - _KEY_BYTES))
                h.update(f.read(_KEY_BYTES))
        return h.hexdigest()[:32]

    def _topic(self, cid: int) -> str:
        ch = self.channels.get(int(cid))
        return ch.topic if ch is not None else f"<channel {int(cid)}: its Channel record is lost>"

    # ------------------------------------------------------------------------------------------ building
    def _build(self) -> None:
        self._tail = self._read_tail()
        summary = self._read_summary()
        if summary is not None and not self.verify and self._from_summary(summary):
            self.damage = self._damage_report()
            if self._walked:  # chunks had to be decompressed to be indexed: keep the result
                self._save_cache()
            return
        self._scan(summary)
        self.damage = self._damage_report()
        self._save_cache()

    def _read_tail(self) -> dict:
        """The footer: ``complete`` (a Footer record ends the file), where the summary starts and its CRC."""
        tail = {"complete": False, "summary_start": 0, "summary_crc": 0, "footer": self.size}
        n = _FOOTER_RECORD + len(MAGIC)
        if self.size < len(MAGIC) + n:
            return tail
        f = self._fh()
        f.seek(self.size - n)
        b = f.read(n)
        op, length = _REC.unpack_from(b, 0)
        if op != OP_FOOTER or length != 20:
            return tail
        start, _, crc = struct.unpack_from("<QQI", b, 9)
        footer = self.size - n
        tail.update(complete=True, summary_crc=int(crc), footer=footer)
        if b[-len(MAGIC):] != MAGIC:
            self._notes.append(f"the closing magic (the last 8 bytes) is {b[-len(MAGIC):]!r}, not {MAGIC!r}; the "
                               f"footer before it is intact")
        if start and not len(MAGIC) < start <= footer:
            self._notes.append(f"the footer's summary_start {start} lies outside the file (bytes {len(MAGIC)}.."
                               f"{footer}): the summary is not used, the file is scanned")
        elif start:
            tail["summary_start"] = int(start)
        return tail

    def _read_summary(self):
        """The summary section (the ``mcap`` library's ``Summary``) if it passes its CRC and parses, else None."""
        start, footer = self._tail["summary_start"], self._tail["footer"]
        if not self._tail["complete"] or not start:
            return None
        f = self._fh()
        where = f"the summary section (bytes {start}..{footer})"
        if self._tail["summary_crc"]:
            f.seek(start)
            got = zlib.crc32(f.read(footer + 9 + 16 - start))  # through the footer's summary_offset_start
            if got != self._tail["summary_crc"]:
                self._notes.append(f"{where} fails its CRC (CRC32 {got:#010x}, the footer says "
                                   f"{self._tail['summary_crc']:#010x}): it is not used, the file is scanned")
                return None
        from mcap.reader import make_reader

        try:
            f.seek(0)
            summary = make_reader(f).get_summary()
        except Exception as e:  # the library raises McapError, struct.error, EndOfFile, ...: all mean "scan"
            self._notes.append(f"{where} does not parse ({type(e).__name__}: {e}): it is not used, the file is "
                               f"scanned")
            return None
        st = summary.statistics if summary is not None else None
        if st is not None:
            self.statistics = {"message_count": int(st.message_count),
                               "message_start_time": int(st.message_start_time),
                               "message_end_time": int(st.message_end_time), "chunk_count": int(st.chunk_count),
                               "channel_message_counts": {str(int(c)): int(n)
                                                          for c, n in st.channel_message_counts.items()}}
        return summary

    def _reject(self, notes: list[str], why: str) -> bool:
        self._notes.extend(notes)
        self._notes.append(f"{why}: the summary is not used, the file is scanned")
        return False

    def _from_summary(self, summary) -> bool:
        """Index from the summary and the MessageIndex records, each checked against the file (module doc).

        A chunk whose MessageIndex records are absent or damaged is decompressed and indexed from its records; one
        that is corrupt too is skipped (counted in :attr:`damage`). Returns False when a scan is needed: the
        summary has no chunk index, or disagrees with the chunks (the reason is kept as damage).
        """
        if not summary.chunk_indexes:
            return False  # messages outside chunks: only a scan finds them
        f = self._fh()
        win = _Window(f)
        limit = self._tail["summary_start"] or self.size
        schemas = {i: SchemaInfo(i, s.name, s.encoding, bytes(s.data)) for i, s in summary.schemas.items()}
        channels = {i: ChannelInfo(i, c.topic, c.message_encoding, c.schema_id, dict(c.metadata))
                    for i, c in summary.channels.items()}
        notes: list[str] = []
        parts: list[tuple] = []
        chunks: list[tuple] = []
        walk: list[tuple[int, list]] = []
        spans: list[tuple[int, int]] = []
        prev = len(MAGIC)
        for k, ci in enumerate(sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)):
            start, length = int(ci.chunk_start_offset), int(ci.chunk_length)
            where = f"the summary's ChunkIndex of a chunk at byte {start} ({length} bytes)"
            if start < prev or start + length > limit:
                return self._reject(notes, f"{where} overlaps the chunk before it or runs past the data section "
                                           f"(bytes {len(MAGIC)}..{limit})")
            op, rec_len, problem, _ = _record_problem(win, start, limit)
            if problem or op != OP_CHUNK or 9 + rec_len != length:
                found = problem or f"{_a_record(op)} of {9 + rec_len} bytes"
                return self._reject(notes, f"{where} finds {found} there, not that chunk")
            t0, t1, usize, crc, comp, rlen, head = _chunk_head(win(start + 9, 48))
            mine = (t0, t1, usize, comp, rlen)
            theirs = (ci.message_start_time, ci.message_end_time, ci.uncompressed_size, ci.compression,
                      ci.compressed_size)
            if mine != theirs:
                return self._reject(notes, f"{where} says (start time, end time, size, compression, compressed "
                                           f"size) {theirs}, the chunk's header {mine}")
            prev = start + length
            chunks.append((start, start + 9 + head, rlen, usize, comp, False, crc))
            spans.append((int(t0), int(t1)))
            got, problems = self._message_index(win, ci, k, channels)
            notes.extend(problems)
            if got is None or problems:
                walk.append((k, got or [], bool(problems)))
            else:
                parts.extend(got)
        events, evidence = [], []
        for k, listed, damaged in walk:  # no (intact) message index: the chunk's own records say what it holds
            start, data_off, rlen, usize, comp, _, crc = chunks[k]
            f.seek(data_off)
            buf, problem, note = _chunk_records(comp, f.read(rlen), usize, crc, f"{self.path}: chunk at byte {start}")
            if note:
                notes.append(note)
            if buf is None:
                ev = {"kind": "corrupt", "offset": start, "length": data_off - start + rlen, "reason": problem,
                      "time_range": spans[k], "lost": {}, "evidence": bool(listed), "partial": damaged}
                events.append(ev)
                evidence.extend((ev, np.stack([p[0], p[1]], 1)) for p in listed)  # what its intact indexes list
                continue
            rows: list[tuple] = []
            _walk_chunk(buf, k, rows, schemas, channels)
            arr = np.asarray(rows, np.int64).reshape(-1, 5)
            parts.append(tuple(arr[:, i] for i in range(5)))
        cat = [np.concatenate([p[i] for p in parts]) if parts else _EMPTY for i in range(5)]
        cids, counts = np.unique(cat[0], return_counts=True)
        got_by = dict(zip(cids.tolist(), counts.tolist()))
        undeclared = sorted(set(got_by) - set(channels))
        if undeclared:
            return self._reject(notes, f"the chunks hold messages on channels {undeclared}, which the summary does "
                                       f"not declare")
        st = summary.statistics
        if st is not None:
            want = {int(c): int(n) for c, n in st.channel_message_counts.items() if n}
            n = len(cat[0])
            if want:
                ok = all(v <= want.get(c, 0) for c, v in got_by.items()) and (bool(events) or got_by == want)
            else:
                ok = n <= st.message_count and (bool(events) or n == st.message_count)
            if not ok:
                listing = _by_count({self._topic_in(channels, c): v for c, v in got_by.items()})
                return self._reject(notes, f"the message indexes list {n} messages ({listing}), the summary's "
                                           f"statistics {st.message_count}")
        self.profile, self.library = self._read_header(win, notes)
        self.schemas, self.channels = schemas, channels
        self._set_chunks(chunks)
        self._set_messages(*cat)
        self._notes.extend(notes)
        self._events.extend(events)
        self._evidence.extend(evidence)
        self.has_summary = True
        self._walked = bool(walk)
        return True

    @staticmethod
    def _topic_in(channels: dict, cid: int) -> str:
        return channels[cid].topic if cid in channels else f"<channel {cid}>"

    def _message_index(self, win: _Window, ci, k: int, channels: dict) -> tuple[list | None, list[str]]:
        """The MessageIndex records of chunk ``k`` as ``(channel, log_time, chunk, offset, length)`` arrays, each
        record checked (opcode, channel, length, entries inside the chunk); None when the chunk has none.

        Returns ``(parts, problems)``: the records that pass, and a sentence for each one that does not.
        """
        offsets = ci.message_index_offsets
        if not offsets or not ci.message_index_length:
            return None, []
        start = int(ci.chunk_start_offset)
        a = start + int(ci.chunk_length)
        b = a + int(ci.message_index_length)
        buf = win(a, b - a)
        if len(buf) < b - a:
            return None, [f"the message index of the chunk at byte {start} (bytes {a}..{b}) runs past the end of "
                          f"the file"]
        t0, t1, usize = int(ci.message_start_time), int(ci.message_end_time), int(ci.uncompressed_size)
        parts, problems = [], []
        for cid, off in sorted(offsets.items()):
            name = (f"the MessageIndex record of channel {cid} ({self._topic_in(channels, cid)}) for the chunk at "
                    f"byte {start}, at byte {off}")
            rel = int(off) - a
            if rel < 0 or rel + 15 > len(buf):
                problems.append(f"{name}, lies outside the chunk's message index (bytes {a}..{b})")
                continue
            op, length = _REC.unpack_from(buf, rel)
            rcid, nbytes = struct.unpack_from("<HI", buf, rel + 9)
            if op != OP_MESSAGE_INDEX:
                problems.append(f"{name}, has opcode {op:#04x}, not {OP_MESSAGE_INDEX:#04x} (MessageIndex)")
                continue
            if rcid != cid:
                problems.append(f"{name}, is for channel {rcid}")
                continue
            if nbytes != length - 6 or nbytes % 16 or rel + 9 + length > len(buf):
                problems.append(f"{name}, declares {length} bytes holding {nbytes} bytes of 16-byte entries (the "
                                f"message index ends at byte {b})")
                continue
            pairs = np.frombuffer(buf, "<u8", count=nbytes // 8, offset=rel + 15).reshape(-1, 2)
            t, o = pairs[:, 0], pairs[:, 1]
            bad = (t < np.uint64(t0)) | (t > np.uint64(t1)) | (o > np.uint64(max(usize - _MIN_MESSAGE, 0)))
            if usize < _MIN_MESSAGE:
                bad[:] = True
            if bad.any():
                i = int(np.argmax(bad))
                problems.append(f"{name}: its entry {i} (log time {int(t[i])}, offset {int(o[i])}) lies outside the "
                                f"chunk (log times {t0}..{t1}, {usize} decompressed bytes)")
                continue
            n = len(t)
            parts.append((np.full(n, cid, np.int64), t.astype(np.int64), np.full(n, k, np.int64), o.astype(np.int64),
                          np.full(n, -1, np.int64)))
        if parts and not problems:
            offs = np.sort(np.concatenate([p[3] for p in parts]))
            close = np.flatnonzero(np.diff(offs) < _MIN_MESSAGE)
            if len(close):
                i = int(close[0])
                problems.append(f"the MessageIndex records of the chunk at byte {start} list messages at offsets "
                                f"{int(offs[i])} and {int(offs[i + 1])}, closer than two Message records can be")
        return parts, problems

    def _read_header(self, win: _Window, notes: list[str]) -> tuple[str, str]:
        op, length, problem, _ = _record_problem(win, len(MAGIC), self.size)
        if op != OP_HEADER or problem:
            notes.append(f"the Header record at byte {len(MAGIC)} is damaged ({problem or _op_name(op)}): the "
                         f"profile and library are unknown")
            return "", ""
        rec = win(len(MAGIC) + 9, length)
        profile, off = _read_str(rec, 0)  # the lengths were checked by _record_problem
        library, _ = _read_str(rec, off)
        return profile, library

    def _scan(self, summary) -> None:
        """Read the file record by record (no summary, no message indexes, damaged or truncated).

        Each record is checked before it is trusted (:func:`_record_problem`); one that fails is skipped to the next
        plausible record (:func:`_resync`), unless nothing plausible follows in a file without a footer: that is
        the cut of a truncated file. A MessageIndex record that lists exactly the messages of the chunk before it
        is that chunk's; any other one lists messages of a chunk that was lost or moved, which count as lost when
        nothing read them (by channel and log time, see :meth:`_count_evidence`).
        """
        f = self._fh()
        win = _Window(f)
        complete = self._tail["complete"]
        end = self.size - len(MAGIC) if complete else self.size
        if summary is not None:  # a summary that parsed: channels declared only in a corrupt chunk stay known
            self.schemas = {i: SchemaInfo(i, s.name, s.encoding, bytes(s.data)) for i, s in summary.schemas.items()}
            self.channels = {i: ChannelInfo(i, c.topic, c.message_encoding, c.schema_id, dict(c.metadata))
                             for i, c in summary.channels.items()}
        messages = summary is None or not summary.chunk_indexes
        summary_start = self._tail["summary_start"]
        rows: list[tuple] = []
        chunks: list[tuple] = []
        cut = None
        data_end = footer = False
        good: dict[int, np.ndarray] | None = None  # channel -> (log time, offset) of the last chunk read whole
        open_ev: dict | None = None  # the last damage that no chunk read whole has followed yet
        last = "the file's magic"
        suspect: list[tuple[int, dict]] = []  # top-level messages read after a skip, with that skip
        pos = len(MAGIC)
        while pos < end:
            op, length, problem, beyond = _record_problem(win, pos, end)
            if op == OP_MESSAGE and not problem and not (messages and not chunks):
                problem = ("a Message record outside any chunk, in a file whose messages are in chunks (a damaged "
                           "record: a flipped opcode makes one of any record)")
            if problem:
                # a Chunk whose header fields agree but that runs past the end of a file without a footer is the cut
                # (its compressed bytes may hold raw records a resynchronisation would take for the file's own)
                cut_chunk = beyond and op == OP_CHUNK and not complete
                nxt = end if cut_chunk else _resync(win, f, pos + 1, end, messages and not chunks)
                if nxt >= end and not complete:  # nothing plausible follows and no footer: the file was cut here
                    cut = {"offset": pos, "record": _op_name(op) if op >= 0 else "record header",
                           "length": int(length), "op": op, "problem": problem,
                           "recoverable": beyond and op == OP_CHUNK}
                    h = win(pos + 9, _MSG.size)
                    if op == OP_MESSAGE and beyond and len(h) == _MSG.size:
                        cid, _, t, _ = _MSG.unpack_from(h, 0)
                        cut["message"] = {"cid": int(cid), "log_time": int(t), "length": int(length),
                                          "read": self.size - pos - 9}
                    break
                least = _MIN_MESSAGE if messages and not chunks else _LEAST_CHUNK
                if open_ev is not None and (open_ev["kind"] == "corrupt" or open_ev["evidence"]):
                    open_ev["partial"] = True  # some of its MessageIndex records may be in what is skipped now
                open_ev = {"kind": "skipped", "offset": pos, "end": int(nxt), "reason": f"after {last}: {problem}",
                           "lost": {}, "evidence": False, "index_only": data_end or nxt - pos < least}
                self._events.append(open_ev)
                pos = nxt
                continue
            body = pos + 9
            if op == OP_CHUNK:
                t0, t1, usize, crc, comp, rlen, head = _chunk_head(win(body, 48))
                data_off = body + head
                f.seek(data_off)
                buf, why, note = _chunk_records(comp, f.read(rlen), usize, crc, f"{self.path}: chunk at byte {pos}")
                if note:
                    self._notes.append(note)
                if buf is None:
                    open_ev = {"kind": "corrupt", "offset": pos, "length": 9 + length, "reason": why,
                               "time_range": (int(t0), int(t1)), "lost": {}, "evidence": False}
                    self._events.append(open_ev)
                    good = None
                else:
                    k = len(chunks)
                    chunks.append((pos, data_off, rlen, len(buf), comp, False, crc))
                    n0 = len(rows)
                    _walk_chunk(buf, k, rows, self.schemas, self.channels)
                    arr = np.asarray(rows[n0:], np.int64).reshape(-1, 5)
                    good = {c: _sorted_rows(arr[arr[:, 0] == c][:, [1, 3]]) for c in np.unique(arr[:, 0]).tolist()}
                    open_ev = None
            elif op == OP_MESSAGE_INDEX:
                rec = win(body, length)
                (cid,) = struct.unpack_from("<H", rec, 0)
                pairs = np.frombuffer(rec, "<u8", count=(length - 6) // 8, offset=6).reshape(-1, 2).astype(np.int64)
                listed = np.stack([np.full(len(pairs), cid, np.int64), pairs[:, 0]], 1)
                mine = good.get(cid, _NO_ROWS) if good is not None else None
                if mine is not None and np.array_equal(_sorted_rows(pairs), mine):
                    if open_ev is not None and open_ev["kind"] == "skipped":
                        open_ev["index_only"] = True  # the skipped bytes lay among this chunk's index records
                elif open_ev is not None:  # the index of a chunk that could not be read: what it held
                    self._evidence.append((open_ev, listed))
                    open_ev["evidence"] = True
                elif mine is not None and _rows_in(pairs, mine).any():
                    self._notes.append(f"the MessageIndex record at byte {pos} (channel {cid}) is damaged: it does "
                                       f"not list exactly the messages the chunk before it holds on that channel")
                else:  # none of this chunk's, or no chunk before it: another chunk's index, out of place
                    self._evidence.append((None, listed))
                    self._notes.append(f"the MessageIndex record at byte {pos} (channel {cid}) "
                                       + ("lists none of the messages of the chunk before it" if mine is not None
                                          else "follows no chunk") + " (records out of order)")
            elif op == OP_MESSAGE:
                cid, _, log_time, _ = _MSG.unpack_from(win(body, _MSG.size), 0)
                rows.append((cid, log_time, -1, pos, length))
                if open_ev is not None:  # found by resynchronising: maybe the inside of a damaged chunk
                    suspect.append((len(rows) - 1, open_ev))
            elif op in (OP_SCHEMA, OP_CHANNEL) and (data_end or 0 < summary_start <= pos):
                pass  # the summary's copies: used (above) only when the summary passed its checks
            elif op in (OP_SCHEMA, OP_CHANNEL, OP_HEADER):
                rec = win(body, length)  # the field lengths were checked by _record_problem
                if op == OP_SCHEMA:
                    s = _parse_schema(rec)
                    self.schemas.setdefault(s.id, s)
                elif op == OP_CHANNEL:
                    c = _parse_channel(rec)
                    self.channels.setdefault(c.id, c)
                else:
                    self.profile, off = _read_str(rec, 0)
                    self.library, _ = _read_str(rec, off)
            elif op == OP_DATA_END:
                data_end = True  # the summary follows; its records are read too (cheap, and out-of-order safe)
            elif op == OP_FOOTER:
                if body + length == end:
                    footer = True
                    break
                self._notes.append(f"a Footer record at byte {pos}, before the end of the file (records out of "
                                   f"order)")
            last = f"the {_op_name(op)} record at byte {pos}"
            pos = body + length
        if footer and not complete:
            self._notes.append("the file ends with its Footer record but without the closing magic")
            complete = self._tail["complete"] = True
        if cut is not None and cut["recoverable"]:
            self._recover_chunk(f, cut, rows, chunks)
        self._set_chunks(chunks)
        arr = np.asarray(rows, dtype=np.int64).reshape(-1, 5)
        if chunks and suspect:  # a chunked file holds no Message outside chunks: these were inside a damaged one
            drop = np.array([i for i, _ in suspect], np.int64)
            for i, ev in suspect:
                self._evidence.append((ev, arr[i: i + 1, :2].copy()))
                ev["evidence"] = True
            arr = np.delete(arr, drop, axis=0)
        known = np.isin(arr[:, 0], np.array(sorted(self.channels), np.int64))
        if not known.all():  # a channel declared only in a chunk that was lost
            cids, n = np.unique(arr[~known, 0], return_counts=True)
            self._dropped = dict(zip(cids.tolist(), n.tolist()))
            self._evidence.append((None, arr[~known, :2].copy()))
            arr = arr[known]
        self._set_messages(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4])
        if not complete:
            self.truncation = self._truncation_report(cut, data_end)

    def _recover_chunk(self, f, cut: dict, rows: list, chunks: list) -> None:
        """Keep the complete messages of a chunk whose bytes end early; note the message the cut went through."""
        pos = cut["offset"]
        f.seek(pos + 9)
        head = f.read(_CHUNK_HEAD.size + 4)
        if len(head) < _CHUNK_HEAD.size + 4:
            return
        t0, t1, usize, _ = _CHUNK_HEAD.unpack_from(head, 0)
        cut.update(t0=int(t0), t1=int(t1), usize=int(usize), recovered=0, nbytes=0)
        (clen,) = struct.unpack_from("<I", head, _CHUNK_HEAD.size)
        comp = f.read(clen).decode("utf-8", "replace")
        if len(f.read(8)) < 8:
            return
        data_off = pos + 9 + _CHUNK_HEAD.size + 4 + clen + 8
        avail = max(0, self.size - data_off)
        buf = _decompress(comp, f.read(avail), usize, True, f"{self.path}: cut chunk at byte {pos}")
        k = len(chunks)
        n, parsed = _walk_chunk(buf, k, rows, self.schemas, self.channels)
        chunks.append((pos, data_off, avail, int(usize), comp, True, 0))
        cut.update(recovered=n, nbytes=len(buf), parsed=parsed, chunk_id=k)
        rest = len(buf) - parsed
        if rest >= _MIN_MESSAGE and buf[parsed] == OP_MESSAGE:
            _, length = _REC.unpack_from(buf, parsed)
            cid, _, t, _ = _MSG.unpack_from(buf, parsed + 9)
            cut["message"] = {"cid": int(cid), "log_time": int(t), "length": int(length), "read": rest - 9}

    def _truncation_report(self, cut: dict | None, data_end: bool) -> TruncationReport:
        counts = len(self._msg_channel_tmp)
        rep = TruncationReport(file_size=self.size, intact_bytes=self.size if cut is None else cut["offset"],
                               messages_recovered=counts, path=str(self.path), data_complete=data_end)
        if cut is None:
            return rep
        rep.cut_record, rep.cut_record_length, rep.problem = cut["record"], cut["length"], cut.get("problem", "")
        msg = cut.get("message")
        if msg is not None:
            topic = self._topic(msg["cid"])
            rep.cut_message = {"topic": topic, "log_time": msg["log_time"], "length": msg["length"],
                               "read": max(0, msg["read"])}
            rep.lost_certain = {topic: 1}
        if cut.get("op") == OP_MESSAGE or msg is not None:
            rep.lost_min = 1
        rep.lost_estimate, rep.lost_by_topic = rep.lost_min, dict(rep.lost_certain)
        if "t0" in cut:
            rep.chunk_time_range = (cut["t0"], cut["t1"])
            rep.chunk_uncompressed_size = cut["usize"]
            rep.chunk_recovered_bytes = cut.get("nbytes", 0)
            rep.recovered_from_cut = cut.get("recovered", 0)
            if cut.get("parsed", 0) < cut["usize"]:
                rep.lost_min = 1
                in_cut = self._msg_chunk_tmp == cut.get("chunk_id", -2)
                last = int(self._msg_log_tmp[in_cut].max()) if in_cut.any() else cut["t0"]
                rep.lost_time_range = (last, cut["t1"])
                span = max(0, cut["t1"] - last)
                seen = float(max(1, last - int(self._msg_log_tmp.min()))) if len(self._msg_log_tmp) else 1.0
                by_topic: dict[str, float] = {}
                cids, n_by = np.unique(self._msg_channel_tmp, return_counts=True)
                for cid, n in zip(cids.tolist(), n_by.tolist()):  # each topic's mean rate over the span read
                    topic = self._topic(cid)
                    by_topic[topic] = by_topic.get(topic, 0.0) + n * span / seen
                for topic, n in rep.lost_certain.items():  # the cut message is lost for certain
                    by_topic[topic] = max(by_topic.get(topic, 0.0), float(n))
                rep.lost_by_topic = {t: int(round(v)) for t, v in by_topic.items() if round(v) > 0}
                rep.lost_estimate = max(rep.lost_min, sum(rep.lost_by_topic.values()))
        return rep

    def _damage_report(self) -> DamageReport | None:
        """Damaged index records, corrupt chunks and skipped bytes, with the messages they cost per topic."""
        if not (self._notes or self._events or self._dropped):
            return None
        cids, n_by = np.unique(self._msg_channel_tmp, return_counts=True)
        got = dict(zip(cids.tolist(), n_by.tolist()))
        counted = self._count_evidence()  # what surviving indexes list and nobody read, by (channel, log time)
        want = {int(c): int(n) for c, n in ((self.statistics or {}).get("channel_message_counts") or {}).items()}
        how = ""
        if want and self._tail["complete"] and set(got) <= set(want) and all(got[c] <= want[c] for c in got):
            lost = {c: n - got.get(c, 0) for c, n in want.items() if n > got.get(c, 0)}
            how = "statistics"
        else:
            lost = counted
            how = "message indexes" if any(lost.values()) else ""
        unknown = how != "statistics" and any((not ev["evidence"] or ev.get("partial")) and not ev.get("index_only")
                                              for ev in self._events)

        def by_topic(d: dict) -> dict[str, int]:
            out: dict[str, int] = {}
            for c, n in d.items():
                if n:
                    out[self._topic(c)] = out.get(self._topic(c), 0) + int(n)
            return out

        notes = list(self._notes)
        corrupt = [{"offset": ev["offset"], "length": ev["length"], "reason": ev["reason"],
                    "time_range": list(ev["time_range"]), "lost_by_topic": by_topic(ev["lost"])}
                   for ev in self._events if ev["kind"] == "corrupt"]
        skipped = [{"offset": ev["offset"], "end": ev["end"], "reason": ev["reason"],
                    "lost_by_topic": by_topic(ev["lost"]), "index_only": bool(ev["index_only"] and not ev["evidence"])}
                   for ev in self._events if ev["kind"] == "skipped"]
        return DamageReport(path=str(self.path), file_size=self.size, complete=bool(self._tail["complete"]),
                            index=notes, corrupt_chunks=corrupt, skipped=skipped,
                            unknown_channels={str(c): int(n) for c, n in sorted(self._dropped.items())},
                            messages_read=len(self._msg_channel_tmp), lost_by_topic=by_topic(lost), lost_how=how,
                            lost_unknown=unknown)

    def _count_evidence(self) -> dict[int, int]:
        """Messages that surviving MessageIndex records (or records found outside chunks) list and that were not
        read, per channel, each counted once whatever the order of the records; each damage gets its share in its
        ``lost``. Identity is (channel, log time): a misplaced index record counts wherever it lies."""
        if not self._evidence:
            return {}
        rows = np.concatenate([r for _, r in self._evidence]).reshape(-1, 2)
        owner = np.concatenate([np.full(len(r), i, np.int64) for i, (_, r) in enumerate(self._evidence)])
        read = np.stack([self._msg_channel_tmp, self._msg_log_tmp], 1)
        keep = ~_rows_in(rows, read)
        rows, owner = rows[keep], owner[keep]
        if not len(rows):
            return {}
        _, first = np.unique(rows, axis=0, return_index=True)  # each lost message once
        rows, owner = rows[first], owner[first]
        total: dict[int, int] = {}
        for i, cid in zip(owner.tolist(), rows[:, 0].tolist()):
            total[cid] = total.get(cid, 0) + 1
            ev = self._evidence[i][0]
            if ev is not None:
                ev["lost"][cid] = ev["lost"].get(cid, 0) + 1
        for ev in self._events:  # a chunk's start and end times are those of messages in it: both must be counted
            span = ev.get("time_range")
            if span is not None and ev["evidence"]:
                times = rows[np.array([self._evidence[i][0] is ev for i in owner.tolist()], bool), 1]
                if not len(times) or times.min() > span[0] or times.max() < span[1]:
                    ev["partial"] = True
        return total

    def _set_chunks(self, chunks: Sequence[tuple]) -> None:
        self.chunk_start = np.array([c[0] for c in chunks], np.int64)
        self.chunk_data_offset = np.array([c[1] for c in chunks], np.int64)
        self.chunk_data_length = np.array([c[2] for c in chunks], np.int64)
        self.chunk_uncompressed_size = np.array([c[3] for c in chunks], np.int64)
        self.chunk_compression = np.array([c[4] for c in chunks], dtype="<U16")
        self.chunk_partial = np.array([c[5] for c in chunks], bool)
        self.chunk_crc = np.array([c[6] for c in chunks], np.int64)

    def _set_messages(self, channel, log_time, chunk, offset, length) -> None:
        self._msg_channel_tmp = np.asarray(channel, np.int64)
        self._msg_log_tmp = np.asarray(log_time, np.int64)
        self._msg_chunk_tmp = np.asarray(chunk, np.int64)
        self._msg_offset_tmp = np.asarray(offset, np.int64)
        self._msg_length_tmp = np.asarray(length, np.int64)

    def _finish(self) -> None:
        # file order (chunk by chunk, offset within), which is also the cheapest order to read in
        order = np.lexsort((self._msg_offset_tmp, self._msg_chunk_tmp))
        self.msg_channel = self._msg_channel_tmp[order].astype(np.int32)
        self.msg_log_time = self._msg_log_tmp[order]
        self.msg_chunk = self._msg_chunk_tmp[order].astype(np.int32)
        self.msg_offset = self._msg_offset_tmp[order]
        self.msg_length = self._msg_length_tmp[order]
        for name in ("_msg_channel_tmp", "_msg_log_tmp", "_msg_chunk_tmp", "_msg_offset_tmp", "_msg_length_tmp"):
            delattr(self, name)
        self._by_topic: dict[str, np.ndarray] = {}
        topics: dict[str, list[int]] = {}
        for cid, ch in sorted(self.channels.items()):
            topics.setdefault(ch.topic, []).append(cid)
        self.topic_channels = topics
        self._evidence, self._events, self._notes = [], [], []  # build-time scratch (the reports keep what counts)
        if self.damage is not None:
            logger.warning("%s", self.damage)
        if self.truncation is not None:
            logger.warning("%s", self.truncation)

    # ------------------------------------------------------------------------------------------ cache file
    def _cache_path(self, for_write: bool) -> Path | None:
        c = self._cache_setting
        if c is None or c is False:
            return None
        if c == "beside":
            beside = self.path.with_name(self.path.name + INDEX_SUFFIX)
            if not for_write:
                if beside.is_file():
                    return beside
            elif _writable(self.path.parent):
                return beside
            digest = hashlib.sha1(str(self.path.resolve()).encode()).hexdigest()[:16]
            return _default_cache_dir() / f"{self.path.stem}-{digest}{INDEX_SUFFIX}"
        digest = hashlib.sha1(str(self.path.resolve()).encode()).hexdigest()[:16]
        return Path(c) / f"{self.path.stem}-{digest}{INDEX_SUFFIX}"

    def _load_cache(self) -> bool:
        """Use the cache file when it was made for this content and passes its checks; anything else rebuilds."""
        path = self._cache_path(for_write=False)
        if path is None or not path.is_file():
            return False
        try:
            state = self._read_cache(path)
        except _CacheMismatch as e:
            level = logging.WARNING if e.args[1] else logging.INFO
            logger.log(level, "%s: ignoring the index cache %s: %s; indexing the file again", self.path, path,
                       e.args[0])
            return False
        except Exception as e:  # any fault of the cache file means "index the file again", never a failure
            logger.warning("%s: ignoring the index cache %s, which cannot be used (%s: %s); indexing the file again",
                           self.path, path, type(e).__name__, e)
            return False
        for key, value in state.items():
            setattr(self, key, value)
        return True

    def _read_cache(self, path: Path) -> dict:
        """The index state stored in ``path``, checked against this file; raises on any mismatch or fault."""
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            if meta.get("version") != _INDEX_VERSION:
                raise _CacheMismatch(f"it has format version {meta.get('version')}, this reader writes "
                                     f"{_INDEX_VERSION}", False)
            if meta.get("key") != self.content_key:
                same = meta.get("size") == self.size
                what = ("a file of the same size" + (" and modification time" if meta.get("mtime_ns") ==
                                                    self.mtime_ns else "") + " with other content"
                        if same else f"a file of {meta.get('size')} bytes, this one has {self.size}")
                raise _CacheMismatch(f"it was made for {what}", same)
            arrays = {k: z[k] for k in z.files if k != "meta"}
        s: dict = {"profile": str(meta["profile"]), "library": str(meta["library"]),
                   "has_summary": bool(meta["has_summary"]), "statistics": meta.get("statistics")}
        s["schemas"] = {int(d["id"]): SchemaInfo(int(d["id"]), d["name"], d["encoding"], base64.b64decode(d["data"]))
                        for d in meta["schemas"]}
        s["channels"] = {int(c["id"]): ChannelInfo(int(c["id"]), c["topic"], c["message_encoding"],
                                                   int(c["schema_id"]), dict(c["metadata"])) for c in meta["channels"]}
        s["truncation"] = s["damage"] = None
        if meta.get("truncation") is not None:
            t = dict(meta["truncation"])
            for key in ("chunk_time_range", "lost_time_range"):
                if t.get(key) is not None:
                    t[key] = tuple(t[key])
            s["truncation"] = TruncationReport(**t)
        if meta.get("damage") is not None:
            s["damage"] = DamageReport(**meta["damage"])
        self._check_cached(arrays, s["channels"])
        for key in ("chunk_start", "chunk_data_offset", "chunk_data_length", "chunk_uncompressed_size",
                    "chunk_compression", "chunk_partial", "chunk_crc"):
            s[key] = arrays[key]
        for key, tmp in (("msg_channel", "_msg_channel_tmp"), ("msg_log_time", "_msg_log_tmp"),
                         ("msg_chunk", "_msg_chunk_tmp"), ("msg_offset", "_msg_offset_tmp"),
                         ("msg_length", "_msg_length_tmp")):
            s[tmp] = arrays[key].astype(np.int64)
        extra: dict[str, dict[str, np.ndarray]] = {}
        for key, arr in arrays.items():
            if key.startswith("x:"):
                name, _, sub = key[2:].rpartition(":")
                extra.setdefault(name, {})[sub] = arr
        s["_extra"] = extra
        return s

    def _check_cached(self, a: dict, channels: dict) -> None:
        """Raise ValueError unless the cached arrays describe messages that can exist in this file."""
        chunk_keys = ("chunk_start", "chunk_data_offset", "chunk_data_length", "chunk_uncompressed_size",
                      "chunk_compression", "chunk_partial", "chunk_crc")
        msg_keys = ("msg_channel", "msg_log_time", "msg_chunk", "msg_offset", "msg_length")
        missing = [k for k in chunk_keys + msg_keys if k not in a]
        if missing:
            raise ValueError(f"arrays {missing} are missing")
        nc, nm = len(a["chunk_start"]), len(a["msg_channel"])
        for k in chunk_keys + msg_keys:
            want = nc if k.startswith("chunk_") else nm
            if a[k].shape != (want,):
                raise ValueError(f"array {k} has shape {a[k].shape}, expected ({want},)")
            if k not in ("chunk_compression", "chunk_partial") and a[k].dtype.kind not in "iu":
                raise ValueError(f"array {k} has dtype {a[k].dtype}, expected integers")
        if not set(np.unique(a["chunk_compression"]).tolist()) <= {"", "zstd", "lz4"}:
            raise ValueError(f"unknown chunk compressions {sorted(set(a['chunk_compression'].tolist()))}")
        ends = a["chunk_data_offset"] + a["chunk_data_length"]
        if nc and (a["chunk_start"].min() < len(MAGIC) or a["chunk_data_offset"].min() < len(MAGIC)
                   or ends.max() > self.size):
            raise ValueError(f"chunks lie outside the file's {self.size} bytes")
        chunk, off = a["msg_chunk"].astype(np.int64), a["msg_offset"].astype(np.int64)
        if nm and (chunk.min() < -1 or chunk.max() >= nc):
            raise ValueError(f"messages point at chunks outside 0..{nc - 1}")
        inside = chunk >= 0
        if (off[inside] < 0).any() or (off[inside] + _MIN_MESSAGE > a["chunk_uncompressed_size"][chunk[inside]]).any():
            raise ValueError("messages lie outside their chunks")
        out = ~inside
        if (off[out] < len(MAGIC)).any() or (off[out] + 9 + a["msg_length"][out] > self.size).any():
            raise ValueError(f"messages lie outside the file's {self.size} bytes")
        if not np.isin(a["msg_channel"], np.array(sorted(channels), np.int64)).all():
            raise ValueError("messages are on channels the cache does not declare")

    def _save_cache(self) -> None:
        path = None if self._no_save else self._cache_path(for_write=True)
        if path is None:
            return
        meta = {
            "version": _INDEX_VERSION, "key": self.content_key, "size": self.size, "mtime_ns": self.mtime_ns,
            "profile": self.profile, "library": self.library, "has_summary": self.has_summary,
            "statistics": self.statistics,
            "schemas": [{"id": s.id, "name": s.name, "encoding": s.encoding,
                         "data": base64.b64encode(s.data).decode()} for s in self.schemas.values()],
            "channels": [asdict(c) for c in self.channels.values()],
            "truncation": None if self.truncation is None else asdict(self.truncation),
            "damage": None if self.damage is None else asdict(self.damage),
        }
        have = hasattr(self, "msg_channel")
        arrays = {
            "chunk_start": self.chunk_start, "chunk_data_offset": self.chunk_data_offset,
            "chunk_data_length": self.chunk_data_length, "chunk_uncompressed_size": self.chunk_uncompressed_size,
            "chunk_compression": self.chunk_compression, "chunk_partial": self.chunk_partial,
            "chunk_crc": self.chunk_crc,
            "msg_channel": self.msg_channel if have else self._msg_channel_tmp,
            "msg_log_time": self.msg_log_time if have else self._msg_log_tmp,
            "msg_chunk": self.msg_chunk if have else self._msg_chunk_tmp,
            "msg_offset": self.msg_offset if have else self._msg_offset_tmp,
            "msg_length": self.msg_length if have else self._msg_length_tmp,
        }
        for name, sub in self._extra.items():
            for k, v in sub.items():
                arrays[f"x:{name}:{k}"] = v
        try:
            buf = io.BytesIO()
            np.savez(buf, meta=np.array(json.dumps(meta)), **arrays)
            with atomic_open(path, "wb") as fh:
                fh.write(buf.getvalue())
        except OSError as e:
            logger.warning("%s: could not write the index cache %s (%s); the file will be indexed again next time",
                           self.path, path, e)

    def cache_get(self, name: str) -> dict[str, np.ndarray] | None:
        """Arrays stored under ``name`` with :meth:`cache_put` (from this process or the cache file), or None."""
        return self._extra.get(name)

    def cache_put(self, name: str, arrays: dict[str, np.ndarray]) -> None:
        """Keep derived per-file arrays (no ``:`` in ``name``) in memory and in the cache file (when enabled)."""
        self.cache_put_many({name: arrays})

    def cache_put_many(self, entries: dict[str, dict[str, np.ndarray]]) -> None:
        """:meth:`cache_put` for several names, writing the cache file once."""
        for name, arrays in entries.items():
            if ":" in name:
                raise ValueError(f"McapIndex.cache_put: name {name!r} must not contain ':'")
            self._extra[name] = {k: np.asarray(v) for k, v in arrays.items()}
        self._save_cache()

    # ------------------------------------------------------------------------------------------ access
    def _fh(self):
        if self._file is None or self._pid != os.getpid():  # DataLoader workers: one handle per process
            self._file = open(self.path, "rb")  # noqa: SIM115 (kept open for random access; closed in close())
            self._pid = os.getpid()
            self._chunks_lru.clear()
            self._lru_bytes = 0
        return self._file

    def close(self) -> None:
        """Close the file handle and drop the chunk cache."""
        if self._file is not None:
            self._file.close()
        self._file = None
        self._chunks_lru.clear()
        self._lru_bytes = 0

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.update(_file=None, _pid=None, _chunks_lru=OrderedDict(), _lru_bytes=0)
        return state

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown
            pass

    def chunk_bytes(self, k: int) -> bytes:
        """The decompressed records of chunk ``k`` (LRU-cached), checked against the chunk's CRC."""
        buf = self._chunks_lru.get(k)
        if buf is not None:
            self._chunks_lru.move_to_end(k)
            return buf
        f = self._fh()
        f.seek(int(self.chunk_data_offset[k]))
        data = f.read(int(self.chunk_data_length[k]))
        where = f"{self.path}: chunk at byte {int(self.chunk_start[k])}"
        partial = bool(self.chunk_partial[k])
        buf = _decompress(str(self.chunk_compression[k]), data, int(self.chunk_uncompressed_size[k]), partial, where)
        crc = int(self.chunk_crc[k])
        if not partial and crc and zlib.crc32(buf) != crc:
            raise _CorruptChunk(f"{where} is corrupt: the CRC32 of its records is {zlib.crc32(buf):#010x}, its "
                                f"header says {crc:#010x}")
        self._chunks_lru[k] = buf
        self._lru_bytes += len(buf)
        while self._lru_bytes > self._chunk_cache_bytes and len(self._chunks_lru) > 1:
            _, old = self._chunks_lru.popitem(last=False)
            self._lru_bytes -= len(old)
        return buf

    def _record(self, pos: int) -> tuple[bytes, str]:
        """``(payload, "")`` of message ``pos``, or ``(b"", what is wrong)`` when the file disagrees with the index."""
        k, off = int(self.msg_chunk[pos]), int(self.msg_offset[pos])
        if k < 0:
            f = self._fh()
            f.seek(off)
            head = f.read(_MIN_MESSAGE)
            where = f"byte {off} of the file"
            if len(head) < _MIN_MESSAGE:
                return b"", f"the file ends at byte {self.size}, inside the record indexed at {where}"
        else:
            try:
                buf = self.chunk_bytes(k)
            except _CorruptChunk as e:
                return b"", str(e).removeprefix(f"{self.path}: ")
            where = f"offset {off} of chunk {k} (at byte {int(self.chunk_start[k])})"
            if off < 0 or off + _MIN_MESSAGE > len(buf):
                return b"", f"{where} lies outside the chunk's {len(buf)} decompressed bytes"
            head = buf[off: off + _MIN_MESSAGE]
        op, length = _REC.unpack_from(head, 0)
        if op != OP_MESSAGE or length < _MSG.size:
            return b"", f"the record at {where} is a {_op_name(op)} record, not a Message"
        cid, _, t, _ = _MSG.unpack_from(head, 9)
        want_c, want_t = int(self.msg_channel[pos]), int(self.msg_log_time[pos]) & 0xFFFFFFFFFFFFFFFF
        if cid != want_c or t != want_t:
            return b"", (f"the Message at {where} is on channel {cid} at log time {t}, the index says channel "
                         f"{want_c} at log time {want_t}")
        if k < 0:
            data = f.read(length - _MSG.size)
            if len(data) < length - _MSG.size:
                return b"", f"the Message at {where} runs past the end of the file"
            return data, ""
        if off + 9 + length > len(buf):
            return b"", f"the Message at {where} runs past the end of its chunk"
        return bytes(memoryview(buf)[off + _MIN_MESSAGE: off + 9 + length]), ""

    def read(self, pos: int) -> bytes:
        """The payload of message ``pos`` (an index into the ``msg_*`` arrays).

        The record read must be a Message of the indexed channel and log time, in a chunk whose CRC matches; when it
        is not, the index is rebuilt by a scan (:meth:`_reindex`) and the read retried, or a DataError says why not.
        """
        if self._stale:
            raise DataError(self._stale)
        if self._lost is not None and self._lost[pos]:
            at = int(self._lost_at[pos])
            why = next((c["reason"] for c in (self.damage.corrupt_chunks if self.damage else []) if c["offset"] == at),
                       "it is no valid record any more")
            raise DataError(f"{self.path}: message {pos} ({self._topic(int(self.msg_channel[pos]))} at log time "
                            f"{int(self.msg_log_time[pos])}) is lost: the index put it in the record at byte {at}, and "
                            f"{why}; {self.damage.lost if self.damage else 0} messages are lost in all (see "
                            f"McapIndex.damage)")
        data, problem = self._record(pos)
        if not problem:
            return data
        if self._reindex(pos, problem):
            data, problem = self._record(pos)
            if not problem:
                return data
        if self._lost is not None and self._lost[pos]:
            return self.read(pos)  # raises, naming the damage
        raise DataError(self._stale or f"{self.path}: message {pos}: {problem}")

    def _reindex(self, pos: int, problem: str) -> bool:
        """The index disagrees with the file at message ``pos``: index the file again by a scan that checks every
        chunk, and carry each message of this index over to its place in the new one (same channel and log time):
        positions a dataset holds keep their meaning. Messages the scan does not find (a corrupt chunk) raise a
        DataError when read, naming the damage. The scan's index is cached for the next open. Returns whether
        message ``pos`` survived."""
        source = ("its cache file" if self.loaded_from_cache else
                  "the summary and message indexes" if self.has_summary else "a scan")
        logger.warning("%s: message %d: %s; the index (from %s) does not match the file: scanning it again", self.path,
                       pos, problem, source)
        try:
            fresh = McapIndex(self.path, cache=None, chunk_cache_mb=self._chunk_cache_bytes / 2 ** 20, verify=True)
        except DataError as e:
            self._stale = f"{self.path}: the index (from {source}) does not match the file ({problem}): {e}"
            return False
        new = _match_messages(self.msg_channel, self.msg_log_time, fresh.msg_channel, fresh.msg_log_time)
        found = new >= 0
        chunked = self.msg_chunk >= 0  # where each lost message was: its chunk's offset, or its own
        self._lost_at = np.where(chunked, self.chunk_start[np.where(chunked, self.msg_chunk, 0)] if
                                 len(self.chunk_start) else -1, self.msg_offset)
        take = np.where(found, new, 0)
        self.msg_chunk = np.where(found, fresh.msg_chunk[take], -1).astype(np.int32)
        self.msg_offset = np.where(found, fresh.msg_offset[take], -1)
        self.msg_length = np.where(found, fresh.msg_length[take], -1)
        for name in ("chunk_start", "chunk_data_offset", "chunk_data_length", "chunk_uncompressed_size",
                     "chunk_compression", "chunk_partial", "chunk_crc", "has_summary", "truncation", "damage",
                     "statistics"):
            setattr(self, name, getattr(fresh, name))
        for cid, ch in fresh.channels.items():
            self.channels.setdefault(cid, ch)
        if self.loaded_from_cache:  # derived data from a stale cache cannot be trusted either
            self._extra = {}
        self.loaded_from_cache = False
        self._chunks_lru.clear()
        self._lru_bytes = 0
        lost = int((~found).sum())
        if lost:
            self._lost = ~found
            self._no_save = True  # this index keeps positions that no longer exist: the cache gets the scan's
            fresh._cache_setting = self._cache_setting
            fresh._save_cache()
        else:
            self._save_cache()
        logger.warning("%s: the scan finds %d of the %d indexed messages (%d lost: see the damage above); reading goes "
                       "on with its index", self.path, len(self) - lost, len(self), lost)
        return bool(found[pos])

    def read_many(self, positions: Iterable[int]) -> Iterator[tuple[int, bytes]]:
        """``(pos, payload)`` for each position, read in position order (file order: each chunk decompressed once)."""
        pos = np.unique(np.asarray(list(positions), np.int64))
        for p in pos:
            yield int(p), self.read(int(p))

    def topic_positions(self, topic: str) -> np.ndarray:
        """Positions of the messages of ``topic`` (all its channels), sorted by log time (ties in file order)."""
        got = self._by_topic.get(topic)
        if got is None:
            ids = self.topic_channels.get(topic, [])
            pos = np.flatnonzero(np.isin(self.msg_channel, ids))
            got = pos[np.argsort(self.msg_log_time[pos], kind="stable")]
            self._by_topic[topic] = got
        return got

    def topic_summary(self) -> list[dict]:
        """Per topic: ``topic``, ``schema``, ``schema_encoding``, ``message_encoding``, ``count``, ``first`` /
        ``last`` log time (ns) and ``rate_hz`` ((count - 1) / span, 0 for fewer than 2 messages)."""
        out = []
        for topic, ids in sorted(self.topic_channels.items()):
            pos = self.topic_positions(topic)
            t = self.msg_log_time[pos]
            ch = self.channels[ids[0]]
            schema = self.schemas.get(ch.schema_id)
            span = (int(t[-1]) - int(t[0])) if len(t) else 0
            out.append({
                "topic": topic, "schema": schema.name if schema else "", "schema_encoding": schema.encoding
                if schema else "", "message_encoding": ch.message_encoding, "count": int(len(t)),
                "first": int(t[0]) if len(t) else None, "last": int(t[-1]) if len(t) else None,
                "rate_hz": (len(t) - 1) / (span * 1e-9) if span > 0 else 0.0, "channels": len(ids),
            })
        return out

    def schema_of(self, pos_or_channel: int, is_channel: bool = False) -> tuple[SchemaInfo | None, ChannelInfo]:
        """The schema and channel of message ``pos`` (or of channel id ``pos_or_channel``)."""
        cid = int(pos_or_channel) if is_channel else int(self.msg_channel[pos_or_channel])
        ch = self.channels[cid]
        return self.schemas.get(ch.schema_id), ch

    def __len__(self) -> int:
        return len(self.msg_channel)

    def __repr__(self) -> str:
        state = "summary" if self.has_summary else ("truncated" if self.truncation else "scanned")
        if self.damage is not None:
            state += ", damaged"
        return (f"McapIndex({self.path}, {len(self)} messages, {len(self.topic_channels)} topics, "
                f"{len(self.chunk_start)} chunks, {state})")
