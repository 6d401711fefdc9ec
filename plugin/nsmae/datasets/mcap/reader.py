"""Random access to the messages of one MCAP file: an index of every message, built from the summary, and recovery.

An MCAP file (https://mcap.dev/spec) is a sequence of records; messages usually sit in compressed Chunk records
(zstd or lz4), each followed by MessageIndex records (per channel: log time and offset of each message in the
decompressed chunk), and the file ends with a summary section (schemas, channels, statistics, one ChunkIndex per
chunk) and a footer pointing at it. :class:`McapIndex` turns this into a flat table of every message (channel,
log time, chunk, offset in the decompressed chunk), so that message ``k`` of a topic is read by decompressing one
chunk (kept in a small LRU cache) instead of scanning the file:

- a file with an intact summary is indexed from its summary (read with the ``mcap`` library's
  :func:`mcap.reader.make_reader` / ``get_summary``) and the MessageIndex records that follow each chunk; no chunk
  is decompressed;
- a file without a summary (a recorder that did not finish), without message indexes, or truncated is scanned once,
  record by record, and the index is cached beside it (``<file>.nsmae-index.npz``, NumPy arrays and a JSON header,
  loaded with ``allow_pickle=False``; where that folder is read-only, under ``$NSMAE_CACHE_DIR`` or
  ``~/.cache/nsmae/mcap-index``). The cache is keyed on the file's size and modification time.

Truncation. A scan reads every intact record; a chunk cut short is decompressed as far as its bytes go (zstd and
lz4 both stream), and the complete messages in that prefix are kept. :class:`TruncationReport` says where the file
was cut (byte offset, the record, the chunk's log-time range), how many messages were recovered from the cut chunk,
that at least one was lost, and an estimate of how many (each topic's rate over the lost log-time span). The scan
never reads past the end of the file and every step advances, so it cannot hang on a corrupt length.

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
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from nsmae.errors import DataError
from nsmae.fileio import atomic_open

__all__ = ["McapIndex", "SchemaInfo", "ChannelInfo", "TruncationReport", "MAGIC", "INDEX_SUFFIX"]

logger = logging.getLogger(__name__)

MAGIC = b"\x89MCAP0\r\n"
INDEX_SUFFIX = ".nsmae-index.npz"
_INDEX_VERSION = 1

# Record opcodes of the MCAP specification.
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_DATA_END = 0x07, 0x08, 0x0F
_OP_NAMES = {0x01: "Header", 0x02: "Footer", 0x03: "Schema", 0x04: "Channel", 0x05: "Message", 0x06: "Chunk",
             0x07: "MessageIndex", 0x08: "ChunkIndex", 0x09: "Attachment", 0x0A: "AttachmentIndex",
             0x0B: "Statistics", 0x0C: "Metadata", 0x0D: "MetadataIndex", 0x0E: "SummaryOffset", 0x0F: "DataEnd"}
_REC = struct.Struct("<BQ")  # opcode, record length
_MSG = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # message_start_time, message_end_time, uncompressed_size, uncompressed_crc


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


@dataclass
class TruncationReport:
    """Where an MCAP file ends early and what was lost (:class:`McapIndex.truncation`).

    Attributes:
        file_size: bytes on disk.
        intact_bytes: offset of the first record that is incomplete (everything before it was read).
        cut_record: name of that record (``Chunk``, ``Message``, ...), or ``""`` when the file ends at a record
            boundary without a footer.
        cut_record_length: the length that record declares.
        chunk_time_range: ``(start, end)`` log times (ns) of the cut chunk, from its header.
        chunk_uncompressed_size: what the cut chunk would decompress to; ``chunk_recovered_bytes``: what did.
        recovered_from_cut: complete messages recovered from the cut chunk.
        messages_recovered: all messages readable in the file.
        lost_min: messages certainly lost (1 when a message was cut, else 0).
        lost_estimate: estimated messages lost from the cut chunk: each topic's mean rate over the log-time span
            read, times the span the cut chunk still had to cover (at least ``lost_min``); ``lost_by_topic`` breaks
            it down. What followed the cut chunk cannot be known (the summary that would count it is lost too).
        lost_time_range: ``(start, end)`` log times (ns) of the lost span.
        summary_lost: the summary section / footer is missing.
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

    def __str__(self) -> str:
        where = (f"{self.path}: truncated at byte {self.intact_bytes} of {self.file_size}"
                 if self.intact_bytes < self.file_size else f"{self.path}: ends after {self.file_size} bytes")
        if not self.cut_record:
            return (f"{where} at a record boundary without a summary or footer; {self.messages_recovered} messages "
                    f"read, none cut (what the recorder had not written yet is unknown)")
        text = f"{where}, inside a {self.cut_record} record (declared {self.cut_record_length} bytes)"
        if self.chunk_time_range is not None:
            t0, t1 = self.chunk_time_range
            text += (f" holding log times {t0 / 1e9:.6f}..{t1 / 1e9:.6f} s; {self.recovered_from_cut} messages "
                     f"recovered from its first {self.chunk_recovered_bytes} of {self.chunk_uncompressed_size} "
                     f"decompressed bytes")
        text += f"; {self.messages_recovered} messages readable in all"
        if self.lost_min:
            text += f"; lost from the cut chunk: at least {self.lost_min} message, about {self.lost_estimate}"
            if self.lost_time_range is not None:
                a, b = self.lost_time_range
                text += f" (log times {a / 1e9:.6f}..{b / 1e9:.6f} s"
                top = sorted(self.lost_by_topic.items(), key=lambda kv: -kv[1])[:4]
                if top:
                    text += ": " + ", ".join(f"{t} ~{n}" for t, n in top)
                text += ")"
        text += "; the summary section is lost, so anything written after the cut is unknown"
        return text


