"""MCAP sessions -> one LeRobot v3.0 dataset, through lerobot's own writer.

Per recorded episode, one LeRobot episode made only of the included segments (aligned and
continuous teleop; preview segments are cut out), sampled at the dataset fps on each segment's own
clock and laid end to end, so the LeRobot episode is continuous (its timestamps are frame_index /
fps, set by the writer). Each frame holds, at its sample time t,
- ``observation.state``: the measured arm + end-effector joints (``/robot/state``);
- ``action``: what the robot was told to do over the next frame interval: the newest command sent
  (``/robot/command``) before t + 1/fps, within the segment (the last frame of a segment takes the
  segment's last command; before the segment's first command, the state: the robot holds);
- ``observation.images.<camera>``: the camera's JPEG, decoded;
plus ``next.success`` and ``next.done`` (true on the last frame; success only if the episode's
outcome is success). The task instruction is the LeRobot task. Episode-level columns (outcome,
success, wall and included times, operator, condition, session, source file) are added to
``meta/episodes``; the sessions' questionnaires and practice times go to ``meta/collect_*.parquet``
and what was included or skipped, and why, to ``meta/collect_export.json``.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from collect.episode.log import T_COMMAND, T_SEGMENT, T_SIM_TASK, T_STATE, camera_of, image_topic
from collect.episode.reader import EpisodeFileError, read_episode
from collect.export import lerobot_compat

# lerobot's software codecs. The default is h264 at x264's ultrafast preset rather than lerobot's
# libsvtav1: with lerobot's GOP of 2 AV1 is several times slower to encode on a CPU, and h264 decodes in
# every LeRobot reader; `collect bench export` compares them (docs/benchmarks.md).
VCODECS = ("h264", "libsvtav1", "hevc")
X264_PRESETS = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower", "veryslow")
DEFAULT_VCODEC = "h264"


class ExportError(RuntimeError):
    pass


@dataclass
class Candidate:
    session: str
    session_root: Path
    path: Path
    manifest_entry: dict | None
    operator: str
    condition: str
    task: str
    included: bool = False
    reason: str = ""
    outcome: str = ""
    frames: int = 0
    episode_index: int | None = None


@dataclass
class ExportReport:
    out: Path
    fps: int
    episodes: list[Candidate] = field(default_factory=list)
    frames: int = 0
    recorded_s: float = 0.0  # wall time of the exported episodes
    included_s: float = 0.0

    def to_dict(self) -> dict:
        return {
            "out": str(self.out),
            "fps": self.fps,
            "frames": self.frames,
            "recorded_s": round(self.recorded_s, 3),
            "included_s": round(self.included_s, 3),
            "episodes": [
                {
                    "session": c.session,
                    "file": str(c.path),
                    "operator": c.operator,
                    "condition": c.condition,
                    "task": c.task,
                    "outcome": c.outcome,
                    "included": c.included,
                    "reason": c.reason,
                    "frames": c.frames,
                    "lerobot_episode_index": c.episode_index,
                }
                for c in self.episodes
            ],
        }


def discover(sessions: list[Path]) -> tuple[list[Candidate], list[dict]]:
    """Every episode file of the sessions (manifest entries and stray files alike), and the sessions'
    manifests. Discarded takes are listed as such, never silently left out."""
    from collect.episode.manager import OutputError, Session

    out, manifests = [], []
    try:
        sessions = Session.folders(sessions)
    except OutputError as exc:
        raise ExportError(str(exc)) from None
    for root in sessions:
        try:
            s = Session.load(root)
        except OutputError as exc:
            raise ExportError(str(exc)) from None
        manifests.append(s.manifest)
        seen = set()
        for e in s.manifest["episodes"]:
            path = s.root / e["file"]
            seen.add(path.resolve())
            out.append(Candidate(s.name, s.root, path, e, s.manifest["operator"], s.manifest["condition"], e["task"]))
        for path in sorted(s.root.glob("*/episode_*.mcap")):  # files the manifest does not know
            if path.resolve() not in seen:
                out.append(
                    Candidate(
                        s.name, s.root, path, None, s.manifest["operator"], s.manifest["condition"], path.parent.name
                    )
                )
    return out, manifests


def _stream(reader, topics):
    for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
        yield channel.topic, message


class EpisodeData:
    """The streams of one episode file that a dataset needs, as arrays on one time axis (clock ns)."""

    def __init__(self, path: Path, cameras: list[str], episode=None):
        from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
        from mcap.reader import make_reader

        self.ep = episode if episode is not None else read_episode(path)
        offset = None
        state_t, state, cmd_t, cmd_arm, cmd_ee = [], [], [], [], []
        self.images: dict[str, tuple[list, list]] = {c: ([], []) for c in cameras}
        topics = [T_STATE, T_COMMAND, T_SEGMENT, T_SIM_TASK] + [image_topic(c) for c in cameras]
        sim_t, sim_rows = [], []
        with open(path, "rb") as fh:
            reader = make_reader(fh)
            for topic, m in _stream(reader, topics):
                if topic == T_SEGMENT:
                    rec = json.loads(m.data)
                    offset = m.log_time - rec["end_ns"]  # log time = clock time + offset
                    continue
                if topic == T_STATE:
                    rec = json.loads(m.data)
                    state_t.append(m.log_time)
                    state.append(np.concatenate([rec["arm_q"], rec["ee_q"]]))
                elif topic == T_COMMAND:
                    rec = json.loads(m.data)
                    cmd_t.append(m.log_time)
                    cmd_arm.append(rec.get("arm_q"))
                    cmd_ee.append(rec.get("ee_q"))
                elif topic == T_SIM_TASK:
                    sim_t.append(m.log_time)
                    sim_rows.append(json.loads(m.data).get("objects", {}))
                else:
                    cam = camera_of(topic)
                    img = CompressedImage.FromString(m.data)
                    ts, data = self.images[cam]
                    ts.append(m.log_time)
                    data.append(img.data)
        if offset is None:
            raise EpisodeFileError(f"{path}: no segment records")
        if not state:
            raise EpisodeFileError(f"{path}: no {T_STATE} messages")
        self.offset = offset
        self.state_t, self.state = np.array(state_t), np.array(state, np.float32)
        # The physics sim rig's object poses (x, y, z, qw, qx, qy, qz each), in the first record's order.
        self.sim_names = list(sim_rows[0]) if sim_rows else []
        self.sim_t = np.array(sim_t)
        self.sim_state = (
            np.array([[v for n in self.sim_names for v in row.get(n, [np.nan] * 7)] for row in sim_rows], np.float32)
            if sim_rows
            else np.zeros((0, 0), np.float32)
        )
        self.n_arm = len(_rig_of(self.ep).get("arm", {}).get("home_q", [])) or 6
        # Commands: arm and hand may be sent separately (one of them held by safety): keep each
        # part's newest value, starting from the measured state.
        arm, ee = self.state[0][: self.n_arm].copy(), self.state[0][self.n_arm :].copy()
        actions = []
        for a, e in zip(cmd_arm, cmd_ee):
            if a is not None:
                arm = np.asarray(a, np.float32)
            if e is not None:
                ee = np.asarray(e, np.float32)
            actions.append(np.concatenate([arm, ee]))
        self.cmd_t = np.array(cmd_t)
        self.actions = np.array(actions, np.float32) if actions else np.zeros((0, self.state.shape[1]), np.float32)

    def environment_state(self, t: float) -> np.ndarray:
        """The objects' poses at log time ``t`` (the newest /sim/task record before it)."""
        return self.sim_state[self._latest(self.sim_t, np.array([t]))[0]]

    def segment_samples(self, fps: int) -> list[tuple[np.ndarray, float, float]]:
        """Per included segment: its sample times (log ns, start + k / fps while before the end),
        its start and its end."""
        out = []
        step = 1e9 / fps
        for seg in self.ep.included_segments():
            s, e = seg["start_ns"] + self.offset, seg["end_ns"] + self.offset
            n = int(np.ceil((e - s) / step))
            if n > 0:
                out.append((s + np.arange(n) * step, s, e))
        return out

    def sample_times(self, fps: int) -> list[np.ndarray]:
        return [times for times, _, _ in self.segment_samples(fps)]

    def action_indices(self, times: np.ndarray, start: float, end: float, fps: int) -> np.ndarray:
        """The action of the frame at ``t``: the newest command sent before t + 1/fps (what the
        robot is told to do over the next frame interval, as LeRobot's recorder pairs them), never
        past the segment's end and never from before its start. -1: none sent in the segment yet
        (the robot holds where it is)."""
        if not len(self.cmd_t):
            return np.full(len(times), -1)
        upper = np.minimum(times + 1e9 / fps - 1, end)
        idx = np.searchsorted(self.cmd_t, upper, side="right") - 1
        ok = (idx >= 0) & (self.cmd_t[np.clip(idx, 0, None)] >= start)
        return np.where(ok, idx, -1)

    @staticmethod
    def _latest(ts: np.ndarray, t: np.ndarray) -> np.ndarray:
        return np.clip(np.searchsorted(ts, t, side="right") - 1, 0, max(len(ts) - 1, 0))

    def frames(
        self, fps: int, cameras: list[str], lookahead: int = 12, image_size: tuple[int, int] | None = None
    ) -> Iterator[tuple]:
        """Yield (t_log_ns, state, action, {camera: rgb}) per sample time of every included segment.
        The JPEGs are decoded (and resized to ``image_size``, width x height) ``lookahead`` frames
        ahead on a thread pool (OpenCV releases the GIL, so this overlaps the encoders)."""
        from collections import deque
        from concurrent.futures import ThreadPoolExecutor

        import cv2

        def decode(c: str, j: int) -> np.ndarray:
            bgr = cv2.imdecode(np.frombuffer(self.images[c][1][j], np.uint8), cv2.IMREAD_COLOR)
            if bgr is None:
                raise EpisodeFileError(f"{self.ep.path}: camera {c} frame {j} is not a decodable image")
            if image_size is not None and (bgr.shape[1], bgr.shape[0]) != tuple(image_size):
                bgr = cv2.resize(bgr, tuple(image_size), interpolation=cv2.INTER_AREA)  # area: no aliasing
            return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

        def samples():
            for times, start, end in self.segment_samples(fps):
                si = self._latest(self.state_t, times)
                ai = self.action_indices(times, start, end, fps)
                cam_idx = {c: self._latest(np.array(self.images[c][0]), times) for c in cameras}
                for k, t in enumerate(times):
                    state = self.state[si[k]]
                    action = state if ai[k] < 0 else self.actions[ai[k]]  # none yet: the robot holds
                    yield t, state, action, {c: int(cam_idx[c][k]) for c in cameras}

        with ThreadPoolExecutor(max(1, min(4, os.cpu_count() or 1))) as pool:
            futures: dict[tuple[str, int], object] = {}  # frames repeat when the camera is slower than fps
            window: deque = deque()

            def submit(item):
                for c, j in item[3].items():
                    if (c, j) not in futures:
                        futures[(c, j)] = pool.submit(decode, c, j)
                window.append(item)

            it = samples()
            for item in it:
                submit(item)
                if len(window) >= lookahead:
                    break
            while window:
                t, state, action, idx = window.popleft()
                imgs = {c: futures[(c, j)].result() for c, j in idx.items()}
                nxt = next(it, None)
                if nxt is not None:
                    submit(nxt)
                # Forget decoded frames no queued sample needs (frames only move forward).
                keep = {(c, j) for w in window for c, j in w[3].items()}
                for key in [k for k in futures if k not in keep]:
                    del futures[key]
                yield t, state, action, imgs


