"""The hand's collision-avoiding retargeting step: glove map -> CPN -> (predicted colliding) CCN.

This shapes the target; the exact check comes after the joint filter, in the safety chain
(``HoldIfUnsafe`` with the hand model's coal check and a bisection fallback), so that what is sent
is always a configuration the exact check accepts, within the velocity limits.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np

from collect.teleop.collision.nets import CollisionNets
from collect.teleop.collision.structure import groups_to_meta, model_hash, pair_groups
from collect.teleop.safety import bisect_segment

# The shipped weights for the project's LEAP model, written by `collect train-collision train`.
DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "leap_right.pt"

# Frame to frame (CollisionCorrector.from_previous): the last frame's correction is tried again on a
# hand that moved at most TEMPORAL_RADIUS (rad) on every joint, its offset TEMPORAL_REACH times as long,
# for up to TEMPORAL_FRAMES frames; then the CCN is asked again. It spares the CCN's slow second step.
TEMPORAL_RADIUS = 0.1
TEMPORAL_REACH = 1.25
TEMPORAL_FRAMES = 8
# In a held collision the way out lies near last frame's: the carried search starts at the last offset
# and walks toward the hand in steps of TEMPORAL_STEP of the segment, at most TEMPORAL_WALK of them.
TEMPORAL_STEP = 0.1
TEMPORAL_WALK = 2
# The corrector checks on the hand grown by this much a side (correction_check), so its targets sit
# >= 2x this clear of contact: under the acceleration limit, the joint filter's steps between targets
# on the contact surface dip into it and the safety chain's exact check would hold frame after frame.
CLEARANCE_M = 1e-4


def correction_check(hand, clearance_m: float = CLEARANCE_M) -> Callable[[np.ndarray], bool]:
    """The exact check the corrector runs: ``hand``'s grown by ``clearance_m``, or ``hand``'s own where
    its geometry cannot be grown (``HandModel.with_clearance``)."""
    clear = hand.with_clearance(clearance_m) if clearance_m > 0 else None
    return (clear if clear is not None else hand).in_collision


# A hand the CPN calls this deep (its largest logit, ~6 mm) skips the check of the CCN step's midpoint:
# its nearest free point lies beyond it, so the bisection covers the step's second half.
DEEP_LOGIT = 12.0


def manifest_hash(manifest: dict) -> str:
    """The hash of a weights file's manifest that the file's meta holds (``manifest_hash``)."""
    return hashlib.sha256(json.dumps(manifest, sort_keys=True, default=str).encode()).hexdigest()[:16]


def check_weights_fit(path: str | Path, meta: dict, hand) -> None:
    """ValueError unless the weights file at ``path`` (its ``meta``) was trained for ``hand``: the
    manifest beside it (``train-collision train`` writes both) is this file's, it names this hand
    model (joint limits and collision geometry, ``structure.model_hash``), and the link-pair groups
    the nets were built on are the ones this code finds on this hand. Nets trained for another hand would
    still be guarded by the exact check, but their corrections would be another hand's."""
    path = Path(path)
    manifest_path = path.with_suffix(".json")
    try:
        manifest = json.loads(manifest_path.read_text())
    except FileNotFoundError:
        raise ValueError(
            f"no manifest {manifest_path.name} beside it (collect train-collision train writes the "
            "weights file and its manifest together)"
        ) from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"its manifest {manifest_path.name} is unreadable ({type(exc).__name__}: {exc})") from None
    if "manifest_hash" not in meta:
        raise ValueError(
            "written before weights files held their manifest's hash: train it again with collect train-collision train"
        )
    if not isinstance(manifest, dict) or manifest_hash(manifest) != meta["manifest_hash"]:
        raise ValueError(f"the manifest {manifest_path.name} beside it belongs to another weights file")
    reason = hand_mismatch(manifest, meta, hand, list(meta["links"]))
    if reason is not None:
        raise ValueError(reason)


def hand_mismatch(manifest: dict, meta: dict, hand, links: list[str]) -> str | None:
    """Why a weights file (its ``manifest`` and ``meta``) was not made for ``hand``, or None: its
    manifest names another hand model (``structure.model_hash``), or its nets' link-pair groups are
    not the ones this code finds on ``hand`` for ``links``."""
    mine = model_hash(hand)
    if manifest.get("model_hash") != mine:
        return (
            f"trained for another hand model (model hash {manifest.get('model_hash')}, this hand's "
            f"{mine}): train its own with collect train-collision"
        )
    if meta.get("groups") != groups_to_meta(pair_groups(hand, links)[0]):
        return "its link-pair groups are not this hand's"
    return None


