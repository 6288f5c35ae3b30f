"""Sessions and episodes: numbering, reset, run, outcome, manifest, discard / re-record.

Layout: ``<out>/<session>/session.json`` and ``<out>/<session>/<task>/episode_NNN.mcap``.
The manifest is rewritten atomically (temp file + rename) at every change, so a crash leaves the
previous complete manifest. Episode files are created exclusively and never overwritten; a
discarded take is renamed ``episode_NNN.discarded-K.mcap`` (kept, never deleted) and its number is
used again by the next take, so kept episodes stay numbered 0, 1, 2, ... without gaps.
"""

from __future__ import annotations

import datetime as _dt
import json
import os
import re
import shutil
import socket
from dataclasses import dataclass
from pathlib import Path

from collect import __version__
from collect.clock import wall_ns
from collect.config import to_dict
from collect.episode import log as L
from collect.episode.loop import EpisodeLoop, EpisodeResult, LoopTimer, run_fixed_rate
from collect.sim.variation import episode_seed

EPISODE_RE = re.compile(r"^episode_(\d{3,})\.mcap$")
MANIFEST = "session.json"


class OutputError(RuntimeError):
    pass


class RecordingError(OutputError):
    """An episode could not be recorded to the end (the disk filled, an I/O error): it was aborted."""


# What an episode can take on disk before a session has measured its own rate: JPEG camera frames
# at 0.3 bytes a pixel (the sim's rendered views measure ~0.02, a busy real view at quality 75
# well under 0.3) and the control topics (state, targets, commands, inputs at 100 Hz).
JPEG_BYTES_PER_PIXEL = 0.3
CONTROL_BYTES_PER_S = 100_000
MiB = 1024 * 1024


def estimated_bytes_per_s(rig_cfg, manifest: dict | None = None) -> tuple[float, str]:
    """The episode's write rate: measured on the session's recorded episodes, else a conservative default."""
    rates = [
        e["bytes"] / e["wall_time_s"]
        for e in (manifest or {}).get("episodes", [])
        if e.get("bytes") and (e.get("wall_time_s") or 0) > 1.0
    ]
    if rates:
        return max(rates), "measured on this session's episodes"
    pixels = sum(c.width * c.height * c.fps for c in rig_cfg.cameras)
    return pixels * JPEG_BYTES_PER_PIXEL + CONTROL_BYTES_PER_S, "default estimate for this rig's cameras"


def _existing_parent(folder: Path) -> Path:
    folder = Path(folder).absolute()
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    return folder


def check_free_space(folder: Path, rig_cfg, task, manifest: dict | None = None) -> int:
    """Refuse to start an episode that the disk could not hold: its rate x the task's time limit x 2."""
    rate, how = estimated_bytes_per_s(rig_cfg, manifest)
    need = int(rate * task.time_limit_s * 2)
    where = _existing_parent(folder)
    free = shutil.disk_usage(where).free
    if free < need:
        raise OutputError(
            f"not enough free space in {where}: {free / MiB:.1f} MiB free, an episode of "
            f"{task.name} can take {need / MiB:.1f} MiB ({rate / MiB:.2f} MiB/s, {how}, x "
            f"{task.time_limit_s:g} s time limit x 2); free some space or use --out elsewhere"
        )
    return need


def atomic_write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w") as fh:
            json.dump(data, fh, indent=2)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)  # the previous manifest stays whole
        raise


