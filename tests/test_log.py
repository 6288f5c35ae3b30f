"""The MCAP episode log: round trip, dropped images, and recovery from every kind of cut."""

import os

import pytest
from conftest import FakeClock
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from mcap.reader import make_reader

from collect.episode import log as L
from collect.episode.reader import EpisodeFileError, check_segments, read_episode, recover


def _write_episode(path, clock, n=300, close=True, flush_interval_s=0.5):
    log = L.EpisodeLog(path, clock, flush_interval_s=flush_interval_s)
    log.metadata("session", {"operator": "u01"})
    t0 = clock.now_ns()
    log.write(L.T_EVENT, t0, {"t_ns": t0, "event": "start"})
    log.write(
        L.T_MODE,
        t0,
        {"t_ns": t0, "log_time_ns": log.log_time(t0), "mode": "TELEOP", "previous": "TELEOP", "reason": "start"},
    )
    for i in range(n):
        clock.advance(10_000_000)
        log.write(L.T_STATE, clock.now_ns(), {"arm_q": [i * 0.001] * 6, "ee_q": [0.0] * 16})
    end = clock.now_ns()
    if close:
        log.write(
            L.T_SEGMENT, end, {"index": 0, "kind": "continuous", "start_ns": t0, "end_ns": end, "excluded": False}
        )
        log.write(L.T_EVENT, end, {"t_ns": end, "event": "end"})
        log.metadata("outcome", {"outcome": "success"})
        log.close()
    return log


def test_round_trip(tmp_path):
    clock = FakeClock()
    path = tmp_path / "e.mcap"
    _write_episode(path, clock)
    ep = read_episode(path)
    assert ep.counts[L.T_STATE] == 300 and ep.outcome["outcome"] == "success"
    assert ep.metadata["session"]["operator"] == "u01"
    assert check_segments(ep) == []
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    schemas = {s.name: s.encoding for s in summary.schemas.values()}
    assert schemas["collect.RobotState"] == "jsonschema"


def test_never_overwrites_an_episode(tmp_path):
    path = tmp_path / "e.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError):
        L.EpisodeLog(path, FakeClock())
    assert path.read_bytes() == b"precious"


def test_images_beyond_the_queue_bound_are_dropped_and_counted(tmp_path):
    clock = FakeClock()
    log = L.EpisodeLog(tmp_path / "e.mcap", clock, max_pending_images=0)
    msg = CompressedImage(frame_id="cam", data=b"\xff\xd8jpeg", format="jpeg")
    assert log.write_image("/camera/cam/image", clock.now_ns(), msg) is False
    assert log.dropped_images == 1
    log.close()
    log2 = L.EpisodeLog(tmp_path / "f.mcap", clock, max_pending_images=8)
    for _ in range(5):
        assert log2.write_image("/camera/cam/image", clock.now_ns(), msg)
    log2.close()
    assert read_episode(tmp_path / "f.mcap").counts["/camera/cam/image"] == 5


def _flushed_prefix(tmp_path, clock):
    """An episode file as a crash leaves it: chunks flushed, no summary, no footer."""
    path = tmp_path / "e.mcap"
    log = _write_episode(path, clock, n=200, close=False, flush_interval_s=0.0)
    # Let the writer drain and flush, then abandon it without finish() (as kill -9 would).
    import time

    deadline = time.time() + 5
    while log.messages_written < 202 and time.time() < deadline:
        time.sleep(0.01)
    time.sleep(0.05)
    crashed = tmp_path / "crashed.mcap"
    crashed.write_bytes(path.read_bytes())  # what a kill -9 at this moment leaves on disk
    log.close()
    return crashed, log


def test_recover_a_file_without_footer(tmp_path):
    clock = FakeClock()
    path, log = _flushed_prefix(tmp_path, clock)
    data = path.read_bytes()
    with pytest.raises(EpisodeFileError, match="collect recover"):
        read_episode(path)
    rec = recover(path)
    assert (tmp_path / "crashed.mcap.crashed").read_bytes() == data
    ep = read_episode(path)
    assert ep.counts[L.T_STATE] == 200
    assert ep.outcome["outcome"] == "incomplete"
    assert ep.segments[-1]["truncated"] and ep.segments[-1]["end_ns"] == clock.now_ns()
    assert rec.messages == 202


@pytest.mark.parametrize("keep", [0.999, 0.9, 0.75, 0.5, 0.3])
def test_recover_any_cut_point(tmp_path, keep):
    clock = FakeClock()
    path, log = _flushed_prefix(tmp_path, clock)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: max(8, int(len(data) * keep))])
    rec = recover(cut)
    ep = read_episode(cut)
    assert 0 <= ep.counts.get(L.T_STATE, 0) <= 200
    assert rec.messages == sum(ep.counts.values()) - (2 if rec.closed_segment else 0)


def test_recover_refuses_foreign_and_complete_files(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(4000))
    with pytest.raises(EpisodeFileError, match="not an MCAP file"):
        recover(junk)
    assert junk.exists()
    clock = FakeClock()
    good = tmp_path / "good.mcap"
    _write_episode(good, clock)
    before = good.read_bytes()
    with pytest.raises(EpisodeFileError, match="nothing to recover"):
        recover(good)
    assert good.read_bytes() == before
    with pytest.raises(EpisodeFileError, match="not a complete MCAP"):
        read_episode(junk)


def test_garbage_after_a_valid_prefix(tmp_path):
    clock = FakeClock()
    path, log = _flushed_prefix(tmp_path, clock)
    with open(path, "ab") as fh:
        fh.write(os.urandom(5000))
    recover(path)
    assert read_episode(path).counts[L.T_STATE] == 200
