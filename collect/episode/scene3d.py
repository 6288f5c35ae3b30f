"""The robot and the task's objects as Foxglove 3D messages, so an episode opens in Foxglove's 3D
panel with them moving: a ``foxglove.SceneUpdate`` of their shapes once per episode (each shape in
a frame of its own), then ``foxglove.FrameTransforms`` of those frames as they move.

Frames: ``base`` (the robot base), ``robot/<arm|hand>/<joint>`` (a joint frame of the arm or the
hand, its parts' meshes fixed in it), ``object/<name>`` (a scene object or ball, its primitives
fixed in it).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

BASE = "base"


def _pose(msg, T: np.ndarray) -> None:
    q = Rotation.from_matrix(T[:3, :3]).as_quat()  # x, y, z, w
    msg.position.x, msg.position.y, msg.position.z = (float(v) for v in T[:3, 3])
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = (float(v) for v in q)


def _color(msg, rgba) -> None:
    msg.r, msg.g, msg.b, msg.a = (float(v) for v in rgba)


def robot_frames(geometry, arm_q, ee_q) -> dict[str, np.ndarray]:
    """Each joint frame that carries robot parts, in the base frame."""
    poses = geometry.poses(arm_q, ee_q)
    out = {}
    for part, T in zip(geometry.parts, poses):
        key = f"robot/{part.owner}/{part.joint}"
        if key not in out:
            out[key] = T @ np.linalg.inv(part.placement)
    return out


def scene_update(t_log_ns: int, geometry=None, objects=(), n_balls: int = 0) -> object:
    """The shapes, once: the robot's parts as triangle lists in their joint frames, the objects'
    primitives in theirs."""
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    from collect.sim.objects import BALL_RADIUS_M, object_primitives

    upd = SceneUpdate()
    if geometry is not None:
        groups: dict[str, list] = {}
        for p in geometry.parts:
            groups.setdefault(f"robot/{p.owner}/{p.joint}", []).append(p)
        for frame, parts in groups.items():
            e = upd.entities.add(frame_id=frame, id=frame, frame_locked=True)
            e.timestamp.FromNanoseconds(t_log_ns)
            tri = e.triangles.add()
            _pose(tri.pose, np.eye(4))
            _color(tri.color, (0.78, 0.78, 0.80, 1.0))
            for p in parts:
                m = p.mesh
                v = (p.placement[:3, :3] @ np.asarray(m.vertices).T).T + p.placement[:3, 3]
                for idx in np.asarray(m.faces).reshape(-1):
                    pt = tri.points.add()
                    pt.x, pt.y, pt.z = (float(c) for c in v[idx])
    for ob in objects:
        e = upd.entities.add(frame_id=f"object/{ob.name}", id=f"object/{ob.name}", frame_locked=True)
        e.timestamp.FromNanoseconds(t_log_ns)
        rgba = [c / 255.0 for c in ob.color] + [1.0]
        for pr in object_primitives(ob):
            T = np.eye(4)
            w, x, y, z = pr.quat
            T[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
            T[:3, 3] = pr.pos
            if pr.kind == "box":
                shape = e.cubes.add()
                shape.size.x, shape.size.y, shape.size.z = (2 * float(s) for s in pr.size[:3])
            elif pr.kind in ("cylinder", "capsule"):
                shape = e.cylinders.add()
                d = 2 * float(pr.size[0])
                shape.size.x, shape.size.y = d, d
                shape.size.z = 2 * float(pr.size[1]) + (d if pr.kind == "capsule" else 0.0)
                shape.bottom_scale = shape.top_scale = 1.0
            else:
                shape = e.spheres.add()
                shape.size.x = shape.size.y = shape.size.z = 2 * float(pr.size[0])
            _pose(shape.pose, T)
            _color(shape.color, rgba)
    for k in range(n_balls):
        e = upd.entities.add(frame_id=f"object/ball{k}", id=f"object/ball{k}", frame_locked=True)
        e.timestamp.FromNanoseconds(t_log_ns)
        s = e.spheres.add()
        s.size.x = s.size.y = s.size.z = 2 * BALL_RADIUS_M
        _pose(s.pose, np.eye(4))
        _color(s.color, (0.9, 0.3, 0.2, 1.0))
    return upd


def stamped(update, t_log_ns: int) -> object:
    """A copy of a SceneUpdate with every entity stamped ``t_log_ns``."""
    out = type(update)()
    out.CopyFrom(update)
    for e in out.entities:
        e.timestamp.FromNanoseconds(t_log_ns)
    return out


def frame_transforms(t_log_ns: int, frames: dict[str, np.ndarray]) -> object:
    """Each frame's pose in the base frame, as one ``foxglove.FrameTransforms``."""
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms

    msg = FrameTransforms()
    if not frames:
        return msg
    Ts = np.stack(list(frames.values()))
    quats = Rotation.from_matrix(Ts[:, :3, :3]).as_quat().tolist()  # one call for all the frames
    for child, T, q in zip(frames, Ts.tolist(), quats):
        tf = msg.transforms.add(parent_frame_id=BASE, child_frame_id=child)
        tf.timestamp.FromNanoseconds(t_log_ns)
        tf.translation.x, tf.translation.y, tf.translation.z = T[0][3], T[1][3], T[2][3]
        tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = q
    return msg


def object_frames(poses: dict) -> dict[str, np.ndarray]:
    """The physics world's object (and ball) poses as ``object/<name>`` frames."""
    if not poses:
        return {}
    quats = np.array([q for _, q in poses.values()])
    Rs = Rotation.from_quat(quats[:, [1, 2, 3, 0]]).as_matrix()
    out = {}
    for (name, (pos, _)), R in zip(poses.items(), Rs):
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, pos
        out[f"object/{name}"] = T
    return out
