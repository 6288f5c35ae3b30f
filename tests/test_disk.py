"""A recorder that cannot record stops cleanly: too little free space refuses the start; a disk that
fills or fails mid-episode ends it as aborted within a cycle, the robot holding, the manifest
saying so and the file complete or recoverable."""

import dataclasses
import errno
import json
import os
import shutil
import subprocess
import sys

import pytest
from conftest import ROOT, SHORT_TASK, SMALL_RIG, FakeClock
from mcap.reader import make_reader

from collect.config import load_rig, load_task
from collect.episode import log as L
from collect.episode.manager import (
    EpisodeManager,
    OutputError,
    RecordingError,
    Session,
    check_free_space,
    estimated_bytes_per_s,
)
from collect.episode.reader import read_episode, recover


class FailingDisk:
    """os.write for episode files that fails after ``budget`` bytes (or, with ``after_syncs``, once the
    file has been fsynced that many times), as a full or broken disk does."""

    def __init__(self, monkeypatch, budget: int = 1 << 40, err: int = errno.ENOSPC, after_syncs: int | None = None):
        self.budget, self.err, self.written, self.syncs = budget, err, 0, 0
        real = os.write
        real_fsync = os.fsync

        def fsync(fd):
            real_fsync(fd)
            if fd in self.fds:
                self.syncs += 1
                if after_syncs is not None and self.syncs >= after_syncs:
                    self.budget = min(self.budget, self.written)  # nothing more fits from here

        def write(fd, data):
            if fd in self.fds:
                if self.written >= self.budget:
                    raise OSError(self.err, os.strerror(self.err))
                data = bytes(data[: self.budget - self.written])
                self.written += len(data)
            return real(fd, data)

        self.fds: set[int] = set()
        real_open = L.EpisodeFile.__init__

        def init(file, path, clock, reserve_bytes=L.DEFAULT_RESERVE_BYTES):
            real_open(file, path, clock, reserve_bytes)
            self.fds.add(file.fd)

        real_drop = L.EpisodeFile._drop_reserve

        def drop(file):  # a real full disk gets the reserve's room back when it is deleted
            size = file.reserve.stat().st_size if file.reserve is not None and file.reserve.exists() else 0
            if real_drop(file) and self.err == errno.ENOSPC:
                self.budget += size
                self.freed += size
            return size > 0

        self.freed = 0
        monkeypatch.setattr(L.os, "write", write)
        monkeypatch.setattr(L.os, "fsync", fsync)
        monkeypatch.setattr(L.EpisodeFile, "__init__", init)
        monkeypatch.setattr(L.EpisodeFile, "_drop_reserve", drop)


def _loop(tmp_path, flush_interval_s=0.02):
    from test_modes import ListPedal

    from collect.episode.loop import EpisodeLoop
    from collect.rig import build_rig

    clock = FakeClock()
    cfg = dataclasses.replace(load_rig(), cameras=())
    task = load_task(str(SHORT_TASK))
    task = dataclasses.replace(task, time_limit_s=100.0, operator=dataclasses.replace(task.operator, pedal=()))
    rig = build_rig(cfg, task, clock, keyboard=False)
    rig.pedal = ListPedal(clock)
    rig.reset_episode()
    log = L.EpisodeLog(tmp_path / "e.mcap", clock, flush_interval_s=flush_interval_s)
    return clock, rig, log, EpisodeLoop(rig, rig.new_pipeline(), task, "preview", log)