def _names(rig: dict) -> tuple[list[str], list[str]]:
    arm = [f"arm_joint{i}" for i in range(1, 7)]
    kind = rig.get("end_effector", {}).get("kind", "leap")
    ee = [f"hand_joint{i}" for i in range(16)] if kind == "leap" else [kind]
    return arm, ee


def _rig_of(ep) -> dict:
    return ep.metadata.get("rig", {})


def _check_encoding_options(vcodec: str, video_preset: str | None, fast_encoder: bool) -> None:
    if vcodec not in VCODECS:
        raise ExportError(f"unknown video codec {vcodec!r}; choose one of {', '.join(VCODECS)}")
    if video_preset is not None:
        if vcodec == "libsvtav1" and not (str(video_preset).isdigit() and 0 <= int(video_preset) <= 13):
            raise ExportError(f"--video-preset {video_preset!r}: libsvtav1 takes 0 (slowest) .. 13 (fastest)")
        if vcodec in ("h264", "hevc") and video_preset not in X264_PRESETS:
            raise ExportError(f"--video-preset {video_preset!r}: {vcodec} takes one of {', '.join(X264_PRESETS)}")
        if not fast_encoder:
            raise ExportError("--video-preset needs our encoder (lerobot's own sets its preset itself)")


def _quiet_libraries() -> None:
    """Local only, and only our progress bars: no Hub access, no encoder banners."""
    import warnings

    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # local only: never reach for the Hub
    os.environ.setdefault("SVT_LOG", "1")  # the AV1 encoder's banner: errors only
    try:
        import av

        import datasets

        av.logging.set_level(av.logging.ERROR)  # FFmpeg's muxer notes
        datasets.disable_progress_bars()  # ours are the rich bars
    except (ImportError, AttributeError):
        pass
    # lerobot's stats of our bool features (next.success / next.done) convert them to uint8, and say so.
    warnings.filterwarnings("ignore", message="Converting input from bool", category=RuntimeWarning)


