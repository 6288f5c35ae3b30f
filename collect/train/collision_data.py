"""Ground truth for the self-collision networks: exact labels from pinocchio + coal.

Every sample is a hand configuration q (16, by joint name) with
- ``labels`` (17,): link l collides with some other link (pairs of adjacent links and pairs in
  contact at rest are excluded by the hand model), from coal's narrow phase on the pairs its broad
  phase names (``_Labeller``; the same answers as every pair's, checked in the tests);
- ``any``: any link collides;
- ``distance`` (optional): the smallest signed distance over the checked pairs (m), exact within
  ``DISTANCE_RANGE_M`` of contact and that value (a lower bound) beyond it (``distance_range``);
- ``link_distance`` (with ``distance``): per link, the smallest signed distance of its pairs (m);
- ``group_labels`` (groups, slots): per pair group (``structure.pair_groups``), which of its links
  collide within the group: the CPN's targets.

Uniform samples alone are mostly colliding (83% on the vendor model), so the generator mixes
four kinds: ``uniform`` over the joint ranges; ``boundary``: points found by bisection on the
segment between a free and a colliding configuration, then jittered, so both classes sit within a
few degrees of the collision boundary; ``glove``: configurations a glove produces (independent
finger closures and spreads through the glove map, with noise); ``group_boundary``: the same
bisection for one pair group's joints at a time, so that every group, not only the one a
whole-hand segment meets first, has samples near its own boundary. Work is split over processes
(both cores), each with its own hand model.
"""

from __future__ import annotations

import hashlib
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from collect.teleop.collision.structure import pair_groups
from collect.teleop.safety import bisect_segment

_WORKER = {}


def init_worker(urdf_path: str | None) -> None:
    from collect.robots.leap import HandModel

    _WORKER["hand"] = HandModel.load(urdf_path)
    _WORKER["groups"] = pair_groups(_WORKER["hand"], hand_links(_WORKER["hand"]))[0]


def hand_links(hand) -> list[str]:
    """The links that carry collision geometry, in a fixed order (the CPN's outputs)."""
    names = []
    for g in hand.geom_model.geometryObjects:
        n = hand.model.frames[g.parentFrame].name
        if n not in names:
            names.append(n)
    return names


def n_pair_groups(hand) -> int:
    """How many pair groups the hand's CPN has (the `--cpn-group` / `--boundary-group` numbers)."""
    from collect.teleop.collision.structure import pair_groups

    return len(pair_groups(hand, hand_links(hand))[0])


# Signed distances are exact up to this far from contact; a pair (a link, a group, a sample) that
# is farther away reads this value, a lower bound. The CPN's distance term reads |d| < 5 mm
# (TrainConfig.distance_clip_mm), the retarget benchmark's bands split at 5 mm.
DISTANCE_RANGE_M = 0.01


class _Labeller:
    """A hand's exact labels and distances through coal's broad phase, pair by pair.

    A near-boundary hand has only a few of the LEAP model's 2007 checked box pairs within 10 mm, so the
    broad phase (pinocchio's, whose boxes it inflates by each pair's security margin) names the pairs
    whose bounding boxes meet, within ``DISTANCE_RANGE_M`` for the distances, and only those go through
    the narrow phase (``collect bench labels`` measures it against all pairs). The answers are the
    narrow phase's own, pair by pair (checked against the all-pairs computation in the tests)."""

    def __init__(self, hand):
        import pinocchio as pin

        from collect.robots.models import exact_geometry_data

        self.hand = hand
        gm = hand.geom_model
        self.contact = exact_geometry_data(gm)  # zero margin: the exact check's own requests
        self.contact_phase = pin.BroadPhaseManager_NaiveCollisionManager(hand.model, gm, self.contact)
        self.contact_pairs = pin.CollisionCallBackCollect(gm, self.contact)
        self.near = exact_geometry_data(gm)
        for request in self.near.collisionRequests:  # the broad phase inflates each box by this
            request.security_margin = DISTANCE_RANGE_M
        self.near_phase = pin.BroadPhaseManager_NaiveCollisionManager(hand.model, gm, self.near)
        self.near_pairs = pin.CollisionCallBackCollect(gm, self.near)

    def colliding(self, q_pin) -> np.ndarray:
        """Indices of the pairs in collision."""
        import pinocchio as pin

        hand = self.hand
        pin.computeCollisions(hand.model, hand.data, self.contact_phase, self.contact_pairs, q_pin)
        return np.array(
            [k for k in self.contact_pairs.pair_indexes if pin.computeCollision(hand.geom_model, self.contact, int(k))],
            np.int64,
        )

    def distances(self, q_pin) -> tuple[np.ndarray, np.ndarray]:
        """(pair indices, their signed distances) of every pair within the range (and some
        beyond it); every other pair is farther than the range."""
        import pinocchio as pin

        hand = self.hand
        pin.computeCollisions(hand.model, hand.data, self.near_phase, self.near_pairs, q_pin)
        pairs = np.array(list(self.near_pairs.pair_indexes), np.int64)
        d = np.array([pin.computeDistance(hand.geom_model, self.near, int(k)).min_distance for k in pairs])
        return pairs, d


