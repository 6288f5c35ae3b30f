"""Benchmark: glove -> LEAP hand retargeting, ours (map -> CPN -> CCN -> safety with the exact check)
against dex-retargeting 0.5.0 (vector and DexPilot, LEAP right configs), on the same glove stream.

The stream: every task's scripted glove motion, the calibration motion, and glove-like random hands.
dex-retargeting takes 21 hand keypoints (MANO order), made from the same glove values through the
SMPL-X hand skeleton (flexion about each finger's bend axis), expressed in the robot hand's frame by
one fixed rotation fitted on the open hand. Every output frame of every method is checked by the
exact self-collision check of the project's model. Each method runs the stream once untimed before
the timed pass (ours: that cold pass is reported too, as ``ours_p99_cold_ms``). Also: the CCN's
deviation against an optimal projection (SLSQP minimising ||q - q_raw|| subject to the exact signed
distance >= margin) on the same colliding inputs. Needs `pip install dex-retargeting==0.5.0` and the
vendor's LEAP URDF, which dex-retargeting loads (``COLLECT_VENDOR_ROBOTS``: a folder with
leap_hand/leap_hand_right.urdf). Last line: one JSON object (keys in docs/benchmarks.md)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from collect.config import known_tasks, load_rig, load_task
from collect.robots.leap import JOINT_NAMES, HandModel
from collect.robots.models import LEAP_VELOCITY
from collect.sim.operator import ScriptedOperator, calibration_glove_values
from collect.teleop.collision.runtime import CLEARANCE_M, DEFAULT_WEIGHTS, CollisionCorrector
from collect.teleop.hand import LeapAdapter
from collect.teleop.safety import CommandSafety, end_effector_chain
from collect.teleop.skeleton import Skeleton
from collect.teleop.wrist import WristMapper
from collect.train.collision_data import generate
from collect.train.collision_train import binary_metrics, ccn_metrics
from collect.train.projection import ExactProjector

# The vendor model folder (leap_hand/leap_hand_right.urdf): the lab's copy, by default beside the checkout.
ROBOTS = Path(os.environ.get("COLLECT_VENDOR_ROBOTS", Path(__file__).resolve().parents[3] / "shared" / "robots"))
FINGERS = ("thumb", "index", "middle", "ring", "pinky")
GLOVE_PITCH = {
    "thumb": (2, 1, 0),
    "index": (6, 5, 4),
    "middle": (10, 9, 8),
    "ring": (14, 13, 12),
    "pinky": (18, 17, 16),
}
GLOVE_YAW = {"thumb": 3, "index": 7, "middle": 11, "ring": 15, "pinky": 19}
BANDS_MM = ((0, 0.5), (0.5, 1), (1, 2), (2, 5), (5, 1e9))  # |distance to contact| bands of the CPN report


def glove_stream(n_random: int = 800, seed: int = 0) -> np.ndarray:
    rig = load_rig()
    frames = []
    for name in known_tasks():
        task = load_task(name)
        op = ScriptedOperator(task.operator.keyframes, Skeleton(), WristMapper(rig.mapping))
        T = task.operator.keyframes[-1].t
        frames += [op.glove_frame(int(t * 1e9)).values_deg for t in np.linspace(0, T, 200)]
    frames += [calibration_glove_values(t) for t in np.linspace(0, 8, 400)]
    rng = np.random.default_rng(seed)
    for _ in range(n_random):  # a glove-like random hand: closures and spreads, noisy
        v = calibration_glove_values(0.0)
        for f, (a, b, c) in GLOVE_PITCH.items():
            g = rng.beta(0.8, 0.8)
            v[a], v[b], v[c] = 55 * g, 75 * g, 70 * g
            v[GLOVE_YAW[f]] = rng.normal(0, 12)
        frames.append(v + rng.normal(0, 2.0, 28) * (np.arange(28) < 24))
    return np.array(frames)


class GloveKeypoints:
    """21 MANO-order keypoints of the right hand from glove values, via the SMPL-X hand skeleton."""

    def __init__(self):
        self.sk = Skeleton()
        from collect.teleop.skeleton import JOINT_INDEX

        self.idx = JOINT_INDEX
        self.wrist = self.sk.rest[JOINT_INDEX["right_wrist"]]

    def __call__(self, v: np.ndarray) -> np.ndarray:
        sk, J = self.sk, self.idx
        pts = [np.zeros(3)]
        for f in FINGERS:
            chain = [J[f"right_{f}{i}"] for i in (1, 2, 3)]
            pitches = np.radians([v[k] for k in GLOVE_PITCH[f]])  # MCP, PIP, DIP
            R = Rotation.from_euler("y", np.radians(v[GLOVE_YAW[f]]))  # spread
            p = sk.rest[chain[0]] - self.wrist
            pts.append(p.copy())
            bend_axis = np.array([0.0, 0.0, 1.0]) if f != "thumb" else np.array([0.7, 0.0, 0.7]) / np.hypot(0.7, 0.7)
            for k in range(3):
                R = R * Rotation.from_rotvec(bend_axis * pitches[k])
                bone = (
                    (sk.rest[chain[k + 1]] - sk.rest[chain[k]])
                    if k < 2
                    else 0.8 * (sk.rest[chain[2]] - sk.rest[chain[1]])
                )
                p = p + R.apply(bone)
                pts.append(p.copy())
        return np.array(pts)


def _dex(config_name: str):
    import dex_retargeting
    from dex_retargeting.retargeting_config import RetargetingConfig

    RetargetingConfig.set_default_urdf_dir(str(ROBOTS))
    path = Path(dex_retargeting.__file__).parent / "configs" / "teleop" / config_name
    return RetargetingConfig.load_from_file(path).build()


def _ref(retargeting, kp):
    idx = retargeting.optimizer.target_link_human_indices
    if retargeting.optimizer.retargeting_type == "POSITION":
        return kp[idx, :]
    return kp[idx[1, :], :] - kp[idx[0, :], :]


def _pct(a, p):
    return float(np.percentile(np.asarray(a) * 1e3, p))


def optimal_projection(hand, q_raw, margin=0.0005, maxiter: int = 300) -> np.ndarray:
    """The nearest configuration (joint space) whose exact signed distance is >= margin (SLSQP).

    Run to convergence: at 60 iterations ~3% of inputs stopped at the limit, and which ones did
    depended on the BLAS's rounding (the number of threads it started with: a run pinned to one
    core before numpy loaded gave other iterates than one pinned after), so the set the CCN was
    compared on changed between runs of the same weights (ratio 1.29 in one, 1.32 in the next).
    At 300 all 240 of the benchmark's inputs converged, but to answers that still depended on the
    BLAS (mean 0.0603 against 0.0579 rad): the benchmark takes the best of several solves
    (``best_projection``)."""
    cons = {"type": "ineq", "fun": lambda q: hand.min_distance(q) - margin}
    res = minimize(
        lambda q: float(np.sum((q - q_raw) ** 2)),
        q_raw,
        jac=lambda q: 2 * (q - q_raw),
        method="SLSQP",
        bounds=list(zip(hand.lower, hand.upper)),
        constraints=[cons],
        options={"maxiter": maxiter, "ftol": 1e-7},
    )
    return res.x


def best_projection(hand, projector, q_raw, starts=(), margin=0.0005) -> tuple[np.ndarray | None, int]:
    """The optimal projection as the least-moving clear answer (min distance >= margin, to 1e-5 m)
    of four local solves: the reference SLSQP (one min-distance constraint, ``optimal_projection``)
    and the per-pair projector (``ExactProjector.project``) from the hand itself, and the projector
    from each of ``starts`` (the CCN's and the runtime's answers: a minimum in their basins that
    the solves from the hand may miss). Returns it and which solve gave it (0-3), or (None, -1).

    Why more than one: the problem is not convex, and one solver's answer depended on the run. The
    reference alone, on the same 240 inputs and weights, gave a mean deviation of 0.0603 rad in one
    process and 0.0579 in another whose BLAS had started one thread (ratio 1.28 vs 1.33)."""
    cands = [optimal_projection(hand, q_raw, margin), projector.project(q_raw, margin)]
    cands += [projector.project_from(q_raw, s, margin) for s in starts]
    best, best_k = None, -1
    for k, q in enumerate(cands):
        if q is None or hand.min_distance(q) < margin - 1e-5:
            continue
        if best is None or np.linalg.norm(q - q_raw) < np.linalg.norm(best - q_raw):
            best, best_k = q, k
    return best, best_k


def cpn_eval_sets(with_distance: bool = False) -> tuple:
    """The CPN's evaluation sets: 3000 near-boundary hands (seed 777; ``with_distance``: with their
    exact signed distances), 3000 uniform ones (778) and 20000 more near-boundary ones (779, labels
    only: seconds to make). Also what ``collect bench cpn-precision`` compares on."""
    return (
        generate(0, 3000, 0, seed=777, workers=1, with_distance=with_distance),
        generate(3000, 0, 0, seed=778, workers=1),
        generate(0, 20000, 0, seed=779, workers=1),
    )


class _Timed:
    """A callable timed into ``spent[name]`` (ns), its other attributes passed through: swapped in
    for one part of the pipeline during the anatomy pass (``frame_anatomy``), then swapped back."""

    def __init__(self, inner, spent: dict, name: str):
        self._inner, self._spent, self._name = inner, spent, name

    def __call__(self, *args):
        t0 = time.perf_counter_ns()
        out = self._inner(*args)
        self._spent[self._name] += time.perf_counter_ns() - t0
        self._spent[self._name + "_calls"] += 1
        return out

    def __getattr__(self, attr):
        return getattr(self._inner, attr)


PARTS = ("map", "cpn", "ccn", "exact", "filter")


def frame_anatomy(stream, adapter, corrector, safety, open_q, models=()) -> dict[str, np.ndarray]:
    """One more pass of the stream with each part of the pipeline timed, frame by frame: the glove
    map, the CPN and CCN calls, the exact checks (the corrector's and the safety chain's), the
    joint filter, and the rest (the corrector's and the guard's own Python: gates, bisection
    arithmetic, copies), as ns per frame, with ``predicted`` (the CPN called the hand colliding)
    and ``total``; with ``models`` (the hand models whose checks the parts call), ``exact_computed``:
    the checks they computed, the others answered from a model's memory of its last free configuration.
    Its timers add ~0.1 us a call: the headline figures come from untimed passes."""
    spent = dict.fromkeys([*PARTS, *(p + "_calls" for p in PARTS)], 0)
    nets, guard = corrector.nets, safety.guards[0]
    saved = (nets.cpn, nets.ccn, corrector.in_collision, guard.is_unsafe, safety.joint_filter)
    # The corrector's check and the guard's, each timed as itself (the corrector's runs on the grown
    # hand, the guard's on the exact one), into the same total.
    checks = (_Timed(corrector.in_collision, spent, "exact"), _Timed(guard.is_unsafe, spent, "exact"))
    timed_map = _Timed(adapter, spent, "map")
    safety.reset(open_q)
    corrector.forget()
    nets.cpn, nets.ccn = _Timed(nets.cpn, spent, "cpn"), _Timed(nets.ccn, spent, "ccn")
    corrector.in_collision, guard.is_unsafe = checks
    safety.joint_filter = _Timed(safety.joint_filter, spent, "filter")
    rows = []
    try:
        for v in stream:
            for k in spent:
                spent[k] = 0
            predicted, computed = corrector.predicted, sum(m.checks_computed for m in models)
            t0 = time.perf_counter_ns()
            safety(corrector(timed_map(v)))
            total = time.perf_counter_ns() - t0
            computed = sum(m.checks_computed for m in models) - computed if models else -1
            rows.append(
                [total, corrector.predicted > predicted, *(spent[p] for p in PARTS), computed, spent["exact_calls"]]
            )
    finally:
        nets.cpn, nets.ccn, corrector.in_collision, guard.is_unsafe, safety.joint_filter = saved
        corrector.forget()
    a = np.array(rows, float)
    out = {"total": a[:, 0], "predicted": a[:, 1].astype(bool), "exact_checks": a[:, -1]}
    if models:
        out["exact_computed"] = a[:, -2]
    out.update({p: a[:, 2 + i] for i, p in enumerate(PARTS)})
    out["rest"] = out["total"] - sum(out[p] for p in PARTS)
    return out


def hand_safety(hand, is_unsafe, dt: float) -> CommandSafety:
    """The rig's safety chain for the LEAP hand, as ``EpisodeLoop`` builds it (``end_effector_chain``)."""
    return end_effector_chain(is_unsafe, hand.lower, hand.upper, LEAP_VELOCITY, dt)