def check_writable(folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise OutputError(f"cannot write to output folder {folder}: {exc.strerror or exc}") from None


@dataclass
class Session:
    root: Path
    manifest: dict

    @classmethod
    def open(cls, out: Path, name: str | None, operator: str, condition: str, rig_cfg) -> Session:
        check_writable(out)
        if name is None:
            stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
            name = f"{stamp}_{operator}_{condition}"
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name):
            raise OutputError(f"session name {name!r}: use letters, digits, '_', '-', '.'")
        root = out / name
        path = root / MANIFEST
        if path.exists():
            try:
                manifest = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise OutputError(f"{path}: unreadable session manifest ({exc})") from None
            if manifest.get("operator") != operator or manifest.get("condition") != condition:
                raise OutputError(
                    f"{path}: session belongs to operator {manifest.get('operator')!r}, "
                    f"condition {manifest.get('condition')!r}; start a new session"
                )
        else:
            check_writable(root)
            manifest = {
                "session": name,
                "operator": operator,
                "condition": condition,
                "created_wall_ns": wall_ns(),
                "host": socket.gethostname(),
                "collect_version": __version__,
                "rig": to_dict(rig_cfg),
                "episodes": [],
            }
        s = cls(root, manifest)
        s.save()
        return s

    @staticmethod
    def folders(paths) -> list[Path]:
        """Session folders from what a user names: a session folder itself, or a folder of them
        (the output root, ``datasets/``), whose sessions are taken in name order."""
        out = []
        for p in map(Path, paths):
            if (p / MANIFEST).is_file() or not p.is_dir():
                out.append(p)  # a session, or what Session.load refuses in one line
                continue
            inner = sorted(q for q in p.iterdir() if (q / MANIFEST).is_file())
            if not inner:
                raise OutputError(f"{p}: neither a session folder (no {MANIFEST}) nor a folder of sessions")
            out += inner
        return out

    @classmethod
    def load(cls, root: Path) -> Session:
        """An existing session folder (questionnaires, practice, export, stats)."""
        root = Path(root)
        path = root / MANIFEST
        if not path.is_file():
            raise OutputError(f"{root}: not a session folder (no {MANIFEST})")
        try:
            manifest = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise OutputError(f"{path}: unreadable session manifest ({exc})") from None
        if not isinstance(manifest, dict) or "episodes" not in manifest or "session" not in manifest:
            raise OutputError(f"{path}: not a collect session manifest")
        return cls(root, manifest)

    @property
    def name(self) -> str:
        return self.manifest["session"]

    def save(self) -> None:
        try:
            atomic_write_json(self.root / MANIFEST, self.manifest)
        except OSError as exc:
            raise OutputError(f"cannot write {self.root / MANIFEST}: {exc.strerror or exc}") from None

    def next_index(self, task: str) -> int:
        folder = self.root / task
        used = [int(m.group(1)) for p in folder.glob("episode_*.mcap") if (m := EPISODE_RE.match(p.name))]
        return max(used) + 1 if used else 0

    def entry(self, task: str, index: int) -> dict | None:
        for e in self.manifest["episodes"]:
            if e["task"] == task and e["index"] == index and e["status"] != "discarded":
                return e
        return None

    def discard(self, task: str, index: int, reason: str) -> Path:
        """Rename an episode file aside (kept) and free its number for the next take."""
        path = self.root / task / f"episode_{index:03d}.mcap"
        if not path.exists():
            raise OutputError(f"{path}: no such episode")
        k = 1
        while (target := path.with_name(f"episode_{index:03d}.discarded-{k}.mcap")).exists():
            k += 1
        os.replace(path, target)
        e = self.entry(task, index)
        if e is not None:
            e.update(status="discarded", file=str(target.relative_to(self.root)), discard_reason=reason)
        self.save()
        return target


def _camera_messages(log: L.EpisodeLog, cam, t_ns):
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration

    K = cam.intrinsics
    msg = CameraCalibration(
        frame_id=cam.name,
        width=K.width,
        height=K.height,
        distortion_model="plumb_bob",
        D=list(K.distortion),
        K=[K.fx, 0, K.cx, 0, K.fy, K.cy, 0, 0, 1],
        R=[1, 0, 0, 0, 1, 0, 0, 0, 1],
        P=[K.fx, 0, K.cx, 0, 0, K.fy, K.cy, 0, 0, 0, 1, 0],
    )
    msg.timestamp.FromNanoseconds(log.log_time(t_ns))
    log.write_proto(L.calibration_topic(cam.name), t_ns, msg)


def _image_sink(log: L.EpisodeLog, camera: str):
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage

    topic = L.image_topic(camera)

    def sink(frame) -> bool:
        if frame.jpeg is None:
            return False
        msg = CompressedImage(frame_id=camera, data=frame.jpeg, format="jpeg")
        msg.timestamp.FromNanoseconds(log.log_time(frame.t_ns))
        return log.write_image(topic, frame.t_ns, msg)

    return sink