_LABELLERS: dict = {}  # id(hand) -> (hand, its _Labeller): built once per hand model


def _labeller(hand) -> _Labeller:
    held = _LABELLERS.get(id(hand))
    if held is None or held[0] is not hand:
        held = _LABELLERS[id(hand)] = (hand, _Labeller(hand))
    return held[1]


def label_batch(hand, qs: np.ndarray, with_distance: bool = False) -> tuple:
    """Per-link labels, per-group labels (N, groups, slots; see ``structure.pair_groups``), and
    with ``with_distance`` the smallest signed distance, overall, per link and per group: exact
    below ``DISTANCE_RANGE_M``, that value (a lower bound) beyond it."""
    lab = _labeller(hand)
    return _labels_from_pairs(hand, qs, with_distance, lab.colliding, lab.distances)


def label_batch_all_pairs(hand, qs: np.ndarray, with_distance: bool = False) -> tuple:
    """``label_batch`` by the narrow phase on every checked pair (pinocchio's computeCollisions and
    computeDistances): the reference the broad-phase labeller must match, and the labeller this
    generator used before it (``collect bench labels`` times both). Distances clipped to the same
    range, so the two compare value for value."""
    import pinocchio as pin

    every = np.arange(len(hand.geom_model.collisionPairs))

    def colliding(qp):
        pin.computeCollisions(hand.model, hand.data, hand.geom_model, hand.geom_data, qp, False)
        return every[[r.isCollision() for r in hand.geom_data.collisionResults]]

    def distances(qp):
        pin.computeDistances(hand.model, hand.data, hand.geom_model, hand.geom_data, qp)
        return every, np.array([r.min_distance for r in hand.geom_data.distanceResults])

    return _labels_from_pairs(hand, qs, with_distance, colliding, distances)


def _labels_from_pairs(hand, qs: np.ndarray, with_distance: bool, colliding, distances):
    """``label_batch``'s arrays from the pairs that collide (``colliding(q_pin)``: their indices)
    and, with ``with_distance``, the pairs' signed distances (``distances(q_pin)``: (indices,
    distances) of every pair within ``DISTANCE_RANGE_M``; the pairs left out are farther)."""
    links = hand_links(hand)
    groups, slots = pair_groups(hand, links)
    link_of_geom = np.array(
        [links.index(hand.model.frames[g.parentFrame].name) for g in hand.geom_model.geometryObjects]
    )
    pair_links = link_of_geom[np.array([(cp.first, cp.second) for cp in hand.geom_model.collisionPairs])]  # (P, 2)
    labels = np.zeros((len(qs), len(links)), bool)
    glabels = np.zeros((len(qs), len(groups), max(len(g.links) for g in groups)), bool)
    dist = np.full(len(qs), np.nan)
    link_dist = np.full((len(qs), len(links)) if with_distance else (0, len(links)), np.nan)
    gdist = np.full((len(qs), len(groups)) if with_distance else (0, len(groups)), np.inf)
    for i, q in enumerate(qs):
        qp = hand.to_pin(q)
        hit = colliding(qp)
        labels[i, pair_links[hit].ravel()] = True
        glabels[i, slots[hit, 0], slots[hit, 1]] = True
        glabels[i, slots[hit, 0], slots[hit, 2]] = True
        if with_distance:
            pairs, d = distances(qp)
            d = np.minimum(d, DISTANCE_RANGE_M)
            dist[i] = d.min() if len(d) else DISTANCE_RANGE_M
            link_dist[i] = DISTANCE_RANGE_M
            np.minimum.at(link_dist[i], pair_links[pairs, 0], d)
            np.minimum.at(link_dist[i], pair_links[pairs, 1], d)
            gdist[i] = DISTANCE_RANGE_M
            np.minimum.at(gdist[i], slots[pairs, 0], d)
    return labels, dist, link_dist, glabels, gdist


