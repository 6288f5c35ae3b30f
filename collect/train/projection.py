"""The exact nearest collision-free hand: what the CCN is trained toward.

``ExactProjector.project(q_raw, margin)`` solves min ||q - q_raw|| over the joint limits subject to
every checked pair's exact signed distance (coal, through pinocchio) being at least ``margin``.
Each nearby pair is its own constraint, with its analytic gradient: the pair's witness points
move with their links (pinocchio's joint Jacobians), and the distance changes at the rate the
points approach along the contact normal, d' = n . (v_2(p_2) - v_1(p_1)). SLSQP (scipy) solves it.
Deep in contact, where the pairs' linearised constraints contradict each other and a solve from the
hand itself stalls, it starts again from a clear point on the way to the open hand (``feasible_start``)."""

from __future__ import annotations

import numpy as np


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (K, 3) arrays (np.cross costs ~80 us a call on small arrays)."""
    return np.stack(
        [
            a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0],
        ],
        axis=1,
    )


class ExactProjector:
    """``window`` (m): pairs whose bounding spheres come within this of the margin are looked at;
    ``near`` (m): of those, the pairs within this of the margin at the start are constraints
    (more are added, and the problem solved again, if the answer brings another pair closer)."""

    def __init__(self, hand, window: float = 0.003, near: float = 0.003, max_iter: int = 40):
        from collect.robots.models import exact_geometry_data

        if hand.geom_model is None:
            raise ValueError("the hand model has no collision geometry to project against")
        self.hand = hand
        self.model, self.geom = hand.model, hand.geom_model
        self.data = self.model.createData()
        self.gdata = exact_geometry_data(self.geom)
        self.window, self.near, self.max_iter = window, near, max_iter
        objs = self.geom.geometryObjects
        centre, radius = [], []
        for o in objs:  # each geometry's bounding sphere, in its own frame
            o.geometry.computeLocalAABB()
            centre.append(np.asarray(o.geometry.aabb_center, float))
            radius.append(float(o.geometry.aabb_radius))
        self.centre, self.radius = np.array(centre), np.array(radius)
        self.first = np.array([cp.first for cp in self.geom.collisionPairs], np.int64)
        self.second = np.array([cp.second for cp in self.geom.collisionPairs], np.int64)
        self.joint_first = np.array([objs[int(i)].parentJoint for i in self.first], np.int64)
        self.joint_second = np.array([objs[int(i)].parentJoint for i in self.second], np.int64)
        # support[j, v] = 1 when velocity v moves joint j's body (its ancestors' joints and its own)
        self.support = np.zeros((self.model.njoints, self.model.nv))
        for j in range(1, self.model.njoints):
            k = j
            while k > 0:
                self.support[j, self.model.idx_vs[k]] = 1.0
                k = self.model.parents[k]
        self.distance_calls = 0

    def _place(self, q_named: np.ndarray) -> None:
        import pinocchio as pin

        pin.forwardKinematics(self.model, self.data, self.hand.to_pin(q_named))
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata)

    def candidate_pairs(self, q_named: np.ndarray, window: float) -> np.ndarray:
        """Indices of the pairs whose bounding spheres are closer than ``window`` (a lower bound on
        their distance: the others are certainly farther)."""
        self._place(q_named)
        c = np.array([M.act(x) for M, x in zip(self.gdata.oMg, self.centre)])
        gap = (
            np.linalg.norm(c[self.first] - c[self.second], axis=1) - self.radius[self.first] - self.radius[self.second]
        )
        return np.flatnonzero(gap < window)

    def distances(self, q_named: np.ndarray, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pairs' exact signed distances (m, negative in contact) and their gradients with respect
        to the named joints, (K,) and (K, joints)."""
        import pinocchio as pin

        self.distance_calls += 1
        q = self.hand.to_pin(q_named)
        pin.computeJointJacobians(self.model, self.data, q)  # the joints' placements too
        pin.updateGeometryPlacements(self.model, self.data, self.geom, self.gdata)
        k = len(pairs)
        d, n, p1, p2 = np.empty(k), np.empty((k, 3)), np.empty((k, 3)), np.empty((k, 3))
        for i, pair in enumerate(pairs):
            r = pin.computeDistance(self.geom, self.gdata, int(pair))
            d[i], n[i], p1[i], p2[i] = r.min_distance, r.normal, r.getNearestPoint1(), r.getNearestPoint2()
        # data.J is the world-frame spatial Jacobian: a point p of joint j's body moves at v + w x p,
        # and n . (w x p) = (p x n) . w.
        jac = self.data.J[None] * self.support[:, None, :]
        a1 = np.concatenate([n, _cross(p1, n)], axis=1)
        a2 = np.concatenate([n, _cross(p2, n)], axis=1)
        grad = np.einsum("ki,kij->kj", a2, jac[self.joint_second[pairs]]) - np.einsum(
            "ki,kij->kj", a1, jac[self.joint_first[pairs]]
        )
        return d, grad[:, self.hand.index]

    def min_distance(self, q_named: np.ndarray, window: float) -> float:
        """The smallest exact distance over the pairs whose spheres come within ``window`` (``window``
        itself when none does: the others are farther)."""
        cand = self.candidate_pairs(q_named, window)
        return float(self.distances(q_named, cand)[0].min()) if len(cand) else window

    def feasible_start(self, q_raw: np.ndarray, margin: float, steps: int = 12) -> np.ndarray:
        """A point clear of ``margin`` on the segment from ``q_raw`` to the open hand (all joints at
        zero, inside the limits), by bisection: the solver's start where starting from ``q_raw``
        fails. Deep in contact (~15-30 mm, 5.2% of the CCN's training rows) the pairs' linearised
        constraints contradict each other and SLSQP stops where it began; from a free point it only
        has to slide along the boundary toward ``q_raw``."""
        from collect.teleop.safety import bisect_segment

        q_open = np.clip(np.zeros_like(q_raw), self.hand.lower, self.hand.upper)
        window = margin + self.window
        if self.min_distance(q_open, window) < margin:
            return q_open  # the model's open hand is itself in contact: nothing better to offer
        toward_open = q_open - q_raw  # clear at fraction 1, in contact at 0
        clear, _ = bisect_segment(lambda q: self.min_distance(q, window) < margin, q_raw, toward_open, 1.0, 0.0, steps)
        return q_raw + clear * toward_open

    def project(self, q_raw: np.ndarray, margin: float) -> np.ndarray:
        """The nearest configuration to ``q_raw`` whose exact distances are all >= ``margin`` (m), as
        far as SLSQP finds it (a local minimum); ``q_raw`` itself when it already is. Solved from
        ``q_raw``; where that ends in contact, again from ``feasible_start``, and the nearer
        clear answer is kept (the start itself where the solver leaves it in contact)."""
        q_raw = np.asarray(q_raw, float)
        window = margin + self.window
        cand = self.candidate_pairs(q_raw, window)
        if len(cand) == 0:
            return q_raw.copy()
        d, _ = self.distances(q_raw, cand)
        if d.min() >= margin:
            return q_raw.copy()
        pairs = cand[d < margin + self.near]
        q, d_min = self._solve(q_raw, q_raw, margin, pairs)
        tol = 1e-5  # SLSQP's answers sit on the margin, to within its tolerance
        if d_min >= margin - tol:
            return q
        start = self.feasible_start(q_raw, margin)
        cand = self.candidate_pairs(start, window)
        if len(cand):  # the pairs in contact at q_raw and those near the start
            d, _ = self.distances(start, cand)
            pairs = np.union1d(pairs, cand[d < margin + self.near])
        q, d_min = self._solve(q_raw, start, margin, pairs)
        clear = d_min >= margin - tol
        return q if clear and np.linalg.norm(q - q_raw) <= np.linalg.norm(start - q_raw) else start

    def project_from(self, q_raw: np.ndarray, q_start: np.ndarray, margin: float) -> np.ndarray | None:
        """The nearest configuration to ``q_raw`` clear by ``margin``, solved from ``q_start`` (e.g.
        another method's answer: a local minimum in its basin); None where it ends within the margin.
        The constraints are the pairs near the margin at ``q_raw`` and at the start."""
        q_raw, q_start = np.asarray(q_raw, float), np.asarray(q_start, float)
        window = margin + self.window
        pairs = [np.zeros(0, dtype=np.int64)]
        for q in (q_raw, q_start):
            cand = self.candidate_pairs(q, window)
            if len(cand):
                d, _ = self.distances(q, cand)
                pairs.append(cand[d < margin + self.near])
        pairs = np.unique(np.concatenate(pairs))
        if not len(pairs):
            return q_raw.copy()
        q, d_min = self._solve(q_raw, q_start, margin, pairs)
        return q if d_min >= margin - 1e-5 else None

    def _solve(
        self, q_raw: np.ndarray, q_start: np.ndarray, margin: float, pairs: np.ndarray
    ) -> tuple[np.ndarray, float]:
        """SLSQP from ``q_start`` with ``pairs`` as constraints; solved again with more pairs where
        its answer brings others within the margin. Returns the answer and its ``min_distance``
        (computed here to decide whether to solve again)."""
        from scipy.optimize import minimize

        window = margin + self.window
        bounds = list(zip(self.hand.lower, self.hand.upper))
        q = q_start
        for _ in range(4):
            cache = {}

            def evaluate(x, pairs=pairs, cache=cache):
                key = x.tobytes()
                if key not in cache:
                    cache[key] = self.distances(x, pairs)
                return cache[key]

            res = minimize(
                lambda x: float(np.sum((x - q_raw) ** 2)),
                q,
                jac=lambda x: 2.0 * (x - q_raw),
                method="SLSQP",
                bounds=bounds,
                constraints=[
                    {"type": "ineq", "fun": lambda x: evaluate(x)[0] - margin, "jac": lambda x: evaluate(x)[1]}
                ],
                options={"maxiter": self.max_iter, "ftol": 1e-10},
            )
            q = np.clip(res.x, self.hand.lower, self.hand.upper)
            cand = self.candidate_pairs(q, window)
            if not len(cand):
                return q, window  # as min_distance: nothing within the window
            d, _ = self.distances(q, cand)
            if not np.setdiff1d(cand[d < margin - 1e-6], pairs).size:
                break
            pairs = np.union1d(pairs, cand[d < margin + self.near])
        return q, float(d.min())