def choose_episodes(
    candidates: list[Candidate],
    only_success: bool = False,
    conditions: list[str] | None = None,
    operators: list[str] | None = None,
    tasks: list[str] | None = None,
) -> dict[Path, object]:
    """Decide for each candidate whether it goes in, with a reason either way; returns the
    episodes read on the way (path -> Episode), so that each file's summary is read once."""
    read = {}
    for c in candidates:
        e = c.manifest_entry
        if e is not None and e.get("status") == "discarded":
            c.reason = f"discarded take ({e.get('discard_reason', 'no reason given')})"
            continue
        if conditions and c.condition not in conditions:
            c.reason = f"condition {c.condition} not selected"
            continue
        if operators and c.operator not in operators:
            c.reason = f"operator {c.operator} not selected"
            continue
        if tasks and c.task not in tasks:
            c.reason = f"task {c.task} not selected"
            continue
        try:
            ep = read_episode(c.path)
            read[c.path] = ep
        except EpisodeFileError as exc:
            c.reason = f"unreadable: {exc}"
            continue
        c.outcome = ep.outcome.get("outcome", "")
        if c.outcome not in ("success", "failure"):
            c.reason = f"outcome {c.outcome or 'missing'} (not a finished episode)"
            continue
        if only_success and c.outcome != "success":
            c.reason = "failure (only successful episodes selected)"
            continue
        if not ep.included_segments():
            c.reason = "no included segments"
            continue
        c.included = True
        c.reason = "included"
    return read