def with_twins(g: int, twin_of: dict[int, int]) -> set[int]:
    """Group ``g`` and the groups that are one MLP with it (``twin_groups``' {twin: group}): its
    twins, or, for a twin, its group."""
    return {g} | {t for t, a in twin_of.items() if a == g} | ({twin_of[g]} if g in twin_of else set())


def twin_groups(hand, n: int = 300, tolerance_m: float = 2.5e-4, seed: int = 0) -> dict[int, int]:
    """Pair groups whose collision geometry is the same function of their joints, as {twin: group}:
    the twin's joints (in order) can stand for the group's, and its labels and distances for the
    group's, so one MLP learns both from both groups' samples (``train_cpn``).

    Candidates move as many fingers, read as many joints with the same limits, and have as many
    links; they are twins when, on ``n`` random settings of those joints (the rest open), their
    exact distances agree within ``tolerance_m``. On the LEAP model index-middle and middle-ring
    are (the three long fingers are the same module at nearly the same spacing: their distances
    differ by 0.11 mm at most); thumb pairs are not."""
    links = hand_links(hand)
    groups, _ = pair_groups(hand, links)
    lower, upper = np.asarray(hand.lower), np.asarray(hand.upper)
    open_q = np.clip(np.zeros(len(lower)), lower, upper)
    rng = np.random.default_rng(seed)
    twins: dict[int, int] = {}
    for a in range(len(groups)):
        for b in range(a + 1, len(groups)):
            A, B = list(groups[a].joints), list(groups[b].joints)
            if (
                a in twins
                or b in twins
                or len(A) != len(B)
                or groups[a].branches != groups[b].branches
                or len(groups[a].links) != len(groups[b].links)
                or not (np.allclose(lower[A], lower[B]) and np.allclose(upper[A], upper[B]))
            ):
                continue
            qa = np.tile(open_q, (n, 1))
            qa[:, A] = rng.uniform(lower[A], upper[A], (n, len(A)))
            qb = np.tile(open_q, (n, 1))
            qb[:, B] = qa[:, A]
            da = label_batch(hand, qa, with_distance=True)[4][:, a]
            db = label_batch(hand, qb, with_distance=True)[4][:, b]
            if np.max(np.abs(da - db)) < tolerance_m:
                twins[b] = a
    return twins


def _label_chunk(args):
    qs, with_distance = args
    return label_batch(_WORKER["hand"], qs, with_distance)


def bisect_to_boundary(hand, q_free: np.ndarray, q_col: np.ndarray, steps: int = 10) -> np.ndarray:
    """The collision boundary on the segment from a free to a colliding configuration."""
    d = q_col - q_free
    a, b = bisect_segment(hand.in_collision, q_free, d, 0.0, 1.0, steps)
    return q_free + (a + b) / 2 * d


