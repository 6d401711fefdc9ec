"""McapIndex under injected faults: a damaged index is no truncation and costs no message, a corrupt chunk is
skipped and its messages counted per topic, a truncated file names what it lost, a stale index cache is rebuilt,
and a fuzz of truncations, byte flips and record swaps never yields a wrong message, an unexpected exception or a
hang. ``NSMAE_FUZZ_EXAMPLES`` sets the fuzz's example count: 40 by default (fixed examples, a few seconds), more
for a long run (random examples, e.g. ``NSMAE_FUZZ_EXAMPLES=5000`` takes about a minute on one core)."""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shutil
import signal
import struct
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.writer import CompressionType, IndexType, Writer

from nsmae.datasets.mcap import McapIndex
from nsmae.datasets.mcap.reader import INDEX_SUFFIX, DamageReport
from nsmae.errors import DataError

REPO = Path(__file__).resolve().parents[3]
LIDAR, IMU, TF = "/lidar/points", "/imu", "/tf"
FUZZ_EXAMPLES = int(os.environ.get("NSMAE_FUZZ_EXAMPLES", "40"))


def write_log(path: Path, n: int = 48, compression=CompressionType.ZSTD, chunk_size: int = 1500,
              summary: bool = True, crcs: bool = True, lidar_bytes: int = 1200, chunking: bool = True,
              sizes: list[int] | None = None, t0: int = 1_000_000, seed: int = 0) -> list[tuple[str, int, bytes]]:
    """A small log: every 4th message a lidar sweep (``lidar_bytes`` random bytes), the others IMU and TF, log
    times 10 ms apart. Returns ``[(topic, log_time, payload)]`` in write order."""
    rng = np.random.default_rng(seed)
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=compression, use_chunking=chunking, enable_crcs=crcs,
                   index_types=IndexType.ALL if summary else IndexType.NONE, use_statistics=summary,
                   repeat_channels=summary, repeat_schemas=summary, use_summary_offsets=summary)
        w.start(profile="", library="nsmae-faults")
        sid = w.register_schema(name="raw", encoding="", data=b"")
        ch = {t: w.register_channel(topic=t, message_encoding="raw", schema_id=sid) for t in (LIDAR, IMU, TF)}
        msgs = []
        for i in range(n):
            topic = LIDAR if i % 4 == 3 else (IMU if i % 2 else TF)
            size = sizes[i] if sizes is not None else (lidar_bytes if topic == LIDAR else int(rng.integers(20, 120)))
            data = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
            t = t0 + 10_000_000 * i
            w.add_message(channel_id=ch[topic], log_time=t, publish_time=t, data=data)
            msgs.append((topic, t, data))
        w.finish()
    return msgs


def records(data: bytes) -> list[tuple[int, int, int]]:
    """``(offset, opcode, length)`` of the top-level records of an intact file."""
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, op, length))
        if op == 0x02:
            break
        pos += 9 + length
    return out


def read_all(ix: McapIndex) -> tuple[list[tuple[str, int, bytes]], list[str]]:
    """Every readable message ``(topic, log_time, payload)`` and the DataError text of each one that is not."""
    got, errors = [], []
    for i in range(len(ix)):
        try:
            got.append((ix.channels[int(ix.msg_channel[i])].topic, int(ix.msg_log_time[i]), ix.read(i)))
        except DataError as e:
            errors.append(str(e))
    return got, errors


def per_topic(ix: McapIndex, chunk: int) -> dict[str, int]:
    """Messages per topic in chunk ``chunk`` of an intact index."""
    cids, n = np.unique(ix.msg_channel[ix.msg_chunk == chunk], return_counts=True)
    return {ix.channels[int(c)].topic: int(k) for c, k in zip(cids, n)}


def flip(data: bytes, start: int, n: int = 16) -> bytes:
    b = bytearray(data)
    for i in range(start, start + n):
        b[i] ^= 0xFF
    return bytes(b)


