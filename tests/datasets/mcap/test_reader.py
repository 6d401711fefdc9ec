"""McapIndex: random access equals the mcap library's own reading; files without a summary; truncation.

Faults (damaged indexes, corrupt chunks, stale caches, a fuzz) are in ``test_reader_faults.py``."""

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, IndexType, Writer

from nsmae.datasets.mcap import McapDataset, McapIndex
from nsmae.datasets.mcap.reader import INDEX_SUFFIX
from nsmae.errors import DataError


def _reference(path):
    """(topic, log_time, data) of every message, in file order, by the mcap library."""
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, bytes(m.data)) for _, c, m in make_reader(f).iter_messages(log_time_order=False)]


def _mine(ix):
    return [(ix.channels[int(ix.msg_channel[i])].topic, int(ix.msg_log_time[i]), ix.read(i)) for i in range(len(ix))]


def _write_plain(path, compression=CompressionType.ZSTD, chunking=True, indexes=IndexType.ALL, n=40):
    rng = np.random.default_rng(0)
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=2048, compression=compression, use_chunking=chunking, index_types=indexes,
                   use_statistics=indexes != IndexType.NONE, repeat_channels=indexes != IndexType.NONE,
                   repeat_schemas=indexes != IndexType.NONE, use_summary_offsets=indexes != IndexType.NONE)
        w.start(profile="", library="test")
        s = w.register_schema(name="raw", encoding="", data=b"")
        chans = [w.register_channel(topic=f"/t{k}", message_encoding="raw", schema_id=s) for k in range(3)]
        msgs = []
        for i in range(n):
            data = rng.integers(0, 255, int(rng.integers(10, 400)), dtype=np.uint8).tobytes()
            ch = chans[i % 3]
            w.add_message(channel_id=ch, log_time=1000 + 7 * i, publish_time=1000 + 7 * i, data=data)
            msgs.append((f"/t{i % 3}", 1000 + 7 * i, data))
        w.finish()
    return msgs


def test_index_from_summary_equals_mcap_library(ouster_file):
    ix = McapIndex(ouster_file, cache=None)
    assert ix.has_summary and ix.truncation is None and ix.profile == "ros1"
    assert _mine(ix) == _reference(ouster_file)  # every payload byte-identical, same file order
    counts = {d["topic"]: d["count"] for d in ix.topic_summary()}
    assert counts["/os1_cloud_node/points"] == 2 and counts["/rosout"] == 12 and sum(counts.values()) == 273
    # random access: one message decompresses one chunk only
    ix.close()
    k = int(ix.topic_positions("/os1_cloud_node/points")[1])
    ix.read(k)
    assert list(ix._chunks_lru) == [int(ix.msg_chunk[k])]


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_compressions_and_unchunked(tmp_path, compression):
    p = tmp_path / "a.mcap"
    msgs = _write_plain(p, compression=compression)
    ix = McapIndex(p, cache=None)
    assert ix.has_summary and len(ix.chunk_start) > 3
    assert sorted(_mine(ix), key=lambda m: m[1]) == msgs
    q = tmp_path / "b.mcap"
    msgs = _write_plain(q, chunking=False)
    assert sorted(_mine(McapIndex(q, cache=None)), key=lambda m: m[1]) == msgs


def test_file_without_summary_is_scanned_once_and_cached_beside(tmp_path):
    p = tmp_path / "nosummary.mcap"
    msgs = _write_plain(p, indexes=IndexType.NONE)
    with open(p, "rb") as f:
        assert make_reader(f).get_summary() is None  # the library sees no summary either
    ix = McapIndex(p)
    assert not ix.has_summary and not ix.loaded_from_cache and ix.truncation is None
    assert (tmp_path / ("nosummary.mcap" + INDEX_SUFFIX)).is_file()
    again = McapIndex(p)
    assert again.loaded_from_cache
    assert sorted(_mine(again), key=lambda m: m[1]) == msgs
    import os
    os.utime(p, ns=(again.mtime_ns + 10 ** 9, again.mtime_ns + 10 ** 9))
    assert McapIndex(p).loaded_from_cache  # keyed by content: a copy or a touch keeps the cache
    _write_plain(p, indexes=IndexType.NONE, n=41)  # other content: indexed again
    fresh = McapIndex(p)
    assert not fresh.loaded_from_cache and len(fresh) == 41


def test_truncated_real_file_reads_what_is_intact(ouster_file, tmp_path, caplog):
    data = ouster_file.read_bytes()
    full = McapIndex(ouster_file, cache=None)
    c2 = int(full.chunk_start[1])
    c2_len = int(full.chunk_data_length[1])
    cut = c2 + c2_len // 2  # the middle of the second (zstd) chunk
    p = tmp_path / "cut.mcap"
    p.write_bytes(data[:cut])
    ix = McapIndex(p, cache=tmp_path / "cache")
    ref = _reference(ouster_file)
    got = _mine(ix)
    assert 0 < len(got) < len(ref) and got == ref[: len(got)]  # an exact prefix, byte for byte
    rep = ix.truncation
    assert rep.intact_bytes == c2 and rep.cut_record == "Chunk" and rep.file_size == cut
    in_chunk2 = int((full.msg_chunk == 1).sum())
    in_chunk1 = int((full.msg_chunk == 0).sum())
    assert rep.recovered_from_cut == len(got) - in_chunk1 > 0
    true_lost = in_chunk2 - rep.recovered_from_cut
    assert rep.lost_min == 1 and abs(rep.lost_estimate - true_lost) <= 0.25 * true_lost
    assert rep.chunk_time_range == (int(full.msg_log_time[full.msg_chunk == 1].min()),
                                    int(full.msg_log_time[full.msg_chunk == 1].max()))
    assert f"truncated at byte {c2} of {cut}" in str(rep) and "lost from the cut chunk" in str(rep)
    assert rep.cut_message["topic"] == "/os1_cloud_node/points" and ix.damage is None  # the sweep the cut went through
    # the dataset on the cut file: the second sweep is in the lost part, the first one is intact
    caplog.set_level("WARNING")
    ds = McapDataset(p, lidar=dict(topic="/os1_cloud_node/points", drop_invalid=False), index_cache=tmp_path / "c2")
    assert len(ds) == 1 and "truncated at byte" in caplog.text
    orig = McapDataset(ouster_file, lidar=dict(topic="/os1_cloud_node/points", drop_invalid=False),
                       index_cache=tmp_path / "c3")
    np.testing.assert_array_equal(ds.get_data_info(0)["points"], orig.get_data_info(0)["points"])
    # the cached index keeps the report
    assert McapIndex(p, cache=tmp_path / "cache").truncation.lost_estimate == rep.lost_estimate


def test_garbage_never_hangs(tmp_path):
    from nsmae.datasets.mcap.reader import MAGIC

    p = tmp_path / "g.mcap"
    p.write_bytes(MAGIC + bytes([0x06]) + (2 ** 62).to_bytes(8, "little") + b"\x00" * 100)  # a huge chunk length
    ix = McapIndex(p, cache=None)
    assert len(ix) == 0 and ix.truncation.intact_bytes == len(MAGIC) and ix.truncation.cut_record == "Chunk"
    q = tmp_path / "h.mcap"
    q.write_bytes(MAGIC + b"\x05\x03")  # a record header cut short
    assert McapIndex(q, cache=None).truncation.cut_record == "record header"
    r = tmp_path / "not.mcap"
    r.write_bytes(b"#ROSBAG V2.0\n" + b"\x00" * 20)
    with pytest.raises(DataError, match="not an MCAP file"):
        McapIndex(r)