@pytest.mark.parametrize("err", [errno.ENOSPC, errno.EIO])
def test_a_failing_write_ends_the_episode_on_the_next_cycle(tmp_path, monkeypatch, err):
    import time

    disk = FailingDisk(monkeypatch, budget=60_000, err=err)
    clock, rig, log, loop = _loop(tmp_path)
    try:
        loop.begin(clock.now_ns())
        result, sent_before = None, 0
        for _ in range(20_000):
            clock.advance(10_000_000)
            known = log.error is not None
            sent_before = rig.arm.commands_received
            result = loop.step(clock.now_ns())
            assert result is not None or not known, "a cycle after the failure went on"
            if result is not None:
                break
            time.sleep(0.0005)  # let the writer thread work, as the real loop's sleep does
        assert result is not None and log.error is not None, "the writer never failed"
        assert result.outcome == "aborted" and "the episode log failed" in result.reason, result.reason
        assert errno.errorcode[err] in result.reason and str(tmp_path / "e.mcap") in result.reason
        assert rig.arm.commands_received == sent_before  # the cycle that saw it sent nothing
        assert disk.written == disk.budget and disk.freed == 0
        flushed = log.messages_flushed
        complete = log.close()
    finally:
        rig.close()
    path = tmp_path / "e.mcap"
    assert not list(tmp_path.glob(".*.reserve"))
    if err == errno.ENOSPC:
        # The reserve took what the disk refused, the outcome and the footer: a whole file.
        assert complete and disk.freed == L.DEFAULT_RESERVE_BYTES
        ep = read_episode(path)
        events = [e["event"] for e in ep.events]
        assert events[-3:] == ["log_failed", "outcome", "end"], events
        assert ep.events[-2]["outcome"] == "aborted"
        assert sum(ep.counts.values()) == log.messages_written
    else:
        assert not complete  # an I/O error: the reserve cannot help; recover what reached the disk
        rec = recover(path)
        assert rec.messages >= flushed > 0
        with open(path, "rb") as fh:
            assert (
                sum(1 for _ in make_reader(fh).iter_messages()) == rec.messages + 2
            )  # + the closed segment and its end


def test_the_manager_says_aborted_in_the_manifest_and_stops_the_run(tmp_path, monkeypatch):
    from collect.clock import make_clock
    from collect.rig import build_rig

    # The disk dies after the first chunk is on it: whatever the machine's pace, one chunk is recoverable.
    FailingDisk(monkeypatch, err=errno.EIO, after_syncs=2)
    cfg = dataclasses.replace(
        load_rig(SMALL_RIG), preview=dataclasses.replace(load_rig(SMALL_RIG).preview, viewer=False)
    )
    task = load_task(str(SHORT_TASK))
    clock = make_clock(2.0)  # a few flush intervals long
    sess = Session.open(tmp_path, "s", "op", "preview", cfg)
    rig = build_rig(cfg, task, clock, keyboard=False)
    try:
        rig.start_cameras()
        with pytest.raises(RecordingError) as info:
            EpisodeManager(sess, rig, task, "preview").record_one()
    finally:
        rig.close()
    msg = str(info.value)
    assert "aborted" in msg and "EIO" in msg and "collect recover" in msg and "\n" not in msg
    (entry,) = json.loads((tmp_path / "s" / "session.json").read_text())["episodes"]
    assert entry["outcome"] == "aborted" and entry["status"] == "needs_recovery" and "EIO" in entry["write_error"]
    rec = recover(tmp_path / "s" / "short" / "episode_000.mcap")
    assert rec.messages > 0


def test_too_little_free_space_refuses_the_start(tmp_path, monkeypatch):
    cfg = load_rig(SMALL_RIG)
    task = load_task(str(SHORT_TASK))
    rate, how = estimated_bytes_per_s(cfg)
    assert how.startswith("default") and rate == 2 * 160 * 120 * 15 * 0.3 + 100_000
    need = check_free_space(tmp_path / "not" / "yet", cfg, task)  # the nearest existing folder is asked
    assert need == int(rate * task.time_limit_s * 2)
    Usage = type(shutil.disk_usage(tmp_path))
    monkeypatch.setattr(shutil, "disk_usage", lambda p: Usage(10**9, 10**9 - need + 1, need - 1))
    with pytest.raises(OutputError, match=r"not enough free space in .*MiB free.*time limit x 2"):
        check_free_space(tmp_path / "out", cfg, task)
    assert not (tmp_path / "out").exists()
    # A session's own episodes set the rate once there are some.
    measured = {"episodes": [{"bytes": 3_000_000, "wall_time_s": 10.0}, {"bytes": 10, "wall_time_s": 0.5}]}
    assert estimated_bytes_per_s(cfg, measured) == (300_000.0, "measured on this session's episodes")


def _namespace_ok() -> bool:
    if shutil.which("unshare") is None or os.geteuid() != 0:
        return False
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=1m tmpfs /mnt"], capture_output=True)
    return r.returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(not _namespace_ok(), reason="needs root and a private mount namespace for a small tmpfs")