# ------------------------------------------------------------------------------------------------ damaged index
def test_flipped_message_index_in_the_real_recording_is_damage_not_truncation(ouster_file, tmp_path, caplog):
    """The fault campaign's case: 16 flipped bytes in the first chunk's MessageIndex of the lidar packets."""
    data = ouster_file.read_bytes()
    mi = [r for r in records(data) if r[1] == 0x07]
    lidar_packets = next(r for r in mi if struct.unpack_from("<H", data, r[0] + 9)[0] == 4)
    p = tmp_path / "flipped.mcap"
    p.write_bytes(flip(data, lidar_packets[0]))
    ref, _ = read_all(McapIndex(ouster_file, cache=None))
    caplog.set_level("WARNING")
    for verify in (False, True):  # from the summary (the chunk is re-indexed) and by a scan of every record
        ix = McapIndex(p, cache=None, verify=verify)
        assert ix.truncation is None and isinstance(ix.damage, DamageReport)
        got, errors = read_all(ix)
        assert not errors and sorted(got) == sorted(ref)  # both chunks, the second lidar sweep included
        assert {d["topic"]: d["count"] for d in ix.topic_summary()}["/os1_cloud_node/points"] == 2
        assert ix.damage.lost == 0 and ix.damage.lost_how == "statistics" and not ix.damage.lost_unknown
    summary_ix = McapIndex(p, cache=None)
    assert f"MessageIndex record of channel 4 (/os1_node/lidar_packets) for the chunk at byte 43, at byte " \
           f"{lidar_packets[0]}, has opcode 0xf8" in str(summary_ix.damage)
    assert ix.damage.skipped[0]["offset"] == lidar_packets[0] and ix.damage.skipped[0]["index_only"]
    assert "no message lost" in caplog.text and "truncated" not in caplog.text


def test_damaged_index_in_a_file_whose_summary_is_damaged_too(tmp_path):
    """The scan path: the summary fails its CRC, a MessageIndex record is garbage, the chunk after it is read."""
    p = tmp_path / "a.mcap"
    msgs = write_log(p)
    data = p.read_bytes()
    recs = records(data)
    mi = [r for r in recs if r[1] == 0x07]
    summary_schema = next(r for r in recs if r[1] == 0x03)
    bad = flip(flip(data, mi[2][0]), summary_schema[0] + 12, 1)
    p.write_bytes(bad)
    ix = McapIndex(p, cache=None)
    got, errors = read_all(ix)
    assert not errors and sorted(got) == sorted(msgs) and ix.truncation is None
    text = str(ix.damage)
    assert "fails its CRC" in text and "index records only" in text and "no message lost" in text


def test_message_index_entries_out_of_range_and_no_crc(tmp_path):
    """A file written without CRCs: the MessageIndex entries are checked against the ChunkIndex instead."""
    p = tmp_path / "nocrc.mcap"
    msgs = write_log(p, crcs=False)
    data = bytearray(p.read_bytes())
    first_mi = next(r for r in records(bytes(data)) if r[1] == 0x07 and r[2] > 6)
    struct.pack_into("<Q", data, first_mi[0] + 15 + 8, 10 ** 9)  # the first entry's offset: far outside the chunk
    p.write_bytes(bytes(data))
    ix = McapIndex(p, cache=None)
    got, errors = read_all(ix)
    assert not errors and sorted(got) == sorted(msgs) and ix.has_summary
    assert "offset 1000000000) lies outside the chunk" in str(ix.damage)


# ------------------------------------------------------------------------------------------------ corrupt chunk
def _corrupt_middle_chunk(tmp_path, compression=CompressionType.ZSTD):
    p = tmp_path / "c.mcap"
    msgs = write_log(p, compression=compression)
    clean = McapIndex(p, cache=None)
    k = len(clean.chunk_start) // 2
    truth = per_topic(clean, k)
    lo, n = int(clean.chunk_data_offset[k]), int(clean.chunk_data_length[k])
    p.write_bytes(flip(p.read_bytes(), lo + n // 2, 4))
    return p, msgs, clean, k, truth


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4])
def test_corrupt_chunk_is_skipped_and_its_losses_counted_per_topic(tmp_path, compression):
    p, msgs, clean, k, truth = _corrupt_middle_chunk(tmp_path, compression)
    ix = McapIndex(p, cache=None, verify=True)  # every chunk decompressed and checked at indexing
    got, errors = read_all(ix)
    assert not errors and ix.truncation is None
    lost_here = {(t, lt) for i, (t, lt, _) in enumerate(msgs) if int(clean.msg_chunk[i]) == k}
    assert sorted(got) == sorted(m for m in msgs if (m[0], m[1]) not in lost_here)
    dmg = ix.damage
    assert dmg.lost_by_topic == truth and dmg.lost_how == "statistics" and not dmg.lost_unknown
    c = dmg.corrupt_chunks[0]
    assert c["offset"] == int(clean.chunk_start[k]) and c["lost_by_topic"] == truth
    assert ("CRC mismatch" in c["reason"] or "does not decompress" in c["reason"]) and "skipped" in str(dmg)