@dataclass
class DatasetLayout:
    """What every episode of the dataset must share: fps, cameras and their image shapes, the
    joint names, and the LeRobot features built from them."""

    fps: int
    cameras: list[str]
    shapes: dict[str, tuple[int, int, int]]
    names: list[str]
    robot_type: str
    features: dict
    action_space: str = "joint"
    image_size: tuple[int, int] | None = None  # (width, height) the images are resized to
    kin: object = None  # the arm's kinematics, for action_space = "ee"
    n_arm: int = 6

    @property
    def dim(self) -> int:
        return len(self.names)


ACTION_SPACES = ("joint", "ee")
# The tool pose as a policy reads it: position (m, robot base frame) and the 6D rotation of Zhou et
# al. (2019): the first two columns of R_base_tool, continuous where Euler angles and quaternions are not.
EE_ACTION_NAMES = ["tool.x", "tool.y", "tool.z", "tool.r00", "tool.r10", "tool.r20", "tool.r01", "tool.r11", "tool.r21"]
ACTION_SEMANTICS = (
    "what the robot was told to do over the next frame interval: the newest command sent before "
    "t + 1/fps, within the frame's segment (the segment's last command on its last frame; the "
    "measured state before its first command)"
)
ACTION_CONVENTIONS = {
    "joint": "arm joint targets (rad) then end-effector joint targets, as commanded",
    "ee": "tool position (m, robot base frame), tool rotation as 6D (first two columns of R_base_tool, "
    "column-major: r00 r10 r20 r01 r11 r21; Zhou et al. 2019), then end-effector joint targets; the "
    "pose is the forward kinematics of the commanded arm joints",
}