class EpisodeManager:
    def __init__(
        self,
        session: Session,
        rig,
        task,
        condition: str,
        status: dict | None = None,
        pipeline=None,
        episode_metadata: dict | None = None,
        end_on_success: bool = False,
    ):
        """``pipeline``: what turns input into targets (default: the rig's teleop pipeline; a
        policy's for ``collect eval``); ``episode_metadata``: more of the episode's metadata (the
        policy); ``end_on_success``: end when the sim task's predicate holds."""
        self.session, self.rig, self.task, self.condition = session, rig, task, condition
        self.status = status if status is not None else {}
        self.pipeline = pipeline if pipeline is not None else rig.new_pipeline()
        self.episode_metadata = episode_metadata or {}
        self.end_on_success = end_on_success

    def record_one(self) -> tuple[EpisodeResult, Path, dict]:
        rig, task, session = self.rig, self.task, self.session
        clock = rig.clock
        index = session.next_index(task.name)
        folder = session.root / task.name
        check_free_space(folder, rig.cfg, task, session.manifest)
        check_writable(folder)
        path = folder / f"episode_{index:03d}.mcap"
        entry = {
            "task": task.name,
            "index": index,
            "file": str(path.relative_to(session.root)),
            "status": "recording",
            "started_wall_ns": wall_ns(),
        }
        session.manifest["episodes"].append(entry)
        session.save()

        self.status.update(task=task.name, episode=index, mode="RESET", elapsed_s=0.0, outcome="")
        t0 = clock.now_ns()
        sim = rig.reset_episode(episode_seed(rig.cfg.sim.seed, session.name, task.name, index), self.condition)
        rate, _ = estimated_bytes_per_s(rig.cfg, session.manifest)
        # Room for what the writer holds when the disk fills (a flush interval's data), the footer
        # and the manifest: 2 s of data, at least 4 MiB.
        log = L.EpisodeLog(path, clock, reserve_bytes=max(L.DEFAULT_RESERVE_BYTES, int(2 * rate)))
        log.metadata("session", {k: v for k, v in session.manifest.items() if k not in ("episodes", "rig")})
        log.metadata("task", to_dict(task))
        log.metadata("rig", to_dict(rig.cfg))
        log.metadata(
            "episode",
            {
                "index": index,
                "task": task.name,
                "condition": self.condition,
                "operator": session.manifest["operator"],
                "control_rate_hz": rig.cfg.control_rate_hz,
                "clock_speed": clock.speed,
                "pedal": rig.pedal.description,
                "instruction": task.instruction,
                "body_source": rig.body.description,
                "hand_source": rig.hand.description,
                "glove_map": rig.glove_map,
                "hand_collision": rig.hand_collision,
                "world": "mujoco physics" if rig.physics is not None else ("kinematic sim" if rig.world else "real"),
                **({"sim": sim} if sim else {}),
                **self.episode_metadata,
            },
        )
        for cam in rig.cameras:
            _camera_messages(log, cam, t0)
            cam.reset_counters()
            cam.set_sink(_image_sink(log, cam.name))
        log.write(L.T_EVENT, t0, {"t_ns": t0, "event": "reset", "home_q": list(rig.cfg.arm.home_q)})

        loop = EpisodeLoop(
            rig, self.pipeline, task, self.condition, log, self.status, end_on_success=self.end_on_success
        )
        timer = LoopTimer(int(1e9 / rig.cfg.control_rate_hz))
        last = {"i": 0}

        def per_second(now):
            s = timer.summary(since=last["i"])
            last["i"] = len(timer.errors_ns)
            s["dropped_frames"] = sum(c.dropped for c in rig.cameras) + log.dropped_images
            log.write(L.T_LOOP, now, s)
            self.status.update(rate_hz=s["rate_hz"], dropped=s["dropped_frames"])
            loop.report_inputs(now)
            try:  # the disk filling from elsewhere: stop cleanly before the writer runs out
                free = shutil.disk_usage(folder).free
            except OSError:
                free = None
            if free is not None and free < rate and not loop.abort_reason:
                loop.abort_reason = (
                    f"the disk is nearly full: {free / MiB:.1f} MiB free in {folder}, "
                    f"less than a second of this episode ({rate / MiB:.2f} MiB/s)"
                )

        try:
            result = run_fixed_rate(loop, clock, rig.cfg.control_rate_hz, timer, per_second)
            finished_wall_ns = wall_ns()
        finally:
            for cam in rig.cameras:
                cam.set_sink(None)
        summary = timer.summary()
        summary["dropped_frames"] = sum(c.dropped for c in rig.cameras) + log.dropped_images
        summary["camera_frames"] = {c.name: c.delivered for c in rig.cameras}
        summary["stall_events"] = loop.stall_events
        summary["inputs"] = loop.report_inputs(result.end_ns)
        summary["ik_failures"] = self.pipeline.ik_failures
        summary["self_collision_holds"] = loop.ee_safety.guards[0].rejected if loop.ee_safety.guards else 0
        summary["workspace_holds"] = loop.arm_safety.guards[0].rejected
        summary["commands_by_mode"] = {m.value: n for m, n in loop.commands_by_mode.items()}
        log.write(L.T_LOOP, result.end_ns, {**summary, "final": True})
        outcome = {
            "outcome": result.outcome,
            "reason": result.reason,
            "start_ns": result.start_ns,
            "mark_ns": result.mark_ns,
            "end_ns": result.end_ns,
            "wall_time_s": result.wall_s,
            "included_time_s": result.included_s,
            "segments": len(result.segments),
            "excluded_segments": sum(s["excluded"] for s in result.segments),
            **loop.sim_outcome(),
            **({"policy": self.pipeline.summary()} if hasattr(self.pipeline, "summary") else {}),
        }
        if getattr(self.pipeline, "intervened", False):
            outcome["intervened"] = True
        log.metadata("outcome", outcome)
        self.status["outcome"] = result.outcome
        if rig.preview is not None:
            summary["preview"] = rig.preview.stats.summary()
        log.metadata("loop", summary)
        complete = log.close()
        # From here the file is complete (summary written, fsynced): export can read it.
        entry.update(finished_wall_ns=finished_wall_ns, closed_wall_ns=wall_ns())
        entry.update(
            status="recorded",
            outcome=result.outcome,
            reason=result.reason,
            wall_time_s=result.wall_s,
            included_time_s=result.included_s,
            loop_rate_hz=summary["rate_hz"],
            missed_cycles=summary["missed_cycles"],
            dropped_frames=summary["dropped_frames"],
            bytes=log.bytes_written,
            **loop.sim_outcome(),
            **({"intervened": True} if outcome.get("intervened") else {}),
        )
        if log.error is not None:
            return self._write_failed(entry, path, log, complete, result)
        session.save()
        if loop.abort_reason:  # the disk watch stopped it: the next episode would not fit either
            raise RecordingError(
                f"episode {path.name} aborted: {loop.abort_reason}; the robot holds; "
                "the file is complete; the session manifest says so"
            )
        if result.outcome == "discarded":
            session.discard(task.name, index, result.reason)
        return result, path, summary

    def _write_failed(self, entry: dict, path: Path, log: L.EpisodeLog, complete: bool, result: EpisodeResult):
        """The log failed: say so in the manifest (if the disk lets us) and stop the run."""
        entry.update(status="recorded" if complete else "needs_recovery", write_error=log.describe_error())
        what = (
            "the file is complete"
            if complete
            else f"`collect recover {path}` gets back what was written before the failure"
        )
        try:
            self.session.save()
            manifest = "the session manifest says so"
        except OutputError as exc:
            manifest = f"the session manifest could not be updated ({exc})"
        if result.outcome == "aborted":
            head = f"episode {path.name} aborted: {log.describe_error()}; the robot holds"
        else:  # the episode had ended ({outcome}) when the file's last writes failed
            head = f"episode {path.name} ({result.outcome}) could not be finished on disk: {log.describe_error()}"
        raise RecordingError(f"{head}; {what}; {manifest}")