def test_corrupt_chunk_found_on_read_keeps_the_other_positions(tmp_path, caplog):
    """Indexed from the summary (no chunk decompressed), the corrupt chunk shows on its first read: the file is
    scanned, the positions of the surviving messages keep their meaning, the lost ones raise a DataError naming
    the chunk, and the scan's index is cached for the next open."""
    p, msgs, clean, k, truth = _corrupt_middle_chunk(tmp_path)
    ix = McapIndex(p, cache=tmp_path / "cache")
    assert ix.has_summary and ix.damage is None and len(ix) == len(msgs)
    caplog.set_level("WARNING")
    got, errors = read_all(ix)
    assert len(errors) == sum(truth.values()) and len(got) == len(msgs) - len(errors)
    assert all(m in msgs for m in got)
    start = int(clean.chunk_start[k])
    assert f"the index put it in the record at byte {start}" in errors[0] and "is lost" in errors[0]
    assert ix.damage.lost_by_topic == truth and "scanning it again" in caplog.text
    again = McapIndex(p, cache=tmp_path / "cache")
    assert again.loaded_from_cache and len(again) == len(got) and again.damage.lost_by_topic == truth
    assert sorted(read_all(again)[0]) == sorted(got)


def test_damaged_chunk_header_is_skipped_to_the_next_record(tmp_path):
    p = tmp_path / "h.mcap"
    write_log(p)
    clean = McapIndex(p, cache=None)
    k = 1
    truth = per_topic(clean, k)
    data = bytearray(p.read_bytes())
    data[int(clean.chunk_start[k]) + 9 + 32] ^= 0x01  # 'zstd' -> '{std'
    p.write_bytes(bytes(data))
    ix = McapIndex(p, cache=None)
    assert not ix.has_summary and ix.truncation is None
    assert "unknown compression b'{std'" in str(ix.damage) and ix.damage.lost_by_topic == truth


# ------------------------------------------------------------------------------------------------ truncation
def test_truncated_file_names_the_lidar_message_it_cut(tmp_path):
    """The last message is a lidar sweep larger than a chunk; the file is cut inside it."""
    p = tmp_path / "t.mcap"
    sizes = [60] * 19 + [40_000]  # message 19 (a lidar sweep) is the last
    msgs = write_log(p, n=20, sizes=sizes, chunk_size=1 << 20)
    data = p.read_bytes()
    last_chunk = [r for r in records(data) if r[1] == 0x06][-1]
    cut = last_chunk[0] + last_chunk[2] // 2
    q = tmp_path / "cut.mcap"
    q.write_bytes(data[:cut])
    ix = McapIndex(q, cache=None)
    got, errors = read_all(ix)
    assert not errors and got == msgs[:-1] and ix.damage is None  # every message before the sweep, byte for byte
    rep = ix.truncation
    assert rep.cut_message["topic"] == LIDAR and rep.cut_message["log_time"] == msgs[-1][1]
    assert rep.cut_message["length"] == 22 + 40_000 and 0 < rep.cut_message["read"] < 40_000
    assert rep.lost_certain == {LIDAR: 1} and rep.lost_by_topic[LIDAR] >= 1
    text = str(rep)
    assert f"the {LIDAR} message at log time {msgs[-1][1] / 1e9:.6f} s (cut after" in text
    assert "how many messages were written after the cut chunk is unknown" in text


