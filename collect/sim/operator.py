"""The scripted operator of the sim rig: a smooth, task-shaped motion as SMPL-X body frames and
UDCAP glove frames, plus the task's pedal actions.

A task's keyframes say where the robot's tool should go (displacements from the start pose in the
robot base frame, tool roll/pitch/yaw, hand closure). The operator turns them into what a person
in a mocap suit would produce: it solves the human arm (shoulder and elbow rotations, with part of
the reach taken by a lean of the pelvis) for each keyframe once, sets the wrist rotation that maps
to the wanted tool orientation, and interpolates local joint rotations (slerp, minimum-jerk
timing) between keyframes. The frames then go through the same teleop pipeline as a real suit's.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation, Slerp

from collect.config import Keyframe
from collect.devices.streams import StreamStats
from collect.messages import BodyFrame, GloveFrame
from collect.teleop.skeleton import JOINT_INDEX, Skeleton
from collect.teleop.wrist import WristMapper, rpy_deg_to_matrix

SHOULDER, ELBOW, WRIST = (JOINT_INDEX[n] for n in ("right_shoulder", "right_elbow", "right_wrist"))
# Where the operator holds the hand at the start, relative to the rest shoulder (model space:
# x left, y up, z forward): a little to the right, below the shoulder, in front of the body.
START_FROM_SHOULDER = np.array([-0.05, -0.30, 0.28])
LEAN_SHARE = 0.5  # share of a reach the operator takes with the body (lean, step, crouch)


def glove_values(grip: float) -> np.ndarray:
    """28 UDCAP values (deg) for a hand closed by ``grip`` (0 open .. 1 fist)."""
    v = np.zeros(28)
    for dip, pip, mcp in ((4, 5, 6), (8, 9, 10), (12, 13, 14), (16, 17, 18)):
        v[dip], v[pip], v[mcp] = 55 * grip, 75 * grip, 70 * grip
    v[0], v[1], v[2], v[3] = 40 * grip, 35 * grip, 30 * grip, 50 * grip  # thumb
    v[24] = 1.0  # wrist IMU quaternion (w, y, x, z): identity
    return v


def calibration_glove_values(t_s: float) -> np.ndarray:
    """The sim operator's calibration motion: open / close every 2 s, fingers spread and closed."""
    v = glove_values(0.5 - 0.5 * np.cos(np.pi * t_s))
    spread = 20.0 * np.sin(0.5 * np.pi * t_s)
    v[7], v[11], v[15], v[19] = spread, 0.3 * spread, -spread, -1.2 * spread  # finger yaw
    v[20], v[21], v[22] = 0.5 * spread, 0.3 * spread, -0.3 * spread  # rolls
    return v


class CalibrationGloveSource:
    """A sim glove that plays the calibration motion (for `collect calibrate glove` on the sim rig)."""

    description = "scripted UDCAP glove, calibration motion (sim operator)"

    def __init__(self, clock, period_s: float = 0.01):
        self.clock, self.period_ns = clock, int(period_s * 1e9)
        self.t0 = clock.now_ns()
        self.stats = StreamStats()

    def latest(self) -> GloveFrame:
        k = (self.clock.now_ns() - self.t0) // self.period_ns
        return GloveFrame(
            self.t0 + k * self.period_ns, calibration_glove_values(k * self.period_ns / 1e9), "right", int(k)
        )

    def restart(self, t0_ns: int) -> None:
        self.t0 = t0_ns  # the calibration motion from its beginning

    def close(self) -> None:
        pass


def _min_jerk(u):
    u = np.clip(u, 0.0, 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u)