_WORKER: dict = {}


def _init_worker(urdf_path: str | None, margin: float) -> None:
    from collect.robots.leap import HandModel

    hand = HandModel.load(urdf_path)
    _WORKER["projector"], _WORKER["margin"] = ExactProjector(hand), margin


def _project_chunk(qs: np.ndarray) -> np.ndarray:
    p = _WORKER["projector"]
    return np.array([p.project(q, _WORKER["margin"]) for q in qs]).reshape(len(qs), -1)


def project_many(
    qs: np.ndarray,
    margin: float,
    urdf_path: str | None = None,
    workers: int | None = None,
    progress=None,
    chunk: int = 500,
) -> np.ndarray:
    """``ExactProjector.project`` of every row, on ``workers`` processes (default: all cores);
    ``progress(done, total)`` after each chunk."""
    from concurrent.futures import ProcessPoolExecutor

    from collect.train.collision_data import cpu_workers

    qs = np.asarray(qs, float)
    out = np.empty_like(qs)
    starts = list(range(0, len(qs), chunk))
    with ProcessPoolExecutor(
        cpu_workers(workers or None), initializer=_init_worker, initargs=(urdf_path, margin)
    ) as pool:
        done = 0
        for s, res in zip(starts, pool.map(_project_chunk, [qs[s : s + chunk] for s in starts])):
            out[s : s + len(res)] = res
            done += len(res)
            if progress is not None:
                progress(done, len(qs))
    return out
