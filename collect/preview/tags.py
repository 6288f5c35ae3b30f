"""AprilTags (tag36h11): images to print or render, and detection with pose through pupil-apriltags.

The tag size everywhere is the edge of the black square (8 of the tag's 10 cells; the outer cell
is the white quiet zone), which is what pupil-apriltags' ``tag_size`` means.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FAMILY = "tag36h11"
CELLS = 10  # 6x6 data + black border + white quiet zone, per side


def tag_image(tag_id: int, cell_px: int = 16) -> np.ndarray:
    """The tag with its white quiet zone, (10 * cell_px)^2 uint8 RGB, as it is printed."""
    import cv2

    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    if not 0 <= tag_id < len(dictionary.bytesList):
        raise ValueError(f"tag id {tag_id} is not in {FAMILY} (0..{len(dictionary.bytesList) - 1})")
    inner = cv2.aruco.generateImageMarker(dictionary, int(tag_id), 8 * cell_px, borderBits=1)
    img = np.full((CELLS * cell_px, CELLS * cell_px), 255, np.uint8)
    img[cell_px:-cell_px, cell_px:-cell_px] = inner
    return np.repeat(img[:, :, None], 3, axis=2)


def tag_svg(tag_id: int, size_mm: float, label: bool = True) -> str:
    """A printable sheet: the tag at its true size (black square edge = ``size_mm``), A4 page."""
    img = tag_image(tag_id, cell_px=1)[:, :, 0]
    cell = size_mm / 8.0
    page_w, page_h = 210.0, 297.0
    x0, y0 = (page_w - CELLS * cell) / 2, 40.0
    rects = []
    for r in range(CELLS):
        for c in range(CELLS):
            if img[r, c] < 128:
                rects.append(
                    f'<rect x="{x0 + c * cell:.4f}" y="{y0 + r * cell:.4f}" width="{cell:.4f}" height="{cell:.4f}"/>'
                )
    text = ""
    if label:
        text = (
            f'<text x="{page_w / 2}" y="{y0 + CELLS * cell + 12}" font-size="5" text-anchor="middle" '
            f'font-family="sans-serif">{FAMILY} id {tag_id}: the black square must measure '
            f"{size_mm:g} mm (print at 100%, no scaling)</text>"
        )
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{page_w}mm" height="{page_h}mm" '
        f'viewBox="0 0 {page_w} {page_h}"><rect width="100%" height="100%" fill="white"/>'
        f'<g fill="black" shape-rendering="crispEdges">{"".join(rects)}</g>{text}</svg>\n'
    )


@dataclass
class TagDetection:
    tag_id: int
    T_camera_tag: np.ndarray  # 4x4, pupil-apriltags' tag frame (z into the tag)
    corners_px: np.ndarray  # (4, 2), in the detector's order
    margin: float
    size_m: float  # the black square's edge of this tag

    def corner_points_tag(self) -> np.ndarray:
        """The 4 corners in the tag frame, in the same order as ``corners_px``."""
        h = self.size_m / 2
        return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


class TagDetector:
    def __init__(self, tag_size_m: float, quad_decimate: float = 1.0, threads: int = 1, sizes: dict | None = None):
        """``sizes``: tag id -> size where a tag differs from ``tag_size_m`` (a bigger table tag)."""
        from pupil_apriltags import Detector

        self.tag_size = float(tag_size_m)
        self.sizes = {int(k): float(v) for k, v in (sizes or {}).items()}
        self.detector = Detector(families=FAMILY, nthreads=threads, quad_decimate=quad_decimate, refine_edges=True)

    def detect(self, rgb: np.ndarray, K) -> list[TagDetection]:
        """Tags and their poses. pupil-apriltags finds the corners; the pose comes from OpenCV's
        IPPE solver for squares, not from pupil's ``estimate_tag_pose``: that path corrupted the
        heap here once in a full test run (a known report: pupil-labs/apriltags#39)."""
        import cv2

        gray = rgb if rgb.ndim == 2 else cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        dets = self.detector.detect(np.ascontiguousarray(gray), estimate_tag_pose=False)
        Km, dist = K.matrix(), np.asarray(K.distortion, float)
        out = []
        for d in dets:
            size = self.sizes.get(int(d.tag_id), self.tag_size)
            h = size / 2
            # pupil's corner order, which is the order IPPE_SQUARE expects its object points in.
            obj = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
            corners = np.asarray(d.corners, float)
            ok, rvec, tvec = cv2.solvePnP(obj, corners, Km, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            if not ok:
                continue
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = cv2.Rodrigues(rvec)[0], np.ravel(tvec)
            out.append(TagDetection(int(d.tag_id), T, corners, float(d.decision_margin), size))
        return out


def project(K, T_camera_points: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Pinhole projection of (N, 3) points given in a frame whose pose in the camera is T."""
    pc = pts @ T_camera_points[:3, :3].T + T_camera_points[:3, 3]
    return (pc[:, :2] / pc[:, 2:3]) * np.array([K.fx, K.fy]) + np.array([K.cx, K.cy])
