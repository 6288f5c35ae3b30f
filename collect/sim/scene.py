"""The simulated world seen by the sim cameras: a table, the task's objects and the robot.

Drawn with OpenCV from a pinhole model of each camera placed by the rig config (a known pose, so
that calibration can later be checked against the truth). Cheap by design: it runs in the camera
threads beside the control loop. The photoreal pyrender path belongs to the preview.
"""

from __future__ import annotations

import itertools

import cv2
import numpy as np

from collect.config import CameraConfig, SceneObject
from collect.messages import CameraIntrinsics


def look_at(position, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_base_camera (4x4) for an OpenCV camera (z forward, x right, y down)."""
    p, t = np.asarray(position, float), np.asarray(target, float)
    z = t - p
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))
    if np.linalg.norm(x) < 1e-6:  # looking straight down: pick the base x as image "up"
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, p
    return T


def intrinsics_of(cfg: CameraConfig) -> CameraIntrinsics:
    return CameraIntrinsics(cfg.width, cfg.height, cfg.fx * cfg.width / 640.0,
                            cfg.fy * cfg.width / 640.0, cfg.width / 2.0, cfg.height / 2.0)


class SimScene:
    def __init__(self, kin, objects: tuple[SceneObject, ...], arm_q_fn, ee_q_fn,
                 table_height: float = 0.0):
        self.kin, self.objects = kin, objects
        self.arm_q_fn, self.ee_q_fn = arm_q_fn, ee_q_fn
        self.table_height = table_height

    def render(self, T_base_cam: np.ndarray, K: CameraIntrinsics) -> np.ndarray:
        img = np.full((K.height, K.width, 3), (70, 70, 78), np.uint8)
        T_cam_base = np.linalg.inv(T_base_cam)
        Km = K.matrix()

        def project(pts):
            pts = np.atleast_2d(pts)
            pc = pts @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
            z = pc[:, 2]
            uv = (pc @ Km.T)[:, :2] / np.maximum(z, 1e-6)[:, None]
            return uv, z

        def poly(pts3, color):
            uv, z = project(pts3)
            if np.all(z > 0.05):
                hull = cv2.convexHull(uv.astype(np.float32)).astype(np.int32)
                cv2.fillConvexPoly(img, hull, color, lineType=cv2.LINE_AA)

        # Table: a 1.2 m x 1.2 m square with a grid, in front of the robot.
        h = self.table_height
        poly(np.array([[-0.2, -0.6, h], [1.0, -0.6, h], [1.0, 0.6, h], [-0.2, 0.6, h]]), (150, 135, 110))
        for s in np.linspace(-0.2, 1.0, 7):
            self._line(img, project, (s, -0.6, h), (s, 0.6, h), (120, 108, 90), 1)
        for s in np.linspace(-0.6, 0.6, 7):
            self._line(img, project, (-0.2, s, h), (1.0, s, h), (120, 108, 90), 1)
        for ob in self.objects:
            c, half = np.asarray(ob.position_m), np.asarray(ob.size_m) / 2
            corners = np.array([c + half * np.array(sgn) for sgn in itertools.product((-1, 1), repeat=3)])
            poly(corners, tuple(int(v) for v in ob.color[::-1]))  # config RGB, image BGR
        # Robot: thick segments through the joint origins, the hand as a disc that shrinks as it closes.
        pts = self.kin.link_positions(self.arm_q_fn())
        for a, b in zip(pts, pts[1:]):
            self._line(img, project, a, b, (235, 235, 235), 9)
        closure = float(np.clip(np.mean(np.abs(self.ee_q_fn())) / 1.5, 0, 1))
        uv, z = project(pts[-1])
        if z[0] > 0.05:
            r = int(max(3, (1.0 - 0.6 * closure) * 0.05 * K.fx / z[0]))
            cv2.circle(img, tuple(int(v) for v in uv[0]), r, (60, 160, 240), -1, cv2.LINE_AA)
        return img[:, :, ::-1].copy()  # RGB

    @staticmethod
    def _line(img, project, a, b, color, width):
        uv, z = project(np.array([a, b]))
        if np.all(z > 0.05):
            p = [tuple(int(round(v)) for v in q) for q in uv]
            cv2.line(img, p[0], p[1], color, width, cv2.LINE_AA)
