"""Glove calibration: the operator opens and closes the hand (and spreads the fingers) for a few
seconds; the min/max of every glove value the map uses are recorded, and the map's scale and bias
are set so that those meet each robot joint's min/max. Saved per operator, loaded by `record`."""

from __future__ import annotations

import datetime as _dt
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collect.teleop.hand import JointMap


def operator_map_path(calibration_root: str | Path, operator: str, map_name: str) -> Path:
    return Path(calibration_root) / "operators" / operator / f"{Path(map_name).stem}.toml"


@dataclass
class GloveRange:
    minimum: np.ndarray
    maximum: np.ndarray
    frames: int


def collect_range(source, clock, seconds: float, on_progress=None) -> GloveRange:
    """Newest-frame min/max over ``seconds`` of the rig clock (every new frame counted once)."""
    lo, hi = np.full(28, np.inf), np.full(28, -np.inf)
    n, last_seq = 0, None
    t0 = clock.now_ns()
    end = t0 + int(seconds * 1e9)
    while (now := clock.now_ns()) < end:
        f = source.latest()
        if f is not None and f.seq != last_seq:
            last_seq = f.seq
            lo, hi = np.minimum(lo, f.values_deg), np.maximum(hi, f.values_deg)
            n += 1
        if on_progress is not None:
            on_progress((now - t0) / 1e9)
        time.sleep(0.002 / getattr(clock, "speed", 1.0))
    if n == 0:
        raise RuntimeError("no glove frames arrived during calibration: is the glove streaming?")
    return GloveRange(lo, hi, n)


def calibrate_and_save(
    base: JointMap, rng: GloveRange, path: Path, operator: str, source: str
) -> tuple[JointMap, np.ndarray]:
    new, flat = base.calibrated(rng.minimum, rng.maximum)
    used = base.source
    header = "\n".join(
        [
            f"Glove calibration of operator {operator}, {_dt.datetime.now().isoformat(timespec='seconds')}",
            f"source: {source}; {rng.frames} frames",
            "per joint: glove value index, observed min .. max (deg) -> joint min .. max (rad)",
            *[
                f"  joint {i}: glove {int(k)}: {rng.minimum[k]:.1f} .. {rng.maximum[k]:.1f} -> "
                f"{base.lower[i]:.3f} .. {base.upper[i]:.3f}{'  (barely moved: default kept)' if flat[i] else ''}"
                for i, k in enumerate(used)
            ],
        ]
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(new.to_toml(header))
    tmp.replace(path)
    return new, flat