def test_record_onto_a_small_filesystem(tmp_path):
    """Real filesystems: a 2 MiB tmpfs refuses the start; a 12 MiB one that another program fills
    mid-episode ends it aborted, with a one-line error and a file that reads back."""
    res = tmp_path / "res"
    res.mkdir()
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    py = sys.executable
    rec = (
        f"{py} -m collect record --task {SHORT_TASK} --rig {SMALL_RIG} --out {mnt}/out --session s "
        "--no-viewer --episodes 2"
    )
    script = f"""
mount -t tmpfs -o size=2m tmpfs {mnt} || exit 90
{rec} > {res}/small.out 2> {res}/small.err; echo $? > {res}/small.rc
ls -A {mnt} > {res}/small.ls
umount {mnt}; mount -t tmpfs -o size=12m tmpfs {mnt} || exit 91
(while [ ! -f {mnt}/out/s/short/episode_000.mcap ]; do sleep 0.05; done; sleep 1.2
 dd if=/dev/zero of={mnt}/filler bs=64k 2>/dev/null; echo filled > {res}/filled) &
{rec} > {res}/full.out 2> {res}/full.err; echo $? > {res}/full.rc
wait
rm -f {mnt}/filler
cp -a {mnt}/out {res}/out
"""
    r = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "sh", "-c", script],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "PYTHONUNBUFFERED": "1", "COLUMNS": "200"},
    )
    assert r.returncode == 0, r.stdout + r.stderr
    # Too small: refused in one line, nothing created.
    err = (res / "small.err").read_text()
    assert (res / "small.rc").read_text().strip() == "2" and "not enough free space" in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    print("too small:", err.strip())
    assert (res / "small.ls").read_text().strip() == ""
    # Filled mid-episode: aborted, one line, no traceback, the run stopped after that episode.
    err = (res / "full.err").read_text()
    assert (res / "filled").exists()
    assert (res / "full.rc").read_text().strip() == "2", err + (res / "full.out").read_text()
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert "aborted" in err and ("No space left" in err or "nearly full" in err), err
    print("filled mid-episode:", err.strip())
    (entry,) = json.loads((res / "out" / "s" / "session.json").read_text())["episodes"]
    assert entry["outcome"] == "aborted", entry
    path = res / "out" / "s" / "short" / "episode_000.mcap"
    if entry["status"] == "needs_recovery":
        recover(path)
    ep = read_episode(path)
    assert ep.outcome["outcome"] in ("aborted", "incomplete")
    assert ep.counts["/robot/state"] > 50  # the episode before the disk filled is there


def test_the_disk_watch_stops_the_episode_before_the_writer_runs_out(tmp_path, monkeypatch):
    from collect.clock import make_clock
    from collect.rig import build_rig

    cfg = load_rig(SMALL_RIG)
    cfg = dataclasses.replace(cfg, preview=dataclasses.replace(cfg.preview, viewer=False))
    task = load_task(str(SHORT_TASK))
    sess = Session.open(tmp_path, "s", "op", "preview", cfg)
    rig = build_rig(cfg, task, make_clock(1.0), keyboard=False)
    real = shutil.disk_usage
    calls = {"n": 0}

    def usage(p):  # plenty at the start check, then another program fills the disk
        calls["n"] += 1
        u = real(p)
        return u if calls["n"] <= 1 else type(u)(u.total, u.total - 1000, 1000)

    monkeypatch.setattr(shutil, "disk_usage", usage)
    try:
        with pytest.raises(RecordingError, match="disk is nearly full: 0.0 MiB free"):
            EpisodeManager(sess, rig, task, "preview").record_one()
    finally:
        rig.close()
    (entry,) = json.loads((tmp_path / "s" / "session.json").read_text())["episodes"]
    assert entry["outcome"] == "aborted" and entry["status"] == "recorded" and "nearly full" in entry["reason"]
    ep = read_episode(tmp_path / "s" / "short" / "episode_000.mcap")
    assert ep.outcome["outcome"] == "aborted" and ep.outcome["wall_time_s"] < 2.5  # at the first second's check