def _read_str(buf, off: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", buf, off)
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
    end, off, meta = off + 4 + n, off + 4, {}
    while off < end:
        k, off = _read_str(body, off)
        v, off = _read_str(body, off)
        meta[k] = v
    return ChannelInfo(int(cid), topic, enc, int(sid), meta)


def _decompress(compression: str, data: bytes, size: int, partial: bool, where: str) -> bytes:
    """The records of a chunk; ``partial``: as much as a cut chunk's bytes give (never raises for the cut)."""
    try:
        if compression == "":
            return bytes(data)
        if compression == "zstd":
            import zstandard

            if partial:
                return zstandard.ZstdDecompressor().decompressobj().decompress(data)
            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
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
        raise DataError(f"{where}: cannot decompress a {compression} chunk: {e}") from e
    raise DataError(f"{where}: unsupported chunk compression {compression!r} (supported: zstd, lz4, none)")


def _walk_chunk(buf: bytes, chunk_id: int, out: list, schemas: dict, channels: dict) -> tuple[int, int]:
    """Append ``(channel, log_time, chunk, offset, length)`` of each complete message of a chunk's records.

    Returns ``(complete_messages, bytes_parsed)``; stops at the first incomplete record.
    """
    off, n, size = 0, 0, len(buf)
    while off + 9 <= size:
        op, length = _REC.unpack_from(buf, off)
        if off + 9 + length > size:
            break
        if op == OP_MESSAGE and length >= _MSG.size:
            cid, _, log_time, _ = _MSG.unpack_from(buf, off + 9)
            out.append((cid, log_time, chunk_id, off, length))
            n += 1
        elif op == OP_SCHEMA:
            s = _parse_schema(memoryview(buf)[off + 9: off + 9 + length])
            schemas.setdefault(s.id, s)
        elif op == OP_CHANNEL:
            c = _parse_channel(memoryview(buf)[off + 9: off + 9 + length])
            channels.setdefault(c.id, c)
        off += 9 + length
    return n, off


def _writable(folder: Path) -> bool:
    """A folder we may add files to: writable for us *and* not marked read-only (root ignores the mode bits)."""
    try:
        return os.access(folder, os.W_OK) and bool(folder.stat().st_mode & 0o222)
    except OSError:
        return False


def _default_cache_dir() -> Path:
    env = os.environ.get("NSMAE_CACHE_DIR")
    return Path(env) / "mcap-index" if env else Path.home() / ".cache" / "nsmae" / "mcap-index"


class McapIndex:
    """Every message of one MCAP file, addressable by position; reads one message by decompressing one chunk.

    Args:
        path: the ``.mcap`` file.
        cache: where to keep the index of a file that had to be scanned (and derived data such as header
            stamps): ``"beside"`` (``<file>.nsmae-index.npz``, falling back to the user cache folder when that
            folder is read-only), a folder path, or None (never written).
        chunk_cache_mb: decompressed chunks kept in memory (LRU, at least the last one).

    Attributes:
        schemas / channels: ``{id: SchemaInfo}`` / ``{id: ChannelInfo}``.
        profile / library: from the Header record.
        has_summary: the index came from an intact summary.
        loaded_from_cache: the index was read from the cache file (no summary read, no scan).
        truncation: a :class:`TruncationReport` when the file ends early, else None.
        msg_channel, msg_log_time: (M,) arrays over all messages (file order), with ``msg_chunk``,
            ``msg_offset`` (offset of the record in the decompressed chunk, or in the file when ``msg_chunk`` is
            -1) and ``msg_length`` (record length, -1 where unknown until read).
    """

    def __init__(self, path: str | os.PathLike, cache: str | os.PathLike | None = "beside",
                 chunk_cache_mb: float = 256.0):
        self.path = Path(path)
        if not self.path.is_file():
            raise DataError(f"MCAP file {self.path} does not exist")
        st = self.path.stat()
        self.size, self.mtime_ns = int(st.st_size), int(st.st_mtime_ns)
        self._cache_setting = cache
        self._chunk_cache_bytes = int(chunk_cache_mb * 2 ** 20)
        self._file = None
        self._pid = None
        self._chunks_lru: OrderedDict[int, bytes] = OrderedDict()
        self._lru_bytes = 0
        self._extra: dict[str, dict[str, np.ndarray]] = {}
        self.schemas: dict[int, SchemaInfo] = {}
        self.channels: dict[int, ChannelInfo] = {}
        self.profile = self.library = ""
        self.has_summary = False
        self.truncation: TruncationReport | None = None
        self.statistics: dict | None = None
        with open(self.path, "rb") as f:
            head = f.read(len(MAGIC))
        if head != MAGIC:
            raise DataError(f"{self.path} is not an MCAP file: it starts with {head!r}, not the MCAP magic {MAGIC!r}")
        self.loaded_from_cache = self._load_cache()
        if not self.loaded_from_cache:
            self._build()
        self._finish()

    # ------------------------------------------------------------------------------------------ building
    def _build(self) -> None:
        if not self._from_summary():
            self._scan()
            self._save_cache()

    def _from_summary(self) -> bool:
        """Index from the summary section and message indexes; False when a scan is needed."""
        from mcap.reader import make_reader

        f = self._fh()
        f.seek(self.size - len(MAGIC))
        if self.size < 2 * len(MAGIC) + 20 or f.read(len(MAGIC)) != MAGIC:
            return False
        try:
            f.seek(0)
            reader = make_reader(f)
            header = reader.get_header()
            summary = reader.get_summary()
        except Exception as e:  # the library raises McapError, struct.error, ...: any of them means "scan"
            logger.info("%s: summary unreadable (%s); scanning the file", self.path, e)
            return False
        if summary is None or not summary.chunk_indexes:
            return False
        self.profile, self.library = header.profile, header.library
        self.schemas = {i: SchemaInfo(i, s.name, s.encoding, bytes(s.data)) for i, s in summary.schemas.items()}
        self.channels = {i: ChannelInfo(i, c.topic, c.message_encoding, c.schema_id, dict(c.metadata))
                         for i, c in summary.channels.items()}
        rows: list[tuple] = []
        chunks = []
        for k, ci in enumerate(sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)):
            data_off = ci.chunk_start_offset + 9 + _CHUNK_HEAD.size + 4 + len(ci.compression.encode()) + 8
            chunks.append((ci.chunk_start_offset, data_off, ci.compressed_size, ci.uncompressed_size,
                           ci.compression, False))
            if ci.message_index_length == 0 or not ci.message_index_offsets:
                return False  # no message indexes: the chunk must be decompressed to be indexed
            f.seek(ci.chunk_start_offset + ci.chunk_length)
            buf = f.read(ci.message_index_length)
            off = 0
            while off + 9 <= len(buf):
                op, length = _REC.unpack_from(buf, off)
                if op == OP_MESSAGE_INDEX:
                    cid, nbytes = struct.unpack_from("<HI", buf, off + 9)
                    pairs = np.frombuffer(buf, dtype="<u8", count=nbytes // 8, offset=off + 15).reshape(-1, 2)
                    rows.append((np.full(len(pairs), cid, np.int64), pairs[:, 0].astype(np.int64),
                                 np.full(len(pairs), k, np.int64), pairs[:, 1].astype(np.int64)))
                off += 9 + length
        stats = summary.statistics
        n = sum(len(r[0]) for r in rows)
        if stats is not None and stats.message_count != n:
            logger.info("%s: the message indexes list %d messages but the statistics %d; scanning the file",
                        self.path, n, stats.message_count)
            return False
        if stats is not None:
            self.statistics = {"message_count": int(stats.message_count),
                               "message_start_time": int(stats.message_start_time),
                               "message_end_time": int(stats.message_end_time),
                               "chunk_count": int(stats.chunk_count)}
        self._set_chunks(chunks)
        cat = [np.concatenate([r[i] for r in rows]) if rows else np.zeros(0, np.int64) for i in range(4)]
        self._set_messages(cat[0], cat[1], cat[2], cat[3], np.full(len(cat[0]), -1, np.int64))
        self.has_summary = True
        return True

    def _scan(self) -> None:
        """Read the file record by record (no summary, no message indexes, or truncated)."""
        f = self._fh()
        size, pos = self.size, len(MAGIC)
        rows: list[tuple] = []
        chunks: list[tuple] = []
        footer = data_end = False
        cut = None
        f.seek(pos)
        while pos < size:
            if size - pos < 9:
                cut = dict(offset=pos, record="record header", length=0)
                break
            op, length = _REC.unpack_from(f.read(9), 0)
            body = pos + 9
            if length > size - body:
                cut = dict(offset=pos, record=_OP_NAMES.get(op, f"opcode {op:#x}"), length=int(length), op=op)
                break
            if op == OP_CHUNK:
                head = f.read(_CHUNK_HEAD.size + 4)
                t0, t1, usize, crc = _CHUNK_HEAD.unpack_from(head, 0)
                (clen,) = struct.unpack_from("<I", head, _CHUNK_HEAD.size)
                comp = f.read(clen).decode("utf-8", "replace")
                (rlen,) = struct.unpack("<Q", f.read(8))
                data_off = body + _CHUNK_HEAD.size + 4 + clen + 8
                data = f.read(rlen)
                where = f"{self.path}: chunk at byte {pos}"
                buf = _decompress(comp, data, usize, False, where)
                if crc and zlib.crc32(buf) != crc:
                    raise DataError(f"{where}: CRC mismatch (the chunk is corrupt: expected {crc:#010x}, got "
                                    f"{zlib.crc32(buf):#010x})")
                k = len(chunks)
                chunks.append((pos, data_off, rlen, usize, comp, False))
                _walk_chunk(buf, k, rows, self.schemas, self.channels)
            elif op == OP_MESSAGE:
                cid, _, log_time, _ = _MSG.unpack(f.read(_MSG.size))
                rows.append((cid, log_time, -1, pos, length))
            elif op in (OP_SCHEMA, OP_CHANNEL, OP_HEADER):
                rec = f.read(length)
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
                data_end = True  # the summary follows: not needed for a scan
                break
            elif op == OP_FOOTER:
                footer = True
                break
            pos = body + length
            f.seek(pos)
        if cut is not None and cut.get("op") == OP_CHUNK:
            self._recover_chunk(f, cut, rows, chunks)
        self._set_chunks(chunks)
        arr = np.asarray(rows, dtype=np.int64).reshape(-1, 5)
        self._set_messages(arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4])
        if cut is not None or not (footer or data_end):
            self.truncation = self._report(cut)

    def _recover_chunk(self, f, cut: dict, rows: list, chunks: list) -> None:
        """Keep the complete messages of a chunk whose bytes end early."""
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
        chunks.append((pos, data_off, avail, int(usize), comp, True))
        cut.update(recovered=n, nbytes=len(buf), parsed=parsed, chunk_id=k)

    def _report(self, cut: dict | None) -> TruncationReport:
        counts = len(self._msg_channel_tmp)
        rep = TruncationReport(file_size=self.size, intact_bytes=self.size if cut is None else cut["offset"],
                               messages_recovered=counts, path=str(self.path))
        if cut is None:
            return rep
        rep.cut_record, rep.cut_record_length = cut["record"], cut["length"]
        if cut.get("op") == OP_MESSAGE:
            rep.lost_min = rep.lost_estimate = 1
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
                cids, counts = np.unique(self._msg_channel_tmp, return_counts=True)
                for cid, n in zip(cids.tolist(), counts.tolist()):  # each topic's mean rate over the span read
                    topic = self.channels[cid].topic if cid in self.channels else str(cid)
                    by_topic[topic] = by_topic.get(topic, 0.0) + n * span / seen
                rep.lost_by_topic = {t: int(round(v)) for t, v in by_topic.items() if round(v) > 0}
                rep.lost_estimate = max(rep.lost_min, int(round(sum(by_topic.values()))))
        return rep

    def _set_chunks(self, chunks: Sequence[tuple]) -> None:
        self.chunk_start = np.array([c[0] for c in chunks], np.int64)
        self.chunk_data_offset = np.array([c[1] for c in chunks], np.int64)
        self.chunk_data_length = np.array([c[2] for c in chunks], np.int64)
        self.chunk_uncompressed_size = np.array([c[3] for c in chunks], np.int64)
        self.chunk_compression = np.array([c[4] for c in chunks], dtype="<U16")
        self.chunk_partial = np.array([c[5] for c in chunks], bool)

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
        path = self._cache_path(for_write=False)
        if path is None or not path.is_file():
            return False
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                if (meta.get("version") != _INDEX_VERSION or meta.get("size") != self.size
                        or meta.get("mtime_ns") != self.mtime_ns):
                    return False
                arrays = {k: z[k] for k in z.files if k != "meta"}
        except (OSError, ValueError, KeyError) as e:
            logger.warning("%s: ignoring an unreadable index cache %s (%s)", self.path, path, e)
            return False
        self.profile, self.library = meta["profile"], meta["library"]
        self.has_summary = bool(meta["has_summary"])
        self.statistics = meta.get("statistics")
        self.schemas = {int(s["id"]): SchemaInfo(int(s["id"]), s["name"], s["encoding"], base64.b64decode(s["data"]))
                        for s in meta["schemas"]}
        self.channels = {int(c["id"]): ChannelInfo(int(c["id"]), c["topic"], c["message_encoding"],
                                                   int(c["schema_id"]), dict(c["metadata"])) for c in meta["channels"]}
        self.truncation = None
        if meta.get("truncation") is not None:
            t = dict(meta["truncation"])
            for key in ("chunk_time_range", "lost_time_range"):
                if t.get(key) is not None:
                    t[key] = tuple(t[key])
            self.truncation = TruncationReport(**t)
        self.chunk_start, self.chunk_data_offset = arrays["chunk_start"], arrays["chunk_data_offset"]
        self.chunk_data_length = arrays["chunk_data_length"]
        self.chunk_uncompressed_size = arrays["chunk_uncompressed_size"]
        self.chunk_compression, self.chunk_partial = arrays["chunk_compression"], arrays["chunk_partial"]
        self._set_messages(arrays["msg_channel"], arrays["msg_log_time"], arrays["msg_chunk"], arrays["msg_offset"],
                           arrays["msg_length"])
        for key, arr in arrays.items():
            if key.startswith("x:"):
                name, _, sub = key[2:].rpartition(":")
                self._extra.setdefault(name, {})[sub] = arr
        return True

    def _save_cache(self) -> None:
        path = self._cache_path(for_write=True)
        if path is None:
            return
        meta = {
            "version": _INDEX_VERSION, "size": self.size, "mtime_ns": self.mtime_ns, "profile": self.profile,
            "library": self.library, "has_summary": self.has_summary, "statistics": self.statistics,
            "schemas": [{"id": s.id, "name": s.name, "encoding": s.encoding,
                         "data": base64.b64encode(s.data).decode()} for s in self.schemas.values()],
            "channels": [asdict(c) for c in self.channels.values()],
            "truncation": None if self.truncation is None else asdict(self.truncation),
        }
        have = hasattr(self, "msg_channel")
        arrays = {
            "chunk_start": self.chunk_start, "chunk_data_offset": self.chunk_data_offset,
            "chunk_data_length": self.chunk_data_length, "chunk_uncompressed_size": self.chunk_uncompressed_size,
            "chunk_compression": self.chunk_compression, "chunk_partial": self.chunk_partial,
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
        """The decompressed records of chunk ``k`` (LRU-cached)."""
        buf = self._chunks_lru.get(k)
        if buf is not None:
            self._chunks_lru.move_to_end(k)
            return buf
        f = self._fh()
        f.seek(int(self.chunk_data_offset[k]))
        data = f.read(int(self.chunk_data_length[k]))
        buf = _decompress(str(self.chunk_compression[k]), data, int(self.chunk_uncompressed_size[k]),
                          bool(self.chunk_partial[k]), f"{self.path}: chunk at byte {int(self.chunk_start[k])}")
        self._chunks_lru[k] = buf
        self._lru_bytes += len(buf)
        while self._lru_bytes > self._chunk_cache_bytes and len(self._chunks_lru) > 1:
            _, old = self._chunks_lru.popitem(last=False)
            self._lru_bytes -= len(old)
        return buf

    def read(self, pos: int) -> bytes:
        """The payload of message ``pos`` (an index into the ``msg_*`` arrays)."""
        k, off = int(self.msg_chunk[pos]), int(self.msg_offset[pos])
        if k < 0:
            f = self._fh()
            f.seek(off)
            rec = f.read(9)
            op, length = _REC.unpack_from(rec, 0)
            body = f.read(length)
        else:
            buf = self.chunk_bytes(k)
            op, length = _REC.unpack_from(buf, off)
            body = memoryview(buf)[off + 9: off + 9 + length]
        if op != OP_MESSAGE or len(body) < _MSG.size:
            raise DataError(f"{self.path}: no message record at the indexed position (chunk {k}, offset {off}): "
                            f"found opcode {op:#x}; the index is stale, delete {self.path.name}{INDEX_SUFFIX}")
        return bytes(body[_MSG.size:])

    def read_many(self, positions: Iterable[int]) -> Iterator[tuple[int, bytes]]:
        """``(pos, payload)`` for each position, read in file order (each chunk decompressed once)."""
        pos = np.unique(np.asarray(list(positions), np.int64))  # msg_* arrays are in file order already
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
        return (f"McapIndex({self.path}, {len(self)} messages, {len(self.topic_channels)} topics, "
                f"{len(self.chunk_start)} chunks, {state})")