def tracking(corrector, safety, raw: np.ndarray, open_q: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """One untimed pass of the glove map's outputs ``raw`` through the corrector and the safety
    chain from ``open_q``: (what was sent, the corrector's targets, frames the safety chain rejected)."""
    safety.reset(open_q)
    corrector.forget()
    guard = safety.guards[0]
    rejected, sent, targets = guard.rejected, [], []
    for q in raw:
        targets.append(corrector(q))
        sent.append(safety(targets[-1]))
    corrector.forget()
    return np.array(sent), np.array(targets), guard.rejected - rejected


class Setup:
    """What every pass shares: the hand (exact and grown), the glove map, the corrector as the rig
    runs it (checks on the grown hand, counted) and the stream."""

    def __init__(self, weights: Path, n_random: int):
        rig = load_rig()
        self.hand = hand = HandModel.project_right()
        self.adapter = LeapAdapter(rig.end_effector.glove_map, hand.lower, hand.upper)
        self.checks = [0]
        # The corrector checks on the hand grown by CLEARANCE_M (as the rig runs it: correction_check);
        # the safety chain on the exact hand.
        self.clear = clear = hand.with_clearance(CLEARANCE_M)

        def in_collision(q):  # the exact check, counted (how many each frame costs)
            self.checks[0] += 1
            return hand.in_collision(q)

        def clear_of_contact(q):  # the corrector's, counted too
            self.checks[0] += 1
            return clear.in_collision(q)

        self.corrector = CollisionCorrector.load(weights, clear_of_contact)
        self.stream = glove_stream(n_random)
        self.n_moving = len(self.stream) - n_random  # glove_stream: the moving hand's frames, then the random hands
        self.dt = 1.0 / rig.control_rate_hz
        # Ours: map -> CPN -> CCN -> exact line search back toward the glove -> joint filter -> exact
        # check with bisection fallback; the rig's velocity and acceleration limits (EpisodeLoop).
        self.safety = hand_safety(hand, in_collision, self.dt)

    def timed_pass(self) -> np.ndarray:
        safety, corrector, adapter = self.safety, self.corrector, self.adapter
        safety.reset(adapter.open_q)
        corrector.forget()
        t_pass = []
        for v in self.stream:
            t0 = time.perf_counter()
            safety(corrector(adapter(v)))
            t_pass.append(time.perf_counter() - t0)
        return np.array(t_pass)


def ours_passes(s: Setup) -> dict:
    """A cold pass (reported, not the headline: a control loop runs for minutes), the measured pass
    with its counters, two more passes for the per-frame minimum, and the anatomy pass."""
    corrector, safety, adapter = s.corrector, s.safety, s.adapter
    cold_t = s.timed_pass()
    corrector.predicted = corrector.slow = corrector.temporal = corrector.temporal_misses = 0
    corrector.forget()
    safety.reset(adapter.open_q)
    ours_t, ours_cpu, ours_out, raw, ours_checks, ours_pred = [], [], [], [], [], []
    for v in s.stream:
        s.checks[0], predicted = 0, corrector.predicted
        c0 = time.thread_time()
        t0 = time.perf_counter()
        q_raw = adapter(v)
        q = safety(corrector(q_raw))
        ours_t.append(time.perf_counter() - t0)
        ours_cpu.append(time.thread_time() - c0)  # CPU time: what the work costs, without the VM's stalls
        ours_out.append(q)
        raw.append(q_raw)
        ours_checks.append(s.checks[0])
        ours_pred.append(corrector.predicted > predicted)
    r = {
        "cold_t": cold_t,
        "ours_t": ours_t,
        "ours_cpu": ours_cpu,
        "ours_out": np.array(ours_out),
        "raw": np.array(raw),
        "ours_checks": np.array(ours_checks),
        "ours_pred": np.array(ours_pred),
        "ours_slow": corrector.slow,  # frames whose first CCN step fell short: the latency tail
        "ours_temporal": corrector.temporal,
        "ours_temporal_misses": corrector.temporal_misses,
    }
    # The pipeline is deterministic (the same work per frame): the per-frame minimum of three passes
    # separates what the work costs from this VM's stalls.
    r["passes"] = [np.array(ours_t), s.timed_pass(), s.timed_pass()]
    r["ours_min3"] = np.min(r["passes"], axis=0)
    r["anatomy"] = frame_anatomy(s.stream, adapter, corrector, safety, adapter.open_q, (s.hand, s.clear))
    r["n_moving"] = s.n_moving
    r["ours_col"] = np.mean([s.hand.in_collision(q) for q in r["ours_out"]])
    r["raw_col"] = np.mean([s.hand.in_collision(q) for q in r["raw"]])
    return r


def carried_deviation(s: Setup, raw: np.ndarray) -> list[float]:
    """What carrying the last frame's correction (CollisionCorrector.from_previous) costs: mean
    deviation on the predicted frames, frame to frame as the pipeline runs, and each frame alone."""
    corrector = s.corrector
    corrector.forget()
    carried = []
    for q in raw:
        predicted = corrector.predicted
        q_sent = corrector(q)
        if corrector.predicted > predicted:
            carried.append((q_sent, corrector.correct(q), q))
    corrector.forget()
    return [np.mean([np.linalg.norm(c[k] - c[2]) for c in carried]) if carried else float("nan") for k in (0, 1)]


def tracking_pass(s: Setup, raw: np.ndarray) -> dict:
    """What was sent against the corrector's targets on the moving hand under the rig's limits; the
    corrector on the grown hand (as the rig runs it) and on the exact one (targets on the contact
    surface, where the filter's steps between them dip into it)."""
    sent, targets, rejected = tracking(s.corrector, s.safety, raw, s.adapter.open_q)
    on_contact = CollisionCorrector(s.corrector.nets, s.hand.in_collision)
    sent0, targets0, rejected0 = tracking(
        on_contact, hand_safety(s.hand, s.hand.in_collision, s.dt), raw, s.adapter.open_q
    )
    gaps = [np.linalg.norm(a - b, axis=1)[: s.n_moving] for a, b in ((sent, targets), (sent0, targets0))]
    return {
        "lag": [float(np.mean(g)) for g in gaps],
        "lag_p95": [float(np.percentile(g, 95)) for g in gaps],
        "rejected": rejected,
        "rejected0": rejected0,
    }


def dex_passes(s: Setup) -> dict:
    """dex-retargeting (vector, DexPilot) on the same stream as keypoints: a warm-up pass (timed too,
    for the per-frame minimum), then the timed pass from the same solver state."""
    hand = s.hand
    kp_of = GloveKeypoints()
    kps = np.array([kp_of(v) for v in s.stream])
    robot_tips = hand.frame_positions(
        np.zeros(16), [f for f in ("thumb_tip_head", "index_tip_head", "middle_tip_head", "ring_tip_head")]
    )
    base = hand.frame_positions(np.zeros(16), ["base"])[0]
    open_kp = kp_of(np.where(np.arange(28) < 24, 0.0, calibration_glove_values(0.0)))
    human_vecs = open_kp[[4, 8, 12, 16]] - open_kp[0]
    R_fit, _ = Rotation.align_vectors(robot_tips - base, human_vecs)
    kps = np.einsum("ij,nkj->nki", R_fit.as_matrix(), kps)
    results = {}
    for label, cfg_name in (("vector", "leap_hand_right.yml"), ("dexpilot", "leap_hand_right_dexpilot.yml")):
        r = _dex(cfg_name)
        names = list(r.joint_names)
        order = [names.index(n) for n in JOINT_NAMES]
        warm = []
        for kp in kps:
            ref = _ref(r, kp)
            t0 = time.perf_counter()
            r.retarget(ref)
            warm.append(time.perf_counter() - t0)
        r.reset()
        times, outs = [], []
        for kp in kps:
            ref = _ref(r, kp)
            t0 = time.perf_counter()
            qpos = r.retarget(ref)
            times.append(time.perf_counter() - t0)
            outs.append(np.asarray(qpos)[order])
        outs = np.array(outs)
        results[label] = {
            "times": times,
            "collision_frac": float(np.mean([hand.in_collision(q) for q in outs])),
            "min_of_2": np.minimum(warm, times),
        }
    return results


def cpn_figures(s: Setup) -> dict:
    """The CPN on fresh near-boundary (3000 and 20000) and uniform hands, and by distance to contact."""
    fresh_b, fresh_u, large_b = cpn_eval_sets(with_distance=True)
    nets = s.corrector.nets
    pred_b = np.array([nets.predicts_collision(q) for q in fresh_b.q])
    r = {
        "fresh_b": fresh_b,
        "large_b": large_b,
        "cpn_b": binary_metrics(pred_b, fresh_b.any),
        "cpn_u": binary_metrics([nets.predicts_collision(q) for q in fresh_u.q], fresh_u.any),
        # on 3000 hands the balanced accuracy's standard error is ~0.004: the larger set too
        "cpn_large": binary_metrics([nets.predicts_collision(q) for q in large_b.q], large_b.any),
    }
    depth_mm = np.abs(fresh_b.distance) * 1e3
    bands = {}
    for lo, hi in BANDS_MM:
        m = (depth_mm >= lo) & (depth_mm < hi)
        bands[(lo, hi)] = (
            int(m.sum()),
            binary_metrics(pred_b[m], fresh_b.any[m])["balanced_accuracy"] if m.any() else float("nan"),
        )
    r.update(
        depth_mm=depth_mm,
        bands=bands,
        beyond={
            b: binary_metrics(pred_b[depth_mm >= b], fresh_b.any[depth_mm >= b])["balanced_accuracy"] for b in (1, 2, 5)
        },
    )
    return r


def ccn_figures(s: Setup, raw: np.ndarray, fresh_b, n_projection: int) -> dict:
    """The CCN before the fallback on colliding inputs, and its deviation (and the runtime's)
    against the optimal projection on ``n_projection`` of them."""
    hand, corrector = s.hand, s.corrector
    nets = corrector.nets
    colliding = np.concatenate([raw[[hand.in_collision(q) for q in raw]], fresh_b.q[fresh_b.any]])
    ccn_eval, ccn_out = ccn_metrics(nets, hand, colliding)  # the trainer's validation, on these inputs
    rng = np.random.default_rng(1)
    pick = rng.choice(len(colliding), min(n_projection, len(colliding)), replace=False)
    dev_ccn, dev_opt, dev_run, solved = [], [], [], []
    projector = ExactProjector(hand)
    opt_from = np.zeros(4, int)  # which of best_projection's 4 solves gave each optimum
    for i in pick:
        q_raw, q_run = colliding[i], corrector.correct(colliding[i])
        q_opt, k = best_projection(hand, projector, q_raw, (ccn_out[i], q_run))
        if q_opt is None:
            continue  # no start found a clear q; compare only where one did
        opt_from[k] += 1
        solved.append(i)
        dev_opt.append(np.linalg.norm(q_opt - q_raw))
        dev_ccn.append(np.linalg.norm(ccn_out[i] - q_raw))
        dev_run.append(np.linalg.norm(q_run - q_raw))

    def ratio(devs):
        return float(np.mean(devs) / max(np.mean(dev_opt), 1e-9)) if dev_opt and devs else float("nan")

    # The same line search held to the optimizer's margin (min distance >= 0.5 mm), for a fair
    # comparison (the runtime's stops at the collision surface itself).
    fair = CollisionCorrector(nets, lambda q: hand.min_distance(q) < 0.0005, corrector.refine_steps)
    dev_fair = [np.linalg.norm(fair.correct(colliding[i]) - colliding[i]) for i in solved]
    return {
        "colliding": colliding,
        "ccn_free": ccn_eval["collision_free_frac"],
        "ccn_first": ccn_eval["first_step_free_frac"],
        "dev_ccn": dev_ccn,
        "dev_opt": dev_opt,
        "dev_run": dev_run,
        "opt_from": opt_from,
        "dev_ratio": ratio(dev_ccn),
        "run_ratio": ratio(dev_run),
        "fair_ratio": ratio(dev_fair),
    }


def batch1_kernels(weights: Path, nets, fresh_b) -> tuple[float, float]:
    """The CPN at batch 1 in numpy and in torch, us per call (why the runtime uses numpy)."""
    import torch

    from collect.train.grouped_mlp import cpn_from_payload

    torch.set_num_threads(1)
    tnet = cpn_from_payload(torch.load(weights, map_location="cpu", weights_only=True))
    # Distinct configurations (the numpy nets remember their last input), one at a time.
    us = nets.norm.to_unit(fresh_b.q[:500].astype(np.float32))
    xs = torch.tensor(us)[:, None, :]
    with torch.inference_mode():
        t0 = time.perf_counter()
        for x in xs:
            tnet(x)
        torch_us = (time.perf_counter() - t0) / len(xs) * 1e6
    t0 = time.perf_counter()
    for u in us:
        nets.cpn(u)
    return (time.perf_counter() - t0) / len(us) * 1e6, torch_us


def main(weights: Path = DEFAULT_WEIGHTS, n_random: int = 800, n_projection: int = 240) -> dict:
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    s = Setup(weights, n_random)
    o = ours_passes(s)
    stream_dev = carried_deviation(s, o["raw"])
    tr = tracking_pass(s, o["raw"])
    results = dex_passes(s)
    c = cpn_figures(s)
    cc = ccn_figures(s, o["raw"], c["fresh_b"], n_projection)
    numpy_us, torch_us = batch1_kernels(weights, s.corrector.nets, c["fresh_b"])
    figures = headline_figures(o, stream_dev, tr, results, c, cc)
    print_report(s, o, stream_dev, tr, results, c, cc, numpy_us, torch_us)
    print(json.dumps(figures))
    return figures


def headline_figures(o: dict, stream_dev, tr: dict, results: dict, c: dict, cc: dict) -> dict:
    """The JSON line's keys."""
    ours_t, ours_cpu, ours_min3, cold_t, passes, anatomy = (
        o["ours_t"],
        o["ours_cpu"],
        o["ours_min3"],
        o["cold_t"],
        o["passes"],
        o["anatomy"],
    )
    n_moving, lag = o["n_moving"], tr["lag"]
    return {
        "ours_p50_ms": round(_pct(ours_t, 50), 4),
        "ours_p99_ms": round(_pct(ours_t, 99), 4),
        "dex_vector_p99_ms": round(_pct(results["vector"]["times"], 99), 3),
        "dex_dexpilot_p99_ms": round(_pct(results["dexpilot"]["times"], 99), 3),
        "speedup_vs_dex_vector": round(_pct(results["vector"]["times"], 99) / max(_pct(ours_t, 99), 1e-9), 1),
        # Each side's p99 of the per-frame minimum of 2 passes (ours: the timed pass and the next;
        # dex-retargeting: its warm-up and timed pass): a slow stretch of a shared VM that falls on
        # one side's single pass moves the ratio above.
        "speedup_vs_dex_vector_min_of_2": round(
            _pct(results["vector"]["min_of_2"], 99) / max(_pct(np.minimum(passes[0], passes[1]), 99), 1e-9), 1
        ),
        "ours_collision_frac": float(o["ours_col"]),
        "dex_vector_collision_frac": round(results["vector"]["collision_frac"], 4),
        "dex_dexpilot_collision_frac": round(results["dexpilot"]["collision_frac"], 4),
        "cpn_balanced_accuracy": round(c["cpn_b"]["balanced_accuracy"], 4),
        "cpn_balanced_accuracy_20k": round(c["cpn_large"]["balanced_accuracy"], 4),
        "ccn_collision_free_frac": round(cc["ccn_free"], 4),
        "ccn_first_step_free_frac": round(cc["ccn_first"], 4),
        "ccn_deviation_ratio_vs_optimal": round(cc["dev_ratio"], 3),
        "runtime_deviation_ratio_vs_optimal": round(cc["run_ratio"], 3),
        "runtime_deviation_ratio_same_margin": round(cc["fair_ratio"], 3),
        **{
            f"ours_predicted_{p}_us": round(float(np.median(anatomy[p][anatomy["predicted"]])) / 1e3, 1)
            for p in (*PARTS, "rest", "total")
        },
        "ours_predicted_exact_checks": round(float(np.mean(anatomy["exact_checks"][anatomy["predicted"]])), 2),
        "ours_predicted_exact_computed": round(float(np.mean(anatomy["exact_computed"][anatomy["predicted"]])), 2),
        "ours_p99_cpu_ms": round(_pct(ours_cpu, 99), 4),
        "ours_p99_min_of_3_ms": round(_pct(ours_min3, 99), 4),
        "ours_p99_cold_ms": round(_pct(cold_t, 99), 4),
        "ours_second_step_frames": int(o["ours_slow"]),
        "ours_carried_frames": int(o["ours_temporal"]),
        # The stream's first part only (the tasks' scripted operator and the calibration motion):
        # a moving hand, as a glove streams it; the random hands after it are independent frames.
        "ours_p99_moving_hand_ms": round(_pct(ours_t[:n_moving], 99), 4),
        "ours_p99_moving_hand_min_of_3_ms": round(_pct(ours_min3[:n_moving], 99), 4),
        "ours_stream_deviation_vs_per_frame": round(stream_dev[0] / max(stream_dev[1], 1e-12), 3),
        "ours_moving_hand_lag_rad": round(lag[0], 4),
        "ours_moving_hand_lag_on_contact_rad": round(lag[1], 4),
        "ours_rejected_frames": int(tr["rejected"]),
        "ours_rejected_frames_on_contact": int(tr["rejected0"]),
        **{f"cpn_balanced_accuracy_beyond_{b}mm": round(v, 4) for b, v in c["beyond"].items()},
    }


def print_report(
    s: Setup, o: dict, stream_dev, tr: dict, results: dict, c: dict, cc: dict, numpy_us: float, torch_us: float
) -> None:
    """The human-readable tables and lines before the JSON line."""
    stream, n_moving, safety = s.stream, s.n_moving, s.safety
    ours_t, ours_cpu, ours_min3, cold_t, anatomy = o["ours_t"], o["ours_cpu"], o["ours_min3"], o["cold_t"], o["anatomy"]
    ours_col, raw_col, ours_slow = o["ours_col"], o["raw_col"], o["ours_slow"]
    ours_temporal, ours_temporal_misses = o["ours_temporal"], o["ours_temporal_misses"]
    lag, lag_p95, rejected, rejected0 = tr["lag"], tr["lag_p95"], tr["rejected"], tr["rejected0"]
    cpn_b, cpn_u, cpn_large, large_b, depth_mm, bands, beyond = (
        c["cpn_b"],
        c["cpn_u"],
        c["cpn_large"],
        c["large_b"],
        c["depth_mm"],
        c["bands"],
        c["beyond"],
    )
    colliding, ccn_free, ccn_first = cc["colliding"], cc["ccn_free"], cc["ccn_first"]
    dev_ccn, dev_opt, dev_run, opt_from = cc["dev_ccn"], cc["dev_opt"], cc["dev_run"], cc["opt_from"]
    dev_ratio, run_ratio, fair_ratio = cc["dev_ratio"], cc["run_ratio"], cc["fair_ratio"]
    print(
        f"retarget benchmark: {len(stream)} glove frames (tasks, calibration motion, random hands); "
        f"raw glove map output in collision: {raw_col:.3f}"
    )
    print(f"{'method':<34}{'p50 ms':>9}{'p99 ms':>9}{'collision frac':>16}{'p99 / ours':>12}")
    for label, t, col in (
        ("ours (map+CPN+CCN+exact check)", ours_t, ours_col),
        ("dex-retargeting vector", results["vector"]["times"], results["vector"]["collision_frac"]),
        ("dex-retargeting DexPilot", results["dexpilot"]["times"], results["dexpilot"]["collision_frac"]),
    ):
        print(f"{label:<34}{_pct(t, 50):>9.3f}{_pct(t, 99):>9.3f}{col:>16.4f}{_pct(t, 99) / _pct(ours_t, 99):>12.1f}")
    print(
        f"ours, thread CPU time instead of wall time (excludes this shared VM's stalls): "
        f"p50 {_pct(ours_cpu, 50):.3f} ms, p99 {_pct(ours_cpu, 99):.3f} ms; per-frame minimum of 3 passes: "
        f"p50 {_pct(ours_min3, 50):.3f} ms, p99 {_pct(ours_min3, 99):.3f} ms; the cold first pass (not in the table): "
        f"p50 {_pct(cold_t, 50):.3f} ms, p99 {_pct(cold_t, 99):.3f} ms"
    )
    ours_checks, ours_pred, t_ms = o["ours_checks"], o["ours_pred"], np.array(ours_t) * 1e3
    print(
        f"ours, frames the CPN calls colliding: {ours_pred.mean():.3f} of the stream, p50 "
        f"{np.percentile(t_ms[ours_pred], 50) if ours_pred.any() else float('nan'):.3f} ms; the others p50 "
        f"{np.percentile(t_ms[~ours_pred], 50):.3f} ms; exact checks a frame: mean {ours_checks.mean():.2f}, "
        f"p99 {np.percentile(ours_checks, 99):.0f}; a second CCN step on {ours_slow} frames"
    )
    print(
        f"ours on the moving hand alone (the stream's first {n_moving} frames: tasks and calibration motion): "
        f"p99 {_pct(ours_t[:n_moving], 99):.3f} ms, "
        f"per-frame minimum of 3 passes {_pct(ours_min3[:n_moving], 99):.3f} ms"
    )
    print(
        f"ours, frame to frame: {ours_temporal} frames corrected along the last frame's correction (no CCN "
        f"call), {ours_temporal_misses} tried and collided; mean deviation on the predicted frames "
        f"{stream_dev[0]:.4f} rad against {stream_dev[1]:.4f} with each frame corrected on its own"
    )
    limits = safety.joint_filter  # the limits the tracking passes ran under, as the chain holds them
    print(
        f"ours, tracking under the rig's limits ({limits.vmax.max():.2f} rad/s, {limits.amax.max():.0f} "
        f"rad/s^2): |sent - corrected target| on the moving hand mean {lag[0]:.4f} rad (p95 {lag_p95[0]:.4f}), "
        f"{rejected} frames rejected by the safety chain's exact check; with the corrector's checks on the "
        f"exact hand instead of {CLEARANCE_M * 1e3:.1f} mm grown (targets on the contact surface): "
        f"{lag[1]:.4f} rad (p95 {lag_p95[1]:.4f}), {rejected0} rejected"
    )
    pred = anatomy["predicted"]
    slowest = anatomy["total"] >= np.percentile(anatomy["total"], 99)
    views = (
        ("predicted frames, median", pred, np.median),
        ("the others, median", ~pred, np.median),
        (f"the slowest 1% ({int(slowest.sum())}), mean", slowest, np.mean),
    )
    print(
        "ours, where a frame's time goes (a pass with each part timed; us): "
        + "; ".join(
            f"{label} " + ", ".join(f"{p} {stat(anatomy[p][m]) / 1e3:.0f}" for p in (*PARTS, "rest", "total"))
            for label, m, stat in views
        )
        + f"; exact checks per predicted frame {np.mean(anatomy['exact_checks'][pred]):.2f} "
        f"({np.mean(anatomy['exact_computed'][pred]):.2f} computed, the others answered from the hand "
        f"model's last free configuration), per slowest frame {np.mean(anatomy['exact_checks'][slowest]):.2f} "
        f"({np.mean(anatomy['exact_computed'][slowest]):.2f})"
    )
    print(f"CPN 'any collision' near the boundary: {cpn_b}")
    print(f"CPN 'any collision' uniform: {cpn_u}")
    print(f"CPN 'any collision' on {len(large_b.q)} more near-boundary hands: {cpn_large}")
    print(f"near-boundary set by exact distance to contact (median {np.median(depth_mm):.2f} mm):")
    print(f"{'|distance| mm':<16}{'n':>7}{'balanced acc':>14}")
    for (lo, hi), (n, acc) in bands.items():
        label = f"{lo}-{hi}" if hi < 1e9 else f">= {lo}"
        print(f"{label:<16}{n:>7}{acc:>14.4f}")
    print("  at least 1 / 2 / 5 mm from contact: " + " / ".join(f"{v:.4f}" for v in beyond.values()))
    print(
        f"CCN on {len(colliding)} colliding inputs: {ccn_free:.4f} collision-free before the fallback "
        f"({ccn_first:.4f} after its first step); "
        f"deviation {np.mean(dev_ccn) if dev_ccn else float('nan'):.4f} rad vs optimal projection "
        f"{np.mean(dev_opt) if dev_opt else float('nan'):.4f} rad over {len(dev_opt)} inputs (ratio {dev_ratio:.2f}); "
        f"CCN + exact line search (what the runtime sends) {np.mean(dev_run) if dev_run else float('nan'):.4f} rad "
        f"(ratio {run_ratio:.2f}; held to the optimizer's 0.5 mm margin: ratio {fair_ratio:.2f})"
    )
    print(
        f"  the optimal projection per input: the least-moving clear answer of 4 solves (reference SLSQP / "
        f"per-pair projector from the hand / from the CCN's answer / from the runtime's): "
        f"{' / '.join(str(int(n)) for n in opt_from)} inputs"
    )
    print(f"CPN at batch 1: numpy {numpy_us:.1f} us, torch {torch_us:.1f} us (ratio {torch_us / numpy_us:.1f})")


if __name__ == "__main__":
    main()