def boundary_chunk(args) -> np.ndarray:
    """Bisect free -> colliding segments to the boundary, then jitter."""
    seed, n, sigma = args
    hand = _WORKER["hand"]
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        q_col = rng.uniform(hand.lower, hand.upper)
        if not hand.in_collision(q_col):
            continue
        q_free = q_col * rng.uniform(0.0, 0.3)  # toward the open hand, which is free
        q_free = np.clip(q_free, hand.lower, hand.upper)
        if hand.in_collision(q_free):
            continue
        q_b = bisect_to_boundary(hand, q_free, q_col)
        out.append(np.clip(q_b + rng.normal(0.0, sigma, 16), hand.lower, hand.upper))
    return np.array(out)


def group_boundary_chunk(args) -> np.ndarray:
    """Near one pair group's boundary: that group's joints bisected between a colliding and a free
    setting (the other joints open), then jittered; the other joints then set as a glove would.
    A group's label depends on its own joints only, so each group gets near-boundary samples in
    proportion, not only the groups that a whole-hand bisection happens to meet first.
    ``only`` (the job's fourth item, optional): the groups to draw from (default: all)."""
    seed, n, sigma, *rest = args
    hand, groups = _WORKER["hand"], _WORKER["groups"]
    choices = list(rest[0]) if rest and rest[0] else list(range(len(groups)))
    rng = np.random.default_rng(seed)
    open_q = np.clip(np.zeros(len(hand.lower)), hand.lower, hand.upper)
    out = []
    while len(out) < n:
        J = list(groups[choices[rng.integers(len(choices))]].joints)
        q_col = open_q.copy()
        q_col[J] = rng.uniform(hand.lower[J], hand.upper[J])
        if not hand.in_collision(q_col):
            continue
        q_free = open_q + (q_col - open_q) * rng.uniform(0.0, 0.3)
        if hand.in_collision(q_free):
            continue
        q = glove_like(rng, 1, hand.lower, hand.upper)[0]
        q[J] = bisect_to_boundary(hand, q_free, q_col)[J] + rng.normal(0.0, sigma, len(J))
        out.append(np.clip(q, hand.lower, hand.upper))
    return np.array(out)


def glove_like(rng, n: int, lower, upper, noise: float = 0.05) -> np.ndarray:
    """Hands a person makes: per-finger closure and spread, mapped as the glove map would."""
    close = rng.beta(0.7, 0.7, (n, 4))  # index, middle, ring, thumb closure; often near open/closed
    spread = rng.normal(0.0, 0.35, (n, 3))
    q = np.zeros((n, 16))
    for f in range(3):
        q[:, 4 * f] = spread[:, f] * upper[4 * f]
        for j in (1, 2, 3):
            k = 4 * f + j
            q[:, k] = lower[k] + close[:, f] * (upper[k] - lower[k]) * rng.uniform(0.7, 1.0, n)
    for j in range(12, 16):
        q[:, j] = lower[j] + close[:, 3] * (upper[j] - lower[j]) * rng.uniform(0.5, 1.0, n)
    return np.clip(q + rng.normal(0.0, noise, q.shape), lower, upper)


