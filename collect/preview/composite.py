"""The virtual robot over a camera image: tinted alpha blend, depth-aware occlusion, multi-view grid.

Blending runs in uint16 integer math and only inside the robot's bounding box (the robot covers a
few percent of a view), which keeps a 640x480 composite near a millisecond.
"""

from __future__ import annotations

import cv2
import numpy as np

from collect.preview.render import Rendered


def visible_mask(rendered: Rendered, real_depth_m: np.ndarray | None, margin_m: float = 0.01) -> np.ndarray:
    """Where the virtual robot shows: drawn, and not behind a real surface nearer to the camera.

    ``real_depth_m`` is the camera's depth aligned to its color image (0 = no reading, which never
    hides the robot: a hole in the depth is not an object)."""
    mask = rendered.depth > 0
    if real_depth_m is not None:
        if real_depth_m.shape != mask.shape:
            raise ValueError(f"depth {real_depth_m.shape} is not aligned to the render {mask.shape}")
        nearer = (real_depth_m > 0) & (real_depth_m < rendered.depth - margin_m)
        mask &= ~nearer
    return mask


def composite(
    image_rgb: np.ndarray,
    rendered: Rendered,
    real_depth_m: np.ndarray | None = None,
    opacity: float = 0.55,
    tint_rgb=(60, 200, 255),
    outline: bool = True,
    margin_m: float = 0.01,
) -> np.ndarray:
    """The camera image with the virtual robot blended in, tinted so it reads as virtual."""
    if image_rgb.shape[:2] != rendered.depth.shape:
        raise ValueError(f"camera image {image_rgb.shape[:2]} and render {rendered.depth.shape} differ in size")
    out = image_rgb.copy()
    mask = visible_mask(rendered, real_depth_m, margin_m)
    ys, xs = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
    if len(ys) == 0:
        return out
    y0, y1, x0, x1 = ys[0], ys[-1] + 1, xs[0], xs[-1] + 1
    m = mask[y0:y1, x0:x1]
    shade = rendered.color[y0:y1, x0:x1].astype(np.uint16)
    lum = (shade[..., 0] * 77 + shade[..., 1] * 150 + shade[..., 2] * 29) >> 8  # 0..255
    tint = np.asarray(tint_rgb, np.uint16)
    colored = (lum[..., None] * tint + 128) >> 8  # the render's shading in the tint color
    a = np.uint16(round(opacity * 256)) * m[..., None].astype(np.uint16)
    roi = out[y0:y1, x0:x1].astype(np.uint16)
    out[y0:y1, x0:x1] = ((roi * (256 - a) + np.maximum(colored, tint // 3) * a) >> 8).astype(np.uint8)
    if outline:
        edge = cv2.morphologyEx(m.astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
        out[y0:y1, x0:x1][edge] = tint.astype(np.uint8)
    return out


def iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return float(np.count_nonzero(a & b) / union) if union else 1.0


def layout(
    views: list[tuple[str, np.ndarray]], columns: int | None = None, header: str = "", mode_color=(255, 255, 255)
) -> np.ndarray:
    """N views in one frame, a grid of equal cells (each view scaled to the first's size), each
    labelled with its camera name, with an optional header line (mode, task, timer)."""
    if not views:
        raise ValueError("layout of no views")
    h, w = views[0][1].shape[:2]
    n = len(views)
    cols = columns or (1 if n == 1 else 2)
    rows = (n + cols - 1) // cols
    bar = 36 if header else 0
    canvas = np.zeros((bar + rows * h, cols * w, 3), np.uint8)
    for k, (name, img) in enumerate(views):
        if img.shape[:2] != (h, w):
            img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
        r, c = divmod(k, cols)
        cell = canvas[bar + r * h : bar + (r + 1) * h, c * w : (c + 1) * w]
        cell[:] = img
        cv2.putText(cell, name, (10, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(cell, name, (10, h - 12), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
    if header:
        cv2.putText(
            canvas, header, (10, 25), cv2.FONT_HERSHEY_SIMPLEX, 0.7, tuple(int(v) for v in mode_color), 2, cv2.LINE_AA
        )
    return canvas
