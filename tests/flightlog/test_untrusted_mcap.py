"""A flight log is untrusted input: a hostile or foreign MCAP file (JSON nested past the recursion limit, messages
under dprl-flight's topic names that are not shaped like the writer's, object dtypes, times past int64, a chunk that
claims or expands to gigabytes) costs only the chunks it damages, listed as CORRUPT, and dprl-replay reports it
with exit 0, or, when nothing can be read, in one line with exit 2; never a traceback, never unbounded memory."""

from __future__ import annotations

import io
import json
import tracemalloc
import zlib

import lz4.frame
import pytest
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Schema
from mcap.writer import CompressionType, Writer

from dprl_flight.cli.replay import main as replay_main
from dprl_flight.flightlog.reader import FlightLogError, read_flight_log
from dprl_flight.flightlog.serve import load_recording

MAGIC = bytes([137, 77, 67, 65, 80, 48, 13, 10])
GOOD_POSE = {"timestamp": 1_000, "frame_id": "world",
             "pose": {"position": {"x": 1.0, "y": 2.0, "z": 3.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}


def _log(path, messages, chunk_size: int = 1):
    """An MCAP file of JSON messages [(topic, log_time_ns, payload bytes)]; chunk_size=1: one chunk per message, so
    each hostile message costs only its own chunk."""
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library="test")
        schema = w.register_schema(name="any", encoding="jsonschema", data=b"{}")
        channels = {}
        for topic, t, data in messages:
            if topic not in channels:
                channels[topic] = w.register_channel(topic=topic, message_encoding="json", schema_id=schema)
            w.add_message(channels[topic], log_time=t, data=data, publish_time=t)
        w.finish()
    return path


def _pose(t: int) -> tuple:
    return "/pose", t, json.dumps(GOOD_POSE).encode()


HOSTILE = {
    "deep-json": ("/events", b"[" * 100_000 + b"]" * 100_000),
    "pose-without-position": ("/pose", json.dumps({"pose": {"orientation": {}}}).encode()),
    "pose-as-list": ("/pose", b"[1, 2, 3]"),
    "events-not-an-object": ("/events", b'"end"'),
    "tick-object-dtype": ("/policy/tick", json.dumps({k: {"b64": "AAAA", "dtype": "O", "shape": [1]}
                                                     for k in ("depth", "state", "action")}).encode()),
    "tick-without-arrays": ("/policy/tick", b'{"state_values": [1, 2]}'),
    "obstacles-not-numbers": ("/world/obstacles", json.dumps({"entities": [{"id": "obstacles", "metadata": [],
                                                                            "cylinders": [{"pose": "x"}]}]}).encode()),
}


@pytest.mark.parametrize("name", list(HOSTILE))
def test_a_hostile_message_costs_its_chunk_and_replay_reports_it(tmp_path, capsys, name):
    topic, data = HOSTILE[name]
    path = _log(tmp_path / f"{name}.mcap", [_pose(1_000_000_000), (topic, 1_500_000_000, data),
                                            _pose(2_000_000_000)])
    log = read_flight_log(path)
    assert log.complete and log.chunks_skipped == 1
    assert len(log.corrupt) == 1 and topic in log.corrupt[0][1]
    assert len(log.poses()) == 2  # the sound chunks around it are kept
    assert replay_main([str(path)]) == 0
    out = capsys.readouterr()
    assert "CORRUPT" in out.out and "Traceback" not in out.err


def test_a_log_time_past_int64_is_damage_not_an_overflow(tmp_path, capsys):
    path = _log(tmp_path / "late.mcap", [_pose(1_000_000_000), _pose(2**63 + 5)])
    log = read_flight_log(path)
    assert log.chunks_skipped == 1 and "log time" in log.corrupt[0][1]
    assert replay_main([str(path)]) == 0
    assert "CORRUPT" in capsys.readouterr().out


def test_world_metadata_nested_too_deeply_is_ignored(tmp_path):
    scene = {"entities": [{"id": "obstacles", "metadata": [{"key": "bounds", "value": "[" * 100_000},
                                                           {"key": "start", "value": "[" * 50_000 + "]" * 50_000}],
                           "cylinders": [{"pose": {"position": {"x": 3.0, "y": 0.0}}, "size": {"x": 1.0, "z": 5.0}}]}]}
    path = _log(tmp_path / "world.mcap", [_pose(1_000_000_000), ("/world/obstacles", 1_000_000_000,
                                                                 json.dumps(scene).encode())])
    world = read_flight_log(path).world()
    assert world is not None and world.cylinders.shape == (1, 4)  # the bounds fall back to the box around it all


def _raw_file(path, *chunks: Chunk):
    """magic, header, the chunks, data end, a footer without summary, magic: read record by record."""
    b = RecordBuilder()
    Header(profile="", library="test").write(b)
    for chunk in chunks:
        chunk.write(b)
    DataEnd(data_section_crc=0).write(b)
    Footer(summary_start=0, summary_offset_start=0, summary_crc=0).write(b)
    path.write_bytes(MAGIC + b.end() + MAGIC)
    return path


def _chunk_records(log_time: int = 1) -> bytes:
    b = RecordBuilder()
    Schema(id=1, name="any", encoding="jsonschema", data=b"{}").write(b)
    Channel(id=1, topic="/pose", message_encoding="json", schema_id=1, metadata={}).write(b)
    data = json.dumps(GOOD_POSE).encode()
    Message(channel_id=1, sequence=0, log_time=log_time, publish_time=log_time, data=data).write(b)
    return b.end()


def _sound_chunk(log_time: int = 1) -> Chunk:
    records = _chunk_records(log_time)
    return Chunk(compression="zstd", data=zstandard.ZstdCompressor().compress(records), message_start_time=log_time,
                 message_end_time=log_time, uncompressed_crc=0, uncompressed_size=len(records))


def test_a_chunk_claiming_gigabytes_is_refused_before_decompressing(tmp_path):
    records = _chunk_records()
    chunk = Chunk(compression="zstd", data=zstandard.ZstdCompressor().compress(records), message_start_time=1,
                  message_end_time=1, uncompressed_crc=0, uncompressed_size=2**40)
    log = read_flight_log(_raw_file(tmp_path / "claims.mcap", chunk))
    assert log.chunks_skipped == 1 and "claims" in log.corrupt[0][1] and not log.topics


def test_a_chunk_that_expands_past_its_stated_size_is_cut_off(tmp_path):
    """A zstd frame without a content size, stating 1 kB, that would expand to 4 MB: read 1 kB + 1 byte, refused."""
    bomb = io.BytesIO()
    with zstandard.ZstdCompressor(write_content_size=False).stream_writer(bomb, closefd=False) as w:
        w.write(_chunk_records() + b"\x00" * (4 << 20))
    chunk = Chunk(compression="zstd", data=bomb.getvalue(), message_start_time=1, message_end_time=1,
                  uncompressed_crc=0, uncompressed_size=1024)
    log = read_flight_log(_raw_file(tmp_path / "bomb.mcap", chunk))
    assert log.chunks_skipped == 1 and "more than" in log.corrupt[0][1]


def test_a_sound_raw_chunk_still_reads(tmp_path):
    """The control for the two above: the same chunk, its size stated truly, is read."""
    records = _chunk_records()
    chunk = Chunk(compression="zstd", data=zstandard.ZstdCompressor().compress(records), message_start_time=1,
                  message_end_time=1, uncompressed_crc=0, uncompressed_size=len(records))
    log = read_flight_log(_raw_file(tmp_path / "sound.mcap", chunk))
    assert not log.corrupt and len(log.poses()) == 1


def test_truncated_and_junk_files(tmp_path, capsys):
    path = _log(tmp_path / "whole.mcap", [_pose(t * 100_000_000) for t in range(1, 30)])
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert replay_main([str(cut)]) == 0
    assert "TRUNCATED" in capsys.readouterr().out
    for name, data in (("junk.mcap", b"\x00junk" * 100), ("magic-only.mcap", MAGIC + b"\xff" * 40)):
        junk = tmp_path / name
        junk.write_bytes(data)
        if name == "junk.mcap":
            with pytest.raises(FlightLogError):
                read_flight_log(junk)
        assert replay_main([str(junk)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("dprl-replay: error:") and str(junk) in err and "\n" not in err


def test_metadata_the_metrics_cannot_use_is_one_replay_error_line(tmp_path, capsys):
    """Shaped like the writer's, yet unusable: world bounds that are an object, not a box."""
    scene = {"entities": [{"id": "obstacles", "metadata": [{"key": "bounds", "value": '{"a": 1}'}],
                           "cylinders": [{"pose": {"position": {"x": 3.0, "y": 0.0}}, "size": {"x": 1.0, "z": 5.0}}]}]}
    path = _log(tmp_path / "bounds.mcap", [_pose(1_000_000_000), ("/world/obstacles", 1_000_000_000,
                                                                  json.dumps(scene).encode())])
    assert replay_main([str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("dprl-replay: error:") and str(path) in err and "\n" not in err


# ------------------------------------------------------------------------------- dprl-replay --serve's reading


def test_serve_refuses_a_chunk_claiming_gigabytes_in_one_line(tmp_path, capsys):
    """load_recording read chunks with mcap's own reader, which decompresses whatever a chunk claims: this chunk
    (sound data, a stated size of 1 TiB) was played. Now the bounded reader's rule holds: nothing to play, exit 2."""
    records = _chunk_records()
    chunk = Chunk(compression="zstd", data=zstandard.ZstdCompressor().compress(records), message_start_time=1,
                  message_end_time=1, uncompressed_crc=0, uncompressed_size=2**40)
    path = _raw_file(tmp_path / "claims.mcap", chunk)
    with pytest.raises(FlightLogError, match="no message to play.*claims 1099511627776 bytes uncompressed"):
        load_recording(path)
    assert replay_main([str(path), "--serve", "0", "--no-wait"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"dprl-replay: error: {path}: ") and "claims" in err and "\n" not in err, err


def test_serve_never_holds_more_of_a_chunk_than_it_states(tmp_path):
    """An lz4 bomb: a 1 kB chunk by its header, 8 MB when decompressed (mcap's reader held all of it). Only the
    stated size + 1 byte is ever decompressed; the chunk is skipped, the sound chunk before it is still played."""
    bomb = Chunk(compression="lz4", data=lz4.frame.compress(_chunk_records(2) + b"\x00" * (8 << 20)),
                 message_start_time=2, message_end_time=2, uncompressed_crc=0, uncompressed_size=1024)
    path = _raw_file(tmp_path / "bomb.mcap", _sound_chunk(1), bomb)
    assert path.stat().st_size < 100_000
    tracemalloc.start()
    try:
        rec = load_recording(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2 << 20, peak
    assert [(t, topic) for t, topic, _ in rec.messages] == [(1, "/pose")]
    assert rec.problem and "1 chunk skipped" in rec.problem and "more than" in rec.problem, rec.problem


def test_serve_skips_only_the_damaged_chunk(tmp_path):
    """A chunk whose data fails its CRC costs its own messages; those after it are played."""
    records = _chunk_records(2)
    bad = Chunk(compression="", data=records, message_start_time=2, message_end_time=2,
                uncompressed_crc=zlib.crc32(records) ^ 1, uncompressed_size=len(records))
    rec = load_recording(_raw_file(tmp_path / "crc.mcap", _sound_chunk(1), bad, _sound_chunk(3)))
    assert [t for t, _, _ in rec.messages] == [1, 3]
    assert rec.problem and "CRC" in rec.problem, rec.problem
    assert load_recording(_raw_file(tmp_path / "sound.mcap", _sound_chunk(1), _sound_chunk(3))).problem is None