@dataclass
class Dataset:
    q: np.ndarray
    labels: np.ndarray
    kind: np.ndarray  # 0 uniform, 1 boundary, 2 glove, 3 group boundary
    distance: np.ndarray
    links: list
    seed: int
    link_distance: np.ndarray | None = None  # (N, links) or None when generated without distances
    group_labels: np.ndarray | None = None  # (N, groups, slots): the CPN's targets (structure.pair_groups)
    group_distance: np.ndarray | None = None  # (N, groups) with distances: each group's smallest signed distance (m)
    sources: list | None = None  # a joined set's parts (Dataset.join); not saved
    # Distances are exact below this (m) and read it beyond; inf: exact everywhere (files written
    # before the broad-phase labeller, which computed every pair).
    distance_range: float = float("inf")

    @property
    def any(self) -> np.ndarray:
        return self.labels.any(axis=1)

    def save(self, path) -> None:
        extra = {} if self.link_distance is None else {"link_distance": self.link_distance}
        if self.group_labels is not None:
            extra["group_labels"] = self.group_labels
        if self.group_distance is not None:
            extra["group_distance"] = self.group_distance
        if np.isfinite(self.distance_range):
            extra["distance_range_m"] = self.distance_range
        np.savez_compressed(
            path,
            q=self.q,
            labels=self.labels,
            kind=self.kind,
            distance=self.distance,
            links=np.array(self.links),
            seed=self.seed,
            **extra,
        )

    @classmethod
    def load(cls, path, link_distance: bool = True) -> Dataset:
        """``link_distance=False``: leave the per-link distances in the file (the trainer reads the
        groups' labels and distances; per link they are 136 of a sample's 457 bytes)."""
        with np.load(path, allow_pickle=False) as z:
            ld = z["link_distance"] if link_distance and "link_distance" in z.files else None
            gl = z["group_labels"] if "group_labels" in z.files else None
            gd = z["group_distance"] if "group_distance" in z.files else None
            rng = float(z["distance_range_m"]) if "distance_range_m" in z.files else float("inf")
            return cls(
                z["q"],
                z["labels"],
                z["kind"],
                z["distance"],
                [str(s) for s in z["links"]],
                int(z["seed"]),
                ld,
                gl,
                gd,
                distance_range=rng,
            )

    def digest(self) -> str:
        # The arrays' bytes fed in place (the same hash as of their joined copies, without the copies:
        # 1.9 GB at 6.58M samples).
        h = hashlib.sha256()
        for a in (self.q, self.labels):
            h.update(memoryview(np.ascontiguousarray(a)).cast("B"))
        return h.hexdigest()[:16]

    @classmethod
    def join(cls, parts: list[Dataset], consume: bool = False) -> Dataset:
        """One training set from several files (say, the default set and more made with another
        seed). They must label the same links; per-group labels and distances are kept only when
        every part has them. ``seed``: the first part's; ``sources``: each part's seed, size, digest.
        ``consume``: each array is dropped from the parts once joined, so the peak is the joined
        set and one field more, not twice the data (7.5M samples are ~10 GB: joined beside their
        parts they did not fit this 23 GB VM with training's own memory on top)."""
        if not parts:
            raise ValueError("no datasets to join")
        if len(parts) == 1:
            return parts[0]
        for k, p in enumerate(parts[1:], 1):
            if p.links != parts[0].links:
                raise ValueError(
                    f"part {k + 1} labels other links than part 1 ({len(p.links)} vs "
                    f"{len(parts[0].links)}): made for another hand model"
                )
            if (
                p.group_labels is not None
                and parts[0].group_labels is not None
                and p.group_labels.shape[1:] != parts[0].group_labels.shape[1:]
            ):
                raise ValueError(
                    f"part {k + 1}'s group labels {p.group_labels.shape[1:]} differ from part 1's "
                    f"{parts[0].group_labels.shape[1:]}"
                )

        sources = [{"seed": p.seed, "samples": int(len(p.q)), "digest": p.digest()} for p in parts]
        with_distance = all(len(p.distance) == len(p.q) for p in parts)

        def cat(name):
            arrays = [getattr(p, name) for p in parts]
            if consume:
                for p in parts:
                    setattr(p, name, None)
            return None if any(a is None for a in arrays) else np.concatenate(arrays)

        fields = {
            name: cat(name)
            for name in ("q", "labels", "kind", "distance", "link_distance", "group_labels", "group_distance")
        }
        if not with_distance:
            fields["distance"] = np.zeros(0)
        joined = cls(
            **fields, links=parts[0].links, seed=parts[0].seed, distance_range=min(p.distance_range for p in parts)
        )
        joined.sources = sources
        return joined