class ScriptedOperator:
    def __init__(
        self,
        keyframes: tuple[Keyframe, ...],
        skeleton: Skeleton,
        mapper: WristMapper,
        body_rate_hz: float = 60.0,
        glove_rate_hz: float = 100.0,
    ):
        self.skeleton, self.mapper = skeleton, mapper
        self.body_period_ns = int(1e9 / body_rate_hz)
        self.glove_period_ns = int(1e9 / glove_rate_hz)
        self.keyframes = tuple(keyframes)
        self.times = np.array([k.t for k in keyframes])
        self.grips = np.array([k.grip for k in keyframes])
        self._solve(keyframes)
        self._offsets: dict = {}
        self.t0_ns = 0

    def follow(self, offsets: dict) -> None:
        """The objects' drawn displacements this episode: keyframes ``relative_to`` an object move with it."""
        import dataclasses

        key = {k: tuple(np.round(v, 9)) for k, v in offsets.items()}
        if key == self._offsets:
            return
        self._offsets = key
        moved = tuple(
            dataclasses.replace(k, pos=tuple(np.asarray(k.pos) + np.asarray(offsets.get(k.relative_to, np.zeros(3)))))
            if k.relative_to
            else k
            for k in self.keyframes
        )
        self._solve(moved)

    def _wrist_of(self, x, root):
        rv = np.zeros((55, 3))
        rv[SHOULDER], rv[ELBOW] = x[:3], x[3:6]
        return self.skeleton.joint_pose(rv, root, WRIST)[0]

    def _solve(self, keyframes):
        sk = self.skeleton
        start = sk.rest[SHOULDER] - sk.world_origin + START_FROM_SHOULDER
        # A natural guess: upper arm down and a little forward, elbow bent ~90 deg.
        x = np.array([0.0, 0.0, 1.3, 0.0, -1.5, 0.0])
        shoulders, elbows, wrists, roots = [], [], [], []
        R0 = rpy_deg_to_matrix(keyframes[0].rpy)
        for kf in keyframes:
            dp_h = self.mapper.human_displacement_for(np.asarray(kf.pos))
            root = LEAN_SHARE * dp_h  # leaning, stepping and crouching take part of the reach
            target = start + dp_h
            x_prev = x.copy()

            def residual(z, target=target, root=root, x_prev=x_prev):
                return np.concatenate([self._wrist_of(z, root) - target, 0.02 * (z - x_prev)])

            x = least_squares(residual, x, method="lm").x
            # Wrist: the local rotation whose global orientation maps to the keyframe's tool pose.
            rv = np.zeros((55, 3))
            rv[SHOULDER], rv[ELBOW] = x[:3], x[3:6]
            _, R_elbow = sk.joint_pose(rv, root, ELBOW)
            R_tool = rpy_deg_to_matrix(kf.rpy) if kf.rpy is not None else R0
            R_w = self.mapper.human_rotation_for(R_tool)
            shoulders.append(x[:3].copy())
            elbows.append(x[3:6].copy())
            wrists.append(Rotation.from_matrix(R_elbow.T @ R_w).as_rotvec())
            roots.append(root)
        self._slerps = [Slerp(self.times, Rotation.from_rotvec(np.array(v))) for v in (shoulders, elbows, wrists)]
        self.roots = np.array(roots)
        self._tabulate()

    def _tabulate(self) -> None:
        """Every body frame the suit delivers (one per body period to the last keyframe), computed in
        one vectorised pass: a frame is then a lookup, not three slerps in the control loop."""
        n = int(self.times[-1] * 1e9 // self.body_period_ns) + 2
        t = np.clip(np.arange(n) * self.body_period_ns / 1e9, self.times[0], self.times[-1])
        i = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        t_a, t_b = self.times[i], self.times[i + 1]
        tp = np.clip(t_a + (t_b - t_a) * _min_jerk((t - t_a) / (t_b - t_a)), t_a, t_b)
        self._table_rv = np.zeros((n, 55, 3))
        for j, sl in zip((SHOULDER, ELBOW, WRIST), self._slerps):
            self._table_rv[:, j] = sl(tp).as_rotvec()
        u = (tp - t_a) / (t_b - t_a)
        self._table_root = self.roots[i] + u[:, None] * (self.roots[i + 1] - self.roots[i])
        n = int(self.times[-1] * 1e9 // self.glove_period_ns) + 2
        self._table_grip = np.array(
            [self.grip_at(k * self.glove_period_ns / 1e9) for k in range(n)]
        )  # once per script, not per frame

    def _phase(self, t_s: float) -> float:
        """Keyframe time with minimum-jerk easing inside each interval."""
        t = float(np.clip(t_s, self.times[0], self.times[-1]))
        i = int(np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2))
        t_a, t_b = self.times[i], self.times[i + 1]
        tp = t_a + (t_b - t_a) * float(_min_jerk((t - t_a) / (t_b - t_a)))
        return min(max(tp, t_a), t_b), i  # rounding must not step past the last keyframe

    def body_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        tp, i = self._phase(t_s)
        rv = np.zeros((55, 3))
        for j, sl in zip((SHOULDER, ELBOW, WRIST), self._slerps):
            rv[j] = sl([tp])[0].as_rotvec()
        u = (tp - self.times[i]) / (self.times[i + 1] - self.times[i])
        root = self.roots[i] + u * (self.roots[i + 1] - self.roots[i])
        return rv, root

    def grip_at(self, t_s: float) -> float:
        tp, _ = self._phase(t_s)
        return float(np.interp(tp, self.times, self.grips))

    def restart(self, t0_ns: int) -> None:
        self.t0_ns = t0_ns

    def body_frame(self, now_ns: int) -> BodyFrame:
        """The newest body frame a 60 fps suit would have delivered by ``now_ns``."""
        k = max(0, (now_ns - self.t0_ns) // self.body_period_ns)
        t_ns = self.t0_ns + k * self.body_period_ns
        j = min(int(k), len(self._table_rv) - 1)  # past the last keyframe the operator holds still
        return BodyFrame(t_ns, self._table_rv[j].copy(), self._table_root[j].copy(), seq=int(k))

    def glove_frame(self, now_ns: int, side: str = "right") -> GloveFrame:
        k = max(0, (now_ns - self.t0_ns) // self.glove_period_ns)
        t_ns = self.t0_ns + k * self.glove_period_ns
        grip = float(self._table_grip[min(int(k), len(self._table_grip) - 1)])
        return GloveFrame(t_ns, glove_values(grip), side, seq=int(k))


class ScriptedBodySource:
    description = "scripted SMPL-X body (sim operator)"

    def __init__(self, operator: ScriptedOperator, clock):
        self.operator, self.clock = operator, clock
        self.stats = StreamStats()

    def latest(self) -> BodyFrame:
        return self.operator.body_frame(self.clock.now_ns())

    def restart(self, t0_ns: int) -> None:
        pass  # the scripted operator restarts itself (Rig.start_script)

    def close(self) -> None:
        pass


class ScriptedHandSource:
    """The sim glove speaks UDCAP: each frame is encoded as a UDCAP packet and decoded by the same
    decoder as the real glove's packets, so the sim rig exercises the real input path."""

    description = "scripted UDCAP glove (sim operator)"

    def __init__(self, operator: ScriptedOperator, clock, side: str = "right"):
        self.operator, self.clock, self.side = operator, clock, side
        self.stats = StreamStats()
        self._last: GloveFrame | None = None

    def latest(self) -> GloveFrame:
        from collect.devices import udcap

        frame = self.operator.glove_frame(self.clock.now_ns(), self.side)
        if self._last is None or frame.seq != self._last.seq:
            self.stats.packets += 1
            if self._last is not None and np.array_equal(frame.values_deg, self._sent):
                frame.values_deg = self._last.values_deg  # the same packet as the last: the same decode
            else:
                self._sent = frame.values_deg
                frame.values_deg = udcap.decode(udcap.encode(frame.values_deg, self.side), self.side)
            self.stats.frames += 1
            self._last = frame
        return self._last

    def restart(self, t0_ns: int) -> None:
        pass  # the scripted operator restarts itself (Rig.start_script)

    def close(self) -> None:
        pass