def ee_action(kin, joint_action: np.ndarray, n_arm: int) -> np.ndarray:
    """A joint-space action as the tool pose (position + 6D rotation) and the end-effector joints."""
    pos, R = kin.fk(np.asarray(joint_action[:n_arm], float))
    return np.concatenate([pos, R[:, 0], R[:, 1], joint_action[n_arm:]]).astype(np.float32)


def dataset_layout(
    probe: EpisodeData,
    fps: int | None = None,
    with_sim_state: bool = False,
    image_size: tuple[int, int] | None = None,
    action_space: str = "joint",
) -> DatasetLayout:
    """The dataset's shape from its first episode. ``with_sim_state``: LeRobot's
    ``observation.environment_state``, the physics sim rig's object poses; ``image_size``: (width,
    height) every image is resized to; ``action_space``: ``joint`` or ``ee`` (ACTION_CONVENTIONS)."""
    import cv2

    first = probe.ep
    rig = _rig_of(first)
    cameras = list(probe.images)
    cam_fps = [float(c.get("fps", 30)) for c in rig.get("cameras", [])] or [30.0]
    fps = int(fps or round(min(cam_fps)))
    arm_names, ee_names = _names(rig)
    dim = probe.state.shape[1]
    if dim != len(arm_names) + len(ee_names):
        arm_names, ee_names = arm_names[:6], [f"ee_joint{i}" for i in range(dim - 6)]
    names = arm_names + ee_names
    shapes = {}
    for cam in cameras:
        _, data = probe.images[cam]
        if not data:
            raise ExportError(f"{first.path}: camera {cam} has no frames")
        h, w = cv2.imdecode(np.frombuffer(data[0], np.uint8), cv2.IMREAD_COLOR).shape[:2]
        shapes[cam] = (h, w, 3) if image_size is None else (image_size[1], image_size[0], 3)
    if action_space not in ACTION_SPACES:
        raise ExportError(f"--action-space {action_space!r}: expected one of {', '.join(ACTION_SPACES)}")
    n_arm = len(arm_names)
    kin = None
    action_names = names
    if action_space == "ee":
        from collect.robots.models import ArmKinematics

        arm = rig.get("arm", {})
        kin = ArmKinematics.from_config(arm.get("model", "xarm6"), tuple(arm.get("tool_offset_m", (0.0, 0.0, 0.0))))
        action_names = EE_ACTION_NAMES + ee_names
    features = {
        "observation.state": {"dtype": "float32", "shape": (dim,), "names": names},
        "action": {"dtype": "float32", "shape": (len(action_names),), "names": action_names},
        "next.success": {"dtype": "bool", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
        # Where each frame comes from: seconds since the start of its recording (the MCAP's
        # clock), so any frame can be traced back to its segment.
        "source_time_s": {"dtype": "float32", "shape": (1,), "names": None},
    }
    if with_sim_state:
        if not probe.sim_names:
            raise ExportError(f"{first.path}: --with-sim-state needs episodes from the physics sim rig (no /sim/task)")
        features["observation.environment_state"] = {
            "dtype": "float32",
            "shape": (7 * len(probe.sim_names),),
            "names": [f"{n}.{c}" for n in probe.sim_names for c in ("x", "y", "z", "qw", "qx", "qy", "qz")],
        }
    for cam in cameras:
        features[f"observation.images.{cam}"] = {
            "dtype": "video",
            "shape": shapes[cam],
            "names": ["height", "width", "channels"],
        }
    robot_type = f"{rig.get('arm', {}).get('model', 'xarm6')}_{rig.get('end_effector', {}).get('kind', 'leap')}"
    return DatasetLayout(fps, cameras, shapes, names, robot_type, features, action_space, image_size, kin, n_arm)


def check_no_frames_dropped(ds, path: Path) -> None:
    """Refuse to save an episode whose video lost frames (its frames would no longer match the
    table's rows)."""
    dropped = lerobot_compat.dropped_frames(ds)
    if dropped:
        raise ExportError(
            f"{path}: lerobot's video encoder dropped frames {dropped}; nothing of this "
            "episode was saved (the recording is untouched)"
        )


def write_episode(ds, c: Candidate, data: EpisodeData, layout: DatasetLayout, fast, progress=None) -> dict:
    """One recorded episode's included frames into the dataset, saved as one LeRobot episode;
    returns its row of episode-level columns."""
    fps, cameras = layout.fps, layout.cameras
    task = data.ep.metadata.get("task", {}).get("instruction") or c.task
    n = sum(len(t) for t in data.sample_times(fps))
    success = data.ep.outcome.get("outcome") == "success"
    bar = progress.add_task(f"{c.session}/{c.path.name}", total=n) if progress else None
    if fast is not None:
        fast.episode_length = n  # image statistics on lerobot's sample of the episode's frames
    t0 = data.ep.outcome.get("start_ns", data.ep.segments[0]["start_ns"]) + data.offset
    for k, (t, state, action, imgs) in enumerate(data.frames(fps, cameras, image_size=layout.image_size)):
        last = k == n - 1
        if layout.action_space == "ee":
            action = ee_action(layout.kin, action, layout.n_arm)
        frame = {
            **(
                {"observation.environment_state": data.environment_state(t)}
                if "observation.environment_state" in layout.features
                else {}
            ),
            "observation.state": state,
            "action": action,
            "next.success": np.array([success and last]),
            "next.done": np.array([last]),
            "source_time_s": np.array([(t - t0) / 1e9], np.float32),
            "task": task,
        }
        for cam in cameras:
            if imgs[cam].shape != layout.shapes[cam]:
                raise ExportError(f"{c.path}: camera {cam} changed size to {imgs[cam].shape}")
            frame[f"observation.images.{cam}"] = imgs[cam]
        if fast is None:  # lerobot's encoder drops frames on a full queue; ours blocks
            lerobot_compat.wait_for_encoders(ds)
        try:
            ds.add_frame(frame)
        except RuntimeError as exc:  # an encoder thread failed: say which episode, stop cleanly
            raise ExportError(f"{c.path}: video encoding failed ({exc}); the recording is untouched") from None
        if bar is not None and k % 10 == 0:
            progress.update(bar, completed=k + 1)
    check_no_frames_dropped(ds, c.path)
    try:
        with lerobot_compat.no_image_embedding(layout.features):
            ds.save_episode()
    except RuntimeError as exc:
        raise ExportError(f"{c.path}: video encoding failed ({exc}); the recording is untouched") from None
    if bar is not None:
        progress.update(bar, completed=n)
    o = data.ep.outcome
    c.frames = n
    return {
        "success": success,
        "outcome": o.get("outcome"),
        "wall_time_s": float(o.get("wall_time_s", 0.0)),
        "included_time_s": float(o.get("included_time_s", 0.0)),
        "operator": c.operator,
        "condition": c.condition,
        "session": c.session,
        "collect_task": c.task,
        "source_mcap": str(c.path),
    }


def export_lerobot(
    sessions: list[Path],
    out: Path,
    fps: int | None = None,
    repo_id: str | None = None,
    only_success: bool = False,
    conditions: list[str] | None = None,
    operators: list[str] | None = None,
    tasks: list[str] | None = None,
    overwrite: bool = False,
    progress=None,
    streaming: bool = True,
    vcodec: str = DEFAULT_VCODEC,
    fast_encoder: bool = True,
    video_preset: str | None = None,
    with_sim_state: bool = False,
    image_size: tuple[int, int] | None = None,
    cameras: list[str] | None = None,
    action_space: str = "joint",
) -> ExportReport:
    """``streaming``: frames go straight to video encoder threads (no PNG files on the way; the
    benchmark compares both). ``fast_encoder``: those threads are ``video.FastVideoEncoder``
    rather than lerobot's own ``StreamingVideoEncoder`` (same interface and output; see there).
    ``vcodec``: one of lerobot's codecs (``VCODECS``); see ``DEFAULT_VCODEC`` for why h264 is the
    default. ``video_preset``: the encoder's speed preset (x264's names for h264/hevc, 0-13 for
    libsvtav1; default ``video.H264_PRESET`` / 12), with ``fast_encoder`` only. ``cameras``: the
    views to export (None: every recorded one; []: none, a state-only dataset)."""
    from concurrent.futures import ThreadPoolExecutor

    _check_encoding_options(vcodec, video_preset, fast_encoder)
    try:
        lerobot_compat.check_lerobot()
    except lerobot_compat.LerobotVersionError as exc:
        raise ExportError(str(exc)) from None
    _quiet_libraries()
    out = Path(out)
    if out.exists():
        if not overwrite:
            raise ExportError(f"{out} exists; choose another --out or pass --overwrite")
        shutil.rmtree(out)
    candidates, manifests = discover([Path(s) for s in sessions])
    read = choose_episodes(candidates, only_success, conditions, operators, tasks)
    chosen = [c for c in candidates if c.included]
    if not chosen:
        raise ExportError("nothing to export:\n" + "\n".join(f"  {c.path}: {c.reason}" for c in candidates))

    first = read[chosen[0].path]
    recorded = sorted(c for c in map(camera_of, first.counts) if c is not None)
    if cameras == []:  # --cameras none: a state-only dataset
        pass
    elif cameras:
        missing = [c for c in cameras if c not in recorded]
        if missing:
            raise ExportError(f"--cameras {','.join(missing)}: not recorded; the episodes have {', '.join(recorded)}")
        cameras = list(dict.fromkeys(cameras))
    else:
        cameras = recorded
    probe = EpisodeData(chosen[0].path, cameras, first)
    layout = dataset_layout(probe, fps, with_sim_state, image_size, action_space)
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset.create(
        repo_id or f"local/{out.name}",
        layout.fps,
        layout.features,
        root=out,
        robot_type=layout.robot_type,
        use_videos=bool(cameras),
        streaming_encoding=streaming and bool(cameras),
        image_writer_threads=0 if streaming else 4,
        vcodec=vcodec,
    )
    fast = None
    if streaming and cameras and fast_encoder:
        from collect.export.video import FastVideoEncoder

        fast = FastVideoEncoder(
            layout.fps, vcodec, preset=video_preset, threads=max(1, (os.cpu_count() or 1) // len(cameras))
        )
        lerobot_compat.install_encoder(ds, fast)
    report = ExportReport(out, layout.fps, candidates)
    episode_rows = []
    # The next episode's MCAP is parsed on a thread while this one encodes (the parse is Python and
    # holds the GIL, but the main thread mostly waits for the encoders then).
    reader = ThreadPoolExecutor(1, thread_name_prefix="mcap-read")
    pending = (
        {chosen[1].path: reader.submit(EpisodeData, chosen[1].path, cameras, read[chosen[1].path])}
        if len(chosen) > 1
        else {}
    )
    try:
        for k_ep, c in enumerate(chosen):
            if k_ep + 2 < len(chosen):
                nxt = chosen[k_ep + 2].path
                pending[nxt] = reader.submit(EpisodeData, nxt, cameras, read[nxt])
            try:
                data = probe if c is chosen[0] else pending.pop(c.path).result()
            except EpisodeFileError as exc:
                c.included, c.reason = False, f"unreadable: {exc}"
                continue
            if with_sim_state and data.sim_names != probe.sim_names:
                c.included, c.reason = False, "its sim objects differ from the dataset's"
                continue
            if data.state.shape[1] != layout.dim or any(not data.images[cam][0] for cam in cameras):
                c.included, c.reason = False, "features differ from the dataset's (robot or cameras changed)"
                continue
            row = write_episode(ds, c, data, layout, fast, progress)
            c.episode_index = len(episode_rows)
            episode_rows.append({"episode_index": c.episode_index, **row})
            report.frames += c.frames
            report.recorded_s += row["wall_time_s"]
            report.included_s += row["included_time_s"]
    finally:
        for f in pending.values():
            f.cancel()
        reader.shutdown(wait=True)
        ds.finalize()
    _add_episode_columns(out, episode_rows)
    _describe_conventions(out, layout)
    _write_study_tables(out, manifests)
    (out / "meta" / "collect_export.json").write_text(json.dumps(report.to_dict(), indent=1))
    return report


def _describe_conventions(root: Path, layout: DatasetLayout) -> None:
    """The action's meaning, its space and the image size, in meta/info.json beside LeRobot's keys."""
    path = root / "meta" / "info.json"
    info = json.loads(path.read_text())
    info["features"]["action"]["description"] = f"{ACTION_SEMANTICS}; {ACTION_CONVENTIONS[layout.action_space]}"
    info["collect"] = {
        "action_semantics": ACTION_SEMANTICS,
        "action_space": layout.action_space,
        "action_convention": ACTION_CONVENTIONS[layout.action_space],
        "image_size": list(layout.image_size) if layout.image_size else None,
        "cameras": layout.cameras,
    }
    path.write_text(json.dumps(info, indent=4))


def _add_episode_columns(root: Path, rows: list[dict]) -> None:
    """Outcome, success, timings, operator, condition beside LeRobot's own episode metadata."""
    import pandas as pd

    if not rows:
        return
    extra = pd.DataFrame(rows).set_index("episode_index")
    for f in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        df = pd.read_parquet(f)
        for col in extra.columns:
            df[col] = df["episode_index"].map(extra[col])
        df.to_parquet(f, index=False)


def _write_study_tables(root: Path, manifests: list[dict]) -> None:
    import pandas as pd

    q_rows, p_rows = [], []
    for m in manifests:
        for q in m.get("questionnaires", []):
            q_rows.append(
                {
                    "session": m["session"],
                    "operator": q["operator"],
                    "condition": q["condition"],
                    "task": q["task"],
                    "wall_ns": q["wall_ns"],
                    **q["answers"],
                }
            )
        for p in m.get("practice", []):
            p_rows.append({"session": m["session"], **p})
    if q_rows:
        pd.DataFrame(q_rows).to_parquet(root / "meta" / "collect_questionnaires.parquet", index=False)
    if p_rows:
        pd.DataFrame(p_rows).to_parquet(root / "meta" / "collect_practice.parquet", index=False)