def test_truncated_real_recording_names_the_lost_sweep(ouster_file, tmp_path):
    data = ouster_file.read_bytes()
    full = McapIndex(ouster_file, cache=None)
    c2 = int(full.chunk_start[1])
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[: c2 + int(full.chunk_data_length[1]) // 2])
    rep = McapIndex(p, cache=None).truncation
    assert rep.cut_message["topic"] == "/os1_cloud_node/points"  # the second (last) sweep was cut
    assert "/os1_cloud_node/points message at log time" in str(rep)
    assert rep.lost_by_topic["/os1_node/lidar_packets"] > 10  # the rest of the chunk, estimated by rate


def test_truncated_in_the_summary_loses_nothing(tmp_path):
    p = tmp_path / "s.mcap"
    msgs = write_log(p)
    data = p.read_bytes()
    data_end = next(r for r in records(data) if r[1] == 0x0F)
    p.write_bytes(data[: data_end[0] + 13 + 30])
    ix = McapIndex(p, cache=None)
    assert sorted(read_all(ix)[0]) == sorted(msgs) and ix.truncation.data_complete
    assert "the data section is complete" in str(ix.truncation)


def test_truncated_and_damaged_are_told_apart(tmp_path):
    """A corrupt chunk and, later, the cut: both reports, each with its own losses."""
    p = tmp_path / "b.mcap"
    write_log(p)
    clean = McapIndex(p, cache=None)
    data = p.read_bytes()
    last = int(clean.chunk_start[-1])
    q = tmp_path / "q.mcap"
    q.write_bytes(flip(data, int(clean.chunk_data_offset[1]) + 10, 2)[: last + 30])
    ix = McapIndex(q, cache=None)
    assert ix.damage.corrupt_chunks[0]["offset"] == int(clean.chunk_start[1]) and not ix.damage.complete
    assert ix.damage.lost_by_topic == per_topic(clean, 1) and ix.damage.lost_how == "message indexes"
    assert ix.truncation.intact_bytes == last and ix.truncation.cut_record == "Chunk"
    assert "also truncated" in str(ix.damage)
    # the first chunk declares every channel (no summary repeats them): the later messages are intact but unnamed
    q.write_bytes(flip(data, int(clean.chunk_data_offset[0]) + 10, 2)[: last + 30])
    ix = McapIndex(q, cache=None)
    between = (clean.msg_chunk > 0) & (clean.msg_chunk < len(clean.chunk_start) - 1)  # not the first, not the cut
    assert len(ix) == 0 and sum(ix.damage.unknown_channels.values()) == int(between.sum())
    assert "which no surviving Channel record declares" in str(ix.damage)


# ------------------------------------------------------------------------------------------------ index cache
def _same_size_other_content(tmp_path):
    p = tmp_path / "log.mcap"
    sizes = [50 + (i * 37) % 300 for i in range(60)]
    write_log(p, n=60, summary=False, compression=CompressionType.NONE, sizes=sizes)
    other = tmp_path / "other.mcap"
    msgs = write_log(other, n=60, summary=False, compression=CompressionType.NONE, sizes=sizes[::-1], seed=1)
    assert other.stat().st_size == p.stat().st_size
    return p, other, msgs


def test_stale_cache_with_the_same_size_and_mtime_is_rebuilt(tmp_path, caplog):
    p, other, msgs = _same_size_other_content(tmp_path)
    first = McapIndex(p)
    assert not first.loaded_from_cache and (tmp_path / ("log.mcap" + INDEX_SUFFIX)).is_file()
    st = p.stat()
    shutil.copyfile(other, p)  # rewritten in place, modification time restored
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))
    caplog.set_level("INFO")
    ix = McapIndex(p)
    assert not ix.loaded_from_cache
    assert "made for a file of the same size and modification time with other content" in caplog.text
    got, errors = read_all(ix)
    assert not errors and sorted(got) == sorted(msgs)
    assert McapIndex(p).loaded_from_cache  # the rebuilt cache is used next time
    p.write_bytes(p.read_bytes())  # the same content with a new mtime (a copy): the cache still fits
    assert McapIndex(p).loaded_from_cache