def _sample_chunks(pool, sampler, n: int, seed0: int, sigmas, chunk: int, progress, extra: tuple = ()) -> np.ndarray:
    """``n`` samples from ``sampler`` in chunks over the pool: chunk i has seed ``seed0 + i`` and
    the i-th jitter of ``sigmas`` in turn (and ``extra``, appended to every job)."""
    jobs = [
        (seed0 + i, min(chunk, n - i * chunk), sigmas[i % len(sigmas)], *extra) for i in range((n + chunk - 1) // chunk)
    ]
    parts = []
    for part in pool.map(sampler, jobs):
        parts.append(part)
        if progress:
            progress(len(part))
    return np.concatenate(parts) if parts else np.zeros((0, 16))


def cpu_workers(requested: int | None) -> int:
    """``requested`` processes, or one per core this process may use (None)."""
    if requested is not None:
        if requested < 1:
            raise ValueError(f"workers must be >= 1, got {requested}")
        return requested
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


# The jitters (rad) of the training recipe's boundary samples (`train-collision generate`'s default).
RECIPE_JITTERS = (0.02, 0.05, 0.1)

KINDS = {"uniform": 0, "boundary": 1, "glove": 2, "group_boundary": 3}


def generate(
    n_uniform: int,
    n_boundary: int,
    n_glove: int,
    seed: int = 0,
    urdf_path: str | None = None,
    with_distance: bool = False,
    workers: int | None = None,
    boundary_sigma=0.04,
    progress=None,
    n_group_boundary: int = 0,
    boundary_groups=None,
) -> Dataset:
    """Exact labels for a mix of sample kinds, on ``workers`` processes (default: all cores).

    ``boundary_sigma``: the jitter (rad) around boundary points; a tuple splits the boundary
    samples evenly over several jitters (the training recipe's: RECIPE_JITTERS).
    ``boundary_groups``: the pair groups (indices into ``structure.pair_groups``) whose boundaries
    the group-boundary samples are drawn near (default: every group, evenly)."""
    from collect.robots.leap import HandModel

    workers = cpu_workers(workers or None)
    hand = HandModel.load(urdf_path)
    links = hand_links(hand)
    if boundary_groups:
        n_groups = len(pair_groups(hand, links)[0])
        bad = [g for g in boundary_groups if not 0 <= int(g) < n_groups]
        if bad:
            raise ValueError(f"boundary groups {bad}: this hand has groups 0..{n_groups - 1}")
    rng = np.random.default_rng(seed)
    chunk = 2000
    with ProcessPoolExecutor(workers, initializer=init_worker, initargs=(urdf_path,)) as pool:
        sigmas = tuple(boundary_sigma) if isinstance(boundary_sigma, (tuple, list)) else (boundary_sigma,)
        q_b = _sample_chunks(pool, boundary_chunk, n_boundary, seed * 1000, sigmas, chunk, progress)
        q_gb = _sample_chunks(
            pool,
            group_boundary_chunk,
            n_group_boundary,
            seed * 1000 + 500,
            sigmas,
            chunk,
            progress,
            (tuple(int(g) for g in boundary_groups),) if boundary_groups else (),
        )
        q_u = rng.uniform(hand.lower, hand.upper, (n_uniform, 16))
        q_g = glove_like(rng, n_glove, hand.lower, hand.upper)
        q = np.concatenate([q_u, q_b, q_g, q_gb])
        kind = np.concatenate(
            [np.zeros(n_uniform, int), np.ones(len(q_b), int), np.full(n_glove, 2), np.full(len(q_gb), 3)]
        )
        labels, dist, link_dist, group_labels, group_dist = [], [], [], [], []
        for lab, d, ld, gl, gd in pool.map(
            _label_chunk, [(q[i : i + chunk], with_distance) for i in range(0, len(q), chunk)]
        ):
            labels.append(lab)
            dist.append(d)
            link_dist.append(ld)
            group_labels.append(gl)
            group_dist.append(gd)
            if progress:
                progress(len(lab))
    groups, _ = pair_groups(hand, links)
    return Dataset(
        q,
        np.concatenate(labels) if labels else np.zeros((0, len(links)), bool),
        kind,
        np.concatenate(dist) if dist else np.zeros(0),
        links,
        seed,
        (np.concatenate(link_dist) if link_dist else np.zeros((0, len(links)))) if with_distance else None,
        np.concatenate(group_labels)
        if group_labels
        else np.zeros((0, len(groups), max(len(g.links) for g in groups)), bool),
        (np.concatenate(group_dist) if group_dist else np.zeros((0, len(groups)))) if with_distance else None,
        distance_range=DISTANCE_RANGE_M if with_distance else float("inf"),
    )
