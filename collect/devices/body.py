"""Mocap suit sources: VMC over OSC/UDP, the Rebocap SDK, and replay of recorded motion.

All of them produce SMPL-X ``BodyFrame``s (local axis-angle rotations of the 55 joints, root
translation, model space: x left, y up, z forward), in the order of collect/smplx.py.

- VMC (Rebocap, and many other suits, can send it): OSC messages ``/VMC/Ext/Root/Pos`` and
  ``/VMC/Ext/Bone/Pos`` (name, px, py, pz, qx, qy, qz, qw) with Unity humanoid bone names, local
  rotations in Unity's left-handed frame (x right, y up, z forward). Mirroring x turns them into
  SMPL-X axes: position (-x, y, z), quaternion (qx, -qy, -qz, qw).
- Rebocap: its Python wrapper ``rebocap_ws_sdk`` talks to the vendor's local WebSocket server; it
  is not on PyPI, so it is imported only when a rig uses it. 24 SMPL joints (0-21 are SMPL-X's),
  quaternion order and coordinate preset are config switches (to be checked on a device).
- Replay: AMASS-style .npz (SMPL-X ``poses`` (N, 165) or SMPL+H (N, 156), ``trans``, frame rate)
  and the project's own MCAP logs (``/input/body``, ``/input/glove``), played on the rig clock.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from collect.devices.streams import LatestSlot, PacketError, StreamStats, UdpFrameSource
from collect.messages import SMPLX_NUM_JOINTS, BodyFrame, GloveFrame
from collect.smplx import JOINT_INDEX

UNITY_TO_SMPLX = {
    "Hips": "pelvis",
    "Spine": "spine1",
    "Chest": "spine2",
    "UpperChest": "spine3",
    "Neck": "neck",
    "Head": "head",
    "Jaw": "jaw",
    "LeftEye": "left_eye_smplhf",
    "RightEye": "right_eye_smplhf",
    **{
        f"{side}{u}": f"{side.lower()}_{s}"
        for side in ("Left", "Right")
        for u, s in (
            ("UpperLeg", "hip"),
            ("LowerLeg", "knee"),
            ("Foot", "ankle"),
            ("Toes", "foot"),
            ("Shoulder", "collar"),
            ("UpperArm", "shoulder"),
            ("LowerArm", "elbow"),
            ("Hand", "wrist"),
        )
    },
    **{
        f"{side}{f}{u}": f"{side.lower()}_{f.lower()}{i}"
        for side in ("Left", "Right")
        for f in ("Thumb", "Index", "Middle", "Ring", "Little")
        for i, u in ((1, "Proximal"), (2, "Intermediate"), (3, "Distal"))
    },
}
for _k in list(UNITY_TO_SMPLX):  # Unity says "Little", SMPL-X says "pinky"
    UNITY_TO_SMPLX[_k] = UNITY_TO_SMPLX[_k].replace("little", "pinky")
MAX_POSITION_M = 100.0


def _finite(values, what: str) -> np.ndarray:
    try:
        a = np.asarray(values, float)
    except (TypeError, ValueError):
        raise PacketError(f"not numbers: {what}") from None
    if not np.all(np.isfinite(a)):
        raise PacketError(f"not finite: {what}")
    return a


def _unit_quat(q, what: str) -> np.ndarray:
    q = _finite(q, what)
    n = np.linalg.norm(q)
    if not 0.5 < n < 1.5:  # a rotation quaternion, give or take sender rounding
        raise PacketError(f"out of range: {what} quaternion norm {n:.3g}")
    return q / n


class VmcDecoder:
    """Accumulates VMC messages into SMPL-X local rotations; a datagram with any bone makes a frame."""

    def __init__(self):
        self.rotvec = np.zeros((SMPLX_NUM_JOINTS, 3))
        self.root = np.zeros(3)

    def feed(self, data: bytes) -> bool:
        from pythonosc.osc_packet import OscPacket, ParseError

        try:
            packet = OscPacket(data)
        except (ParseError, Exception) as exc:  # python-osc raises several types on garbage
            raise PacketError(f"not OSC: {type(exc).__name__}") from None
        updated = False
        staged_rot, staged_root = {}, None
        for tm in packet.messages:
            msg = tm.message
            if msg.address not in ("/VMC/Ext/Root/Pos", "/VMC/Ext/Bone/Pos"):
                continue
            p = msg.params
            if len(p) < 8 or not isinstance(p[0], str):
                raise PacketError(f"bad arguments: {msg.address} with {len(p)} arguments")
            pos = _finite(p[1:4], f"{p[0]} position")
            if np.any(np.abs(pos) > MAX_POSITION_M):
                raise PacketError(f"out of range: {p[0]} position {pos.tolist()}")
            q = _unit_quat(p[4:8], p[0])
            q_smplx = np.array([q[0], -q[1], -q[2], q[3]])  # mirror x: Unity -> SMPL-X axes
            if msg.address == "/VMC/Ext/Root/Pos":
                staged_root = np.array([-pos[0], pos[1], pos[2]])
                staged_rot["pelvis"] = q_smplx
            elif p[0] in UNITY_TO_SMPLX:
                staged_rot[UNITY_TO_SMPLX[p[0]]] = q_smplx
        # Apply only once the whole datagram is valid (no half-applied frames).
        for name, q in staged_rot.items():
            self.rotvec[JOINT_INDEX[name]] = Rotation.from_quat(q).as_rotvec()
            updated = True
        if staged_root is not None:
            self.root = staged_root
            updated = True
        return updated


class VmcSource(UdpFrameSource):
    name = "vmc"

    def __init__(self, clock, address: str = "127.0.0.1", port: int = 39539):
        self._decoder = VmcDecoder()
        super().__init__(clock, address, port)
        self.description = f"VMC over OSC, UDP {self.address}:{self.port}"

    def make_frame(self, data: bytes, t_ns: int, seq: int) -> BodyFrame | None:
        if not self._decoder.feed(data):
            return None
        return BodyFrame(t_ns, self._decoder.rotvec.copy(), self._decoder.root.copy(), seq)


class RebocapSource:
    """Rebocap through its SDK wrapper (``rebocap_ws_sdk``, vendor-supplied, not on PyPI).

    ``sdk_module`` can be given (tests pass a fake with the same surface); otherwise the module is
    imported here, and a missing one is a clear start-up error.
    """

    OPEN_CODES = {0: "ok", 1: "state error", 2: "cannot connect", 3: "authentication failed"}
    # Rebocap's Default preset is x left, y up, z backward (left-handed): flipping z gives SMPL-X.
    PRESET_FLIP_Z = {"default": True, "smplx": False}

    def __init__(
        self,
        clock,
        port: int = 7690,
        quat_order: str = "xyzw",
        preset: str = "default",
        sdk_module=None,
        use_global_rotation: bool = False,
    ):
        if sdk_module is None:
            try:
                import rebocap_ws_sdk as sdk_module  # type: ignore[import-not-found]
            except ImportError:
                raise RuntimeError(
                    "body.source = 'rebocap' needs the vendor's rebocap_ws_sdk Python "
                    "wrapper (not on PyPI): install it from the Rebocap SDK"
                ) from None
        if quat_order not in ("xyzw", "wxyz") or preset not in self.PRESET_FLIP_Z:
            raise ValueError(f"rebocap: quat_order {quat_order!r} / preset {preset!r} not supported")
        self.clock, self.quat_order, self.flip_z = clock, quat_order, self.PRESET_FLIP_Z[preset]
        self.stats = StreamStats()
        self._slot = LatestSlot()
        self._seq = 0
        # The wrapper's published surface: RebocapWsSdk(coordinate_type, use_global_rotation), a pose
        # callback, an exception-close callback (the app or the connection went away), open(port).
        coord = getattr(getattr(sdk_module, "CoordinateType", None), "DefaultCoordinate", 0)
        try:
            self.sdk = sdk_module.RebocapWsSdk(coordinate_type=coord, use_global_rotation=use_global_rotation)
        except TypeError:  # older copies of the wrapper take the coordinate type only
            self.sdk = sdk_module.RebocapWsSdk(coord)
        self.sdk.set_pose_msg_callback(self._on_pose)
        self.sdk.set_exception_close_callback(self._on_close)
        code = self.sdk.open(port)
        if code != 0:
            raise RuntimeError(
                f"rebocap: open({port}) returned {code} "
                f"({self.OPEN_CODES.get(code, 'unknown')}); is the Rebocap app running?"
            )
        self.description = f"Rebocap SDK, local WebSocket port {port}"

    def decode(self, trans, pose24) -> BodyFrame:
        t = _finite(trans, "trans")
        if t.shape != (3,) or np.any(np.abs(t) > MAX_POSITION_M):
            raise PacketError(f"out of range: trans {t.tolist()}")
        q = _finite(pose24, "pose24")
        if q.shape != (24, 4):
            raise PacketError(f"bad shape: pose24 {q.shape}")
        if self.quat_order == "wxyz":
            q = q[:, [1, 2, 3, 0]]
        norms = np.linalg.norm(q, axis=1)
        if np.any((norms < 0.5) | (norms > 1.5)):
            raise PacketError("out of range: pose24 quaternion norm")
        q = q / norms[:, None]
        if self.flip_z:
            q = q * np.array([-1.0, -1.0, 1.0, 1.0])
            t = t * np.array([1.0, 1.0, -1.0])
        rv = np.zeros((SMPLX_NUM_JOINTS, 3))
        rv[:22] = Rotation.from_quat(q[:22]).as_rotvec()  # SMPL 22/23 (hands) have no sensor
        self._seq += 1
        return BodyFrame(self.clock.now_ns(), rv, t, self._seq)

    def _on_close(self, _sdk) -> None:
        """The wrapper's exception-close callback: the suit's connection dropped."""
        self.stats.disconnected("disconnected: the Rebocap connection closed (app quit, suit off or network)")

    def _on_pose(self, _sdk, trans, pose24, _static_index, _timestamp):
        self.stats.packets += 1
        try:
            frame = self.decode(trans, pose24)
        except PacketError as exc:
            self.stats.reject(str(exc))
            return
        self.stats.frames += 1
        self._slot.put(frame)

    def latest(self) -> BodyFrame | None:
        return self._slot.get()

    def restart(self, t0_ns: int) -> None:
        pass  # a live stream has no start of its own

    def close(self) -> None:
        try:
            self.sdk.close()
        except Exception:
            pass


class _Replay:
    """Plays timestamped frames on the rig clock, from ``restart(t0)`` on; holds the last one."""

    def __init__(self, clock, times_s: np.ndarray, make_frame, loop: bool = False, description: str = "replay"):
        self.description = description
        if len(times_s) == 0:
            raise ValueError("replay: no frames")
        self.stats = StreamStats()  # a file has no packets to refuse: the counters stay at zero
        self.clock, self.times, self.make_frame, self.loop = clock, np.asarray(times_s, float), make_frame, loop
        self.t0_ns = clock.now_ns()
        self.duration = float(self.times[-1])

    def restart(self, t0_ns: int) -> None:
        self.t0_ns = t0_ns

    def latest(self):
        t = (self.clock.now_ns() - self.t0_ns) / 1e9
        if self.loop and self.duration > 0:
            t = math.fmod(t, self.duration)
        i = int(np.searchsorted(self.times, t, side="right")) - 1
        if i < 0:
            return None
        return self.make_frame(i, self.t0_ns + int(self.times[i] * 1e9))

    def close(self) -> None:
        pass


def amass_replay(path, clock, loop: bool = False) -> _Replay:
    """An AMASS-style motion file as a body source (SMPL-X 165 or SMPL+H 156 pose columns)."""
    with np.load(path, allow_pickle=False) as z:
        if "poses" not in z or "trans" not in z:
            raise ValueError(f"{path}: expected arrays 'poses' and 'trans' (AMASS layout)")
        poses, trans = np.asarray(z["poses"], float), np.asarray(z["trans"], float)
        fps = float(z["mocap_frame_rate"] if "mocap_frame_rate" in z else z.get("mocap_framerate", 0))
    if poses.ndim != 2 or poses.shape[1] not in (156, 165) or trans.shape != (poses.shape[0], 3):
        raise ValueError(f"{path}: poses {poses.shape} / trans {trans.shape}: expected (N, 165) or (N, 156) and (N, 3)")
    if not fps > 0 or not np.all(np.isfinite(poses)) or not np.all(np.isfinite(trans)):
        raise ValueError(f"{path}: expected a positive frame rate and finite poses")
    n = poses.shape[0]
    rv = np.zeros((n, SMPLX_NUM_JOINTS, 3))
    rv[:, :22] = poses[:, :66].reshape(n, 22, 3)
    if poses.shape[1] == 165:  # SMPL-X: jaw, eyes, then hands 75:120 / 120:165
        rv[:, 22:25] = poses[:, 66:75].reshape(n, 3, 3)
        rv[:, 25:55] = poses[:, 75:165].reshape(n, 30, 3)
    else:  # SMPL+H: hands at 66:111 / 111:156
        rv[:, 25:55] = poses[:, 66:156].reshape(n, 30, 3)
    return _Replay(
        clock,
        np.arange(n) / fps,
        lambda i, t: BodyFrame(t, rv[i], trans[i], i),
        loop,
        f"replay of {path} (AMASS, {n} frames at {fps:g} fps)",
    )


def mcap_replay(path, clock, topic: str, loop: bool = False) -> _Replay:
    """The operator input of a recorded episode (``/input/body`` or ``/input/glove``) as a source."""
    import json

    from mcap.reader import make_reader

    from collect.episode.log import T_BODY  # the recorded episode's own topic names

    frames = []
    with open(path, "rb") as fh:
        for _, _, m in make_reader(fh).iter_messages(topics=[topic], log_time_order=True):
            frames.append(json.loads(m.data))
    if not frames:
        raise ValueError(f"{path}: no {topic} messages to replay")
    t0 = frames[0]["t_ns"]
    times = np.array([(f["t_ns"] - t0) / 1e9 for f in frames])
    if topic == T_BODY:

        def make(i, t):
            f = frames[i]
            return BodyFrame(
                t,
                np.asarray(f["local_rotvec"], float).reshape(SMPLX_NUM_JOINTS, 3),
                np.asarray(f["root_trans"], float),
                i,
            )
    else:

        def make(i, t):
            f = frames[i]
            return GloveFrame(t, np.asarray(f["values_deg"], float), f.get("side", "right"), i)

    return _Replay(clock, times, make, loop, f"replay of {topic} from {path}")