class CollisionCorrector:
    """``in_collision``: the exact check. With it, a CCN output that the check calls free is pulled
    back toward the operator's hand along the CCN's own direction, by ``refine_steps`` bisection
    steps on the exact check: the CCN finds a way out, the exact geometry says how far is enough.
    Each step is one exact check, about a tenth of a corrected frame, so the steps are few (3: a
    fourth moved the hand little less and cost a check on every corrected frame).

    Called frame by frame (``__call__``) it remembers the last frame's correction while the hand
    stays in collision and close (``from_previous``): a held collision costs two or three exact checks
    instead of a CCN step and its bisection. ``correct`` is the same correction of one hand, with no memory."""

    def __init__(
        self,
        nets: CollisionNets,
        in_collision=None,
        refine_steps: int = 3,
        temporal_radius: float = TEMPORAL_RADIUS,
        temporal_frames: int = TEMPORAL_FRAMES,
        deep_logit: float | None = DEEP_LOGIT,
    ):
        self.nets = nets
        self.deep_logit = deep_logit
        self.in_collision = in_collision
        self.refine_steps = refine_steps
        # Frame to frame (``__call__``): the last frame's correction, while the hand stays in
        # collision and within ``temporal_radius`` (rad, every joint) of where it was; 0: off.
        self.temporal_radius = float(temporal_radius)
        self.temporal_frames = int(temporal_frames)
        self._previous: tuple[np.ndarray, np.ndarray] | None = None  # (hand, its correction's offset)
        self._carried = 0  # consecutive frames corrected along a carried offset
        self.temporal = 0  # corrections found along the last frame's (no CCN call)
        self.temporal_misses = 0  # ... tried and collided (one exact check spent, then the CCN)
        self.predicted = 0
        self.calls = 0
        self.refined = 0
        self.extended = 0  # corrections found twice as far along the CCN's step
        self.slow = 0  # corrections that needed more CCN steps (two more net calls each: the latency tail)
        self.lower = np.asarray(nets.meta["lower"], float)
        self.upper = np.asarray(nets.meta["upper"], float)

    @classmethod
    def load(
        cls,
        path: str | Path,
        in_collision=None,
        refine_steps: int = 3,
        temporal_radius: float = TEMPORAL_RADIUS,
        temporal_frames: int = TEMPORAL_FRAMES,
        deep_logit: float | None = DEEP_LOGIT,
        hand=None,
    ) -> CollisionCorrector:
        """``hand``: the hand model the nets will run for; given, the file must have been trained
        for it (``check_weights_fit``)."""
        nets = CollisionNets.load(path)
        if hand is not None:
            check_weights_fit(path, nets.meta, hand)
        return cls(nets, in_collision, refine_steps, temporal_radius, temporal_frames, deep_logit)

    def forget(self) -> None:
        """Drop the last frame's correction (a new stream: the next colliding frame asks the CCN)."""
        self._previous = None

    def refine(self, q_raw: np.ndarray, q_free: np.ndarray, known_free: bool = False) -> np.ndarray:
        """The point nearest q_raw on the segment q_raw -> q_free that the exact check calls free
        (to 1 / 2^steps of the segment); q_free itself when the check rejects it."""
        if self.in_collision is None or self.refine_steps <= 0:
            return q_free
        if not known_free and self.in_collision(q_free):
            return q_free
        return self._bisect(q_raw, q_free - q_raw, 0.0, 1.0, self.refine_steps)

    def _bisect(self, q_raw, d, lo: float, hi: float, steps: int) -> np.ndarray:
        """lo: a colliding fraction of d, hi: a free one (checked); ``steps`` checks between."""
        hi, _ = bisect_segment(self.in_collision, q_raw, d, hi, lo, steps)
        self.refined += 1
        return q_raw + hi * d

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """One frame of a stream: the CPN's gate, then the correction. A frame that goes on a
        correction (the hand still colliding, close to the last frame's) first tries the last
        frame's offset (``from_previous``); ``correct`` otherwise."""
        self.calls += 1
        u, z = self.nets.gate(q)
        z_max = z.max()
        if not z_max > self.nets.logit_threshold:
            self._previous = None
            return q
        self.predicted += 1
        q = np.asarray(q, float)
        out = self.from_previous(q) if self._carried < self.temporal_frames else None
        if out is not None:
            self._carried += 1
            free = True
        else:  # the CCN: no frame to carry, a miss, or ``temporal_frames`` carried frames in a row
            self._carried = 0
            out, free = self._correct(q, (u, z, z_max))
        # Only a correction the exact check passed is carried to the next frame.
        self._previous = (q, out - q) if free and self.temporal_radius > 0 else None
        return out

    def from_previous(self, q: np.ndarray) -> np.ndarray | None:
        """The last frame's correction carried to this hand, or None (no last frame's, the hand
        moved further than ``temporal_radius`` on some joint, or the carried offset collides here).

        In a sustained collision (a fist held, a pinch pressed on) the way out barely changes from
        one frame to the next, so the last frame's offset is tried with exact checks instead of a
        CCN step, on the segment from the hand along it, TEMPORAL_REACH times as long (room for a
        hand that went deeper). The search starts at the last frame's offset itself: free there, it
        walks back toward the hand (TEMPORAL_STEP of the segment a check, TEMPORAL_WALK checks at
        most, then one bisection step on what is left) and keeps the last free point; colliding
        there, it checks the segment's far end and, free, one point between. It is the CCN's answer
        carried on, not a new one: a miss (the far end collides too) goes to the CCN, whose answer is
        carried next. Every point returned was checked free."""
        if self._previous is None or self.in_collision is None:
            return None
        q = np.asarray(q, float)
        q_prev, offset = self._previous
        if np.max(np.abs(q - q_prev)) > self.temporal_radius:
            return None
        d = np.clip(q + TEMPORAL_REACH * offset, self.lower, self.upper) - q
        start = 1.0 / TEMPORAL_REACH
        if self.in_collision(q + start * d):
            if self.in_collision(q + d):
                self.temporal_misses += 1
                return None
            self.temporal += 1
            return self._bisect(q, d, start, 1.0, 1)
        self.temporal += 1
        free = start
        for _ in range(TEMPORAL_WALK):
            t = free - TEMPORAL_STEP
            if t <= 0.0 or self.in_collision(q + t * d):
                return q + free * d
            free = t
        return self._bisect(q, d, 0.0, free, 1)

    def correct(self, q: np.ndarray) -> np.ndarray:
        """The correction of a hand the CPN calls colliding (the CPN's gate is in ``__call__``), on
        its own: no memory of earlier frames."""
        return self._correct(q)[0]

    def _correct(self, q: np.ndarray, gated=None) -> tuple[np.ndarray, bool]:
        """``correct``'s answer, and whether the exact check passed it (False: no exact check, or
        every way tried still collides). ``gated``: the gate's (u, z, z.max()) for this q, when it ran."""
        if self.in_collision is None:
            return self.nets.correct(q), False
        # One CCN step, then a bisection on the exact check between the operator's hand and it from the
        # midpoint (``refine_steps`` checks); the step's own output is checked only if every point collided.
        q = np.asarray(q, float)
        if gated is None:
            u, z = self.nets.gate(q)
            gated = (u, z, z.max())
        q_c = self.nets.first_step(gated[0], gated[1])
        if self.refine_steps > 0:
            d = q_c - q
            deep = self.deep_logit is not None and gated[2] >= self.deep_logit
            if not deep and not self.in_collision(q + 0.5 * d):
                return self._bisect(q, d, 0.0, 0.5, self.refine_steps - 1), True
            hi, _ = bisect_segment(self.in_collision, q, d, 1.0, 0.5, self.refine_steps - 1)
            if hi < 1.0:  # a checked free point
                self.refined += 1
                return q + hi * d, True
            if not self.in_collision(q_c):
                return q_c, True
            # The step fell short: the same direction twice as far (one exact check, not more CCN steps);
            # its first half is the step itself, checked colliding, so the bisection covers the second.
            q_far = np.clip(q + 2.0 * d, self.lower, self.upper)
            if not self.in_collision(q_far):
                self.extended += 1
                return self._bisect(q, q_far - q, 0.5, 1.0, max(self.refine_steps - 2, 0)), True
        elif not self.in_collision(q_c):
            return q_c, True
        self.slow += 1
        # A second CCN step from the first one's output (the CPN's gate at the new point, where the first
        # step may have pushed another finger into contact), then a bisection two checks shorter.
        q_c = self.nets.correct(q, max_steps=2)
        if not self.in_collision(q_c):
            return self._bisect(q, q_c - q, 0.0, 1.0, max(self.refine_steps - 2, 0)), True
        q_c = self.nets.correct(q)
        if self.in_collision(q_c):
            return q_c, False  # the safety chain's exact check and fallback take it from here
        return self.refine(q, q_c, known_free=True), True