@pytest.mark.parametrize("fault", ["garbage", "truncated", "offsets", "channels", "version"])
def test_unusable_cache_is_rebuilt_never_a_raw_error(tmp_path, caplog, fault):
    p = tmp_path / "log.mcap"
    msgs = write_log(p, summary=False)
    McapIndex(p)
    cache = tmp_path / ("log.mcap" + INDEX_SUFFIX)
    if fault == "garbage":
        cache.write_bytes(b"PK\x03\x04" + os.urandom(300))
    elif fault == "truncated":
        cache.write_bytes(cache.read_bytes()[:-100])
    else:
        with np.load(cache, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        import json

        meta = json.loads(str(arrays["meta"]))
        if fault == "offsets":
            arrays["msg_offset"] = arrays["msg_offset"] + 10 ** 7  # past the end of every chunk
        elif fault == "channels":
            arrays["msg_channel"] = arrays["msg_channel"] + 100
        else:
            meta["version"] = 1
        arrays["meta"] = np.array(json.dumps(meta))
        with open(cache, "wb") as fh:
            np.savez(fh, **arrays)
    caplog.set_level("INFO")
    ix = McapIndex(p)
    assert not ix.loaded_from_cache and "ignoring the index cache" in caplog.text
    got, errors = read_all(ix)
    assert not errors and sorted(got) == sorted(msgs)


def test_cache_wrong_inside_with_the_right_key_falls_back_to_a_scan(tmp_path, caplog):
    """Head and tail unchanged (the key matches), two messages in the middle swapped: the first wrong read rescans
    the file and reading goes on, every message where it was (no raw struct error, no wrong payload)."""
    p = tmp_path / "big.mcap"
    msgs = write_log(p, n=400, summary=False, chunking=False, sizes=[400] * 400)
    McapIndex(p)
    data = bytearray(p.read_bytes())
    recs = records(bytes(data))
    a, b = recs[200], recs[201]  # two Message records of the same length, in the middle of a 170 KiB file
    assert a[1] == b[1] == 0x05 and a[2] == b[2] and 65536 < a[0] < len(data) - 65536 - 2 * (9 + a[2])
    ra, rb = bytes(data[a[0]: b[0]]), bytes(data[b[0]: b[0] + 9 + b[2]])
    data[a[0]: a[0] + len(rb) + len(ra)] = rb + ra
    p.write_bytes(bytes(data))
    ix = McapIndex(p)
    assert ix.loaded_from_cache
    caplog.set_level("WARNING")
    got, errors = read_all(ix)
    assert not errors and sorted(got) == sorted(msgs)
    assert "does not match the file: scanning it again" in caplog.text and "reading goes on" in caplog.text


# ------------------------------------------------------------------------------------------------ inspect_mcap
def _inspect_tool():
    spec = importlib.util.spec_from_file_location("inspect_mcap", REPO / "data_tools" / "inspect_mcap.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_inspect_mcap_given_a_directory_says_so(tmp_path, capsys):
    tool = _inspect_tool()
    logs = tmp_path / "logs"
    logs.mkdir()
    write_log(logs / "drive_b.mcap")
    write_log(logs / "drive_a.mcap")
    assert tool.main([str(logs), "--no-decode"]) == 2
    err = capsys.readouterr().err
    assert f"{logs} is a directory, not an MCAP file" in err and "(drive_a.mcap, drive_b.mcap)" in err
    assert f"inspect_mcap.py {logs / 'drive_a.mcap'}" in err and "does not exist" not in err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert tool.main([str(empty)]) == 2
    assert "is a directory with no .mcap file in it" in capsys.readouterr().err
    assert tool.main([str(tmp_path / "nope.mcap")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_inspect_mcap_reports_the_damage(tmp_path, capsys):
    p, *_ = _corrupt_middle_chunk(tmp_path)
    assert _inspect_tool().main([str(p), "--no-decode", "--verify"]) == 0
    out = capsys.readouterr().out
    assert "DAMAGED:" in out and "corrupt chunk at byte" in out and "messages lost" in out


# ------------------------------------------------------------------------------------------------ fuzz
@pytest.fixture(scope="module")
def fuzz_bases(tmp_path_factory):
    """Small chunked logs (CRCs on): zstd and lz4 with a summary, zstd without summary or message indexes."""
    d = tmp_path_factory.mktemp("fuzz")
    out = []
    for name, kw in (("zstd", {}), ("lz4", {"compression": CompressionType.LZ4}), ("bare", {"summary": False})):
        p = d / f"{name}.mcap"
        msgs = write_log(p, n=32, chunk_size=700, lidar_bytes=500, **kw)
        read_all(McapIndex(p, cache=None))  # imports and first calls outside the timed examples
        out.append((p.read_bytes(), {(t, lt): m for t, lt, m in msgs}))
    return d, out


@contextlib.contextmanager
def _hang_guard(seconds: float):
    """Fail an example that runs for ``seconds`` (hypothesis' deadline only measures finished ones)."""
    def boom(*_):
        raise TimeoutError(f"McapIndex ran for more than {seconds} s on a fuzzed file")

    old = signal.signal(signal.SIGALRM, boom)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


@st.composite
def _faults(draw):
    base = draw(st.integers(0, 2))
    swap = draw(st.none() | st.tuples(st.integers(1, 200), st.integers(1, 200)))
    flips = draw(st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), max_size=4))
    cut = draw(st.none() | st.floats(0.02, 1, exclude_max=True))
    return base, swap, flips, cut


def _apply(data: bytes, swap, flips, cut) -> tuple[bytes, list[int]]:
    if swap is not None:  # exchange two top-level records (the Header and the closing Footer stay put)
        recs = [r for r in records(data) if r[1] not in (0x01, 0x02)]
        i, j = sorted((swap[0] % len(recs), swap[1] % len(recs)))
        if i != j:
            (a, _, la), (b, _, lb) = recs[i], recs[j]
            ra, rb = data[a: a + 9 + la], data[b: b + 9 + lb]
            data = data[:a] + rb + data[a + 9 + la: b] + ra + data[b + 9 + lb:]
    buf = bytearray(data)
    where = []
    for frac, xor in flips:
        k = int(frac * len(buf))
        buf[k] ^= xor
        where.append(k)
    if cut is not None:
        buf = buf[: max(8, int(cut * len(buf)))]
    return bytes(buf), where


@pytest.mark.fuzz
@settings(max_examples=FUZZ_EXAMPLES, deadline=timedelta(seconds=3), derandomize=FUZZ_EXAMPLES <= 40,
          suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(fault=_faults())
def test_fuzz_truncation_flips_and_reordering(fuzz_bases, fault):
    """Every message read is an original, byte for byte; every other one raised a DataError on reading or is
    reported (damage, truncation); nothing else is raised and nothing hangs."""
    folder, bases = fuzz_bases
    base, swap, flips, cut = fault
    data, flipped = _apply(bases[base][0], swap, flips, cut)
    originals = bases[base][1]
    p = folder / "fuzzed.mcap"
    p.write_bytes(data)
    with _hang_guard(20.0):
        try:
            ix = McapIndex(p, cache=None)
        except DataError:
            return  # a clear error (e.g. the magic itself was hit)
        got, errors = [], 0
        for i in range(len(ix)):
            try:
                payload = ix.read(i)
            except DataError:
                errors += 1
                continue
            got.append((int(ix.msg_chunk[i]), ix.channels[int(ix.msg_channel[i])].topic, int(ix.msg_log_time[i]),
                        payload))
    # the prefix of a cut chunk has no CRC: a flip in it cannot be seen, so its messages are not compared
    unverified = {int(k) for k in np.flatnonzero(ix.chunk_partial) if any(f >= int(ix.chunk_start[k]) for f in flipped)}
    for chunk, topic, log_time, payload in got:
        if chunk not in unverified:
            assert originals.get((topic, log_time)) == payload, (topic, log_time, chunk)
    unread = len(originals) - len({(t, lt) for _, t, lt, _ in got})
    missing = unread - errors  # neither read nor refused with a DataError: the reports must account for them
    if missing > 0:
        assert ix.truncation is not None or ix.damage is not None
        if ix.truncation is None:
            dmg = ix.damage
            assert dmg.lost > 0 or dmg.lost_unknown, str(dmg)
            if dmg.lost_how == "statistics":  # exact
                assert missing <= dmg.lost <= unread, str(dmg)
            else:  # counted from what survives: a lower bound, and said to be one when it may fall short
                assert dmg.lost >= missing or dmg.lost_unknown, str(dmg)
