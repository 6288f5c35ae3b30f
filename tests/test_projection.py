"""The exact projection the CCN is trained toward: its gradients, its answers against the
benchmark's reference optimizer, and the cache of its answers."""

import numpy as np
import pytest

from collect.robots.leap import HandModel
from collect.train.collision_data import Dataset, generate
from collect.train.projection import ExactProjector

HAND = HandModel.project_right()


@pytest.fixture(scope="module")
def colliding():
    ds = generate(0, 400, 0, seed=41, workers=1)
    return ds.q[ds.any]


def test_distance_gradients_match_finite_differences_in_and_out_of_contact(colliding):
    p = ExactProjector(HAND)
    checked_in = checked_out = 0
    for q in colliding[:8]:
        pairs = p.candidate_pairs(q, 0.004)
        d, _ = p.distances(q, pairs)
        pick = pairs[np.argsort(d)[:4]]  # the deepest pair and a few near ones, separated or not
        d, grad = p.distances(q, pick)
        eps = 1e-6
        fd = np.zeros_like(grad)
        for j in range(16):
            e = np.zeros(16)
            e[j] = eps
            fd[:, j] = (p.distances(q + e, pick)[0] - p.distances(q - e, pick)[0]) / (2 * eps)
        scale = np.abs(fd).max(axis=1, keepdims=True) + 1e-9
        assert np.abs(grad - fd).max(axis=1).max() < 1e-4 * scale.max(), (d, grad, fd)
        checked_in += int((d < 0).sum())
        checked_out += int((d > 0).sum())
    assert checked_in >= 8 and checked_out >= 4  # both signs of distance were checked


def test_candidate_pairs_keep_every_pair_within_the_window():
    """The bounding-sphere filter may keep far pairs but never drops a near one."""
    p = ExactProjector(HAND)
    rng = np.random.default_rng(3)
    for q in rng.uniform(HAND.lower, HAND.upper, (5, 16)):
        every = np.arange(len(HAND.geom_model.collisionPairs))
        d, _ = p.distances(q, every)
        kept = set(p.candidate_pairs(q, 0.003).tolist())
        assert set(np.flatnonzero(d < 0.003).tolist()) <= kept


def test_projection_clears_the_margin_and_moves_no_more_than_the_reference_optimizer(colliding):
    from collect.bench.retarget import optimal_projection

    p = ExactProjector(HAND)
    margin = 0.0005
    ours, ref = [], []
    for q in colliding[:6]:
        q_p = p.project(q, margin)
        assert np.all(q_p >= HAND.lower - 1e-12) and np.all(q_p <= HAND.upper + 1e-12)
        assert HAND.min_distance(q_p) >= margin - 1e-6
        assert not HAND.in_collision(q_p)
        ours.append(np.linalg.norm(q_p - q))
        q_r = optimal_projection(HAND, q, margin)
        if HAND.min_distance(q_r) >= margin - 1e-5:
            ref.append(np.linalg.norm(q_r - q))
        else:
            ref.append(np.inf)
    ours, ref = np.array(ours), np.array(ref)
    ok = np.isfinite(ref)
    assert ok.sum() >= 4
    # Each answer is a local minimum, so allow a little; on average no farther than the reference.
    assert ours[ok].mean() <= 1.02 * ref[ok].mean(), (ours, ref)


def test_deep_contacts_are_cleared_from_a_feasible_start_where_solving_from_the_input_fails():
    """Deep in contact (15-30 mm, 5.2% of the CCN's training rows) SLSQP from the
    input stalls; the projector then starts from a clear point on the way to the open hand."""
    p = ExactProjector(HAND)
    margin = 0.001
    ds = generate(300, 0, 0, seed=43, workers=1)
    depth = np.array([HAND.min_distance(q) for q in ds.q])
    deep = ds.q[np.argsort(depth)[:8]]  # the deepest of 300 uniform hands
    assert depth.min() < -0.015
    stalled = 0
    for q in deep:
        cand = p.candidate_pairs(q, margin + p.window)
        d, _ = p.distances(q, cand)
        direct, _ = p._solve(q, q, margin, cand[d < margin + p.near])
        stalled += HAND.min_distance(direct) < margin - 1e-5
        start = p.feasible_start(q, margin)
        assert HAND.min_distance(start) >= margin
        q_p = p.project(q, margin)
        assert HAND.min_distance(q_p) >= margin - 1e-5 and not HAND.in_collision(q_p)
        assert np.linalg.norm(q_p - q) <= np.linalg.norm(start - q) + 1e-9  # never farther than its start
    assert stalled >= 1  # the case the feasible start is for was among them


def test_a_hand_already_clear_of_the_margin_is_returned_as_it_is():
    p = ExactProjector(HAND)
    q = np.clip(np.zeros(16), HAND.lower, HAND.upper)  # the open hand
    assert HAND.min_distance(q) > 0.002
    np.testing.assert_array_equal(p.project(q, 0.001), q)


def test_ccn_targets_are_cached_for_the_same_rows_and_margin_only(tmp_path, colliding):
    from collect.train.collision_train import ccn_targets

    q = colliding[:6]
    ds = Dataset(q, np.ones((len(q), 1), bool), np.ones(len(q), int), np.zeros(len(q)), ["x"], 0)
    cache = tmp_path / "targets.npz"
    logs = []
    first = ccn_targets(ds, 0.001, workers=1, cache=cache, show=False, log=logs.append)
    assert cache.exists() and all(HAND.min_distance(t) >= 0.001 - 1e-6 for t in first)
    again = ccn_targets(ds, 0.001, workers=1, cache=cache, show=False, log=logs.append)
    np.testing.assert_array_equal(first, again)
    assert "made from these 6 rows" in logs[-1]
    other = ccn_targets(ds, 0.0005, workers=1, cache=cache, show=False, log=logs.append)  # another margin
    assert "computing them again" in logs[-2] and not np.array_equal(other, first)
    cache.write_bytes(b"not an npz")
    with pytest.raises(ValueError, match="not a CCN targets file"):
        ccn_targets(ds, 0.001, workers=1, cache=cache, show=False, log=logs.append)


def test_a_solve_from_another_answer_clears_the_margin_and_the_best_of_the_solves_moves_least(colliding):
    """``project_from`` finds a clear hand from a given start (the CCN's answer, in the benchmark);
    ``best_projection`` keeps the least-moving clear answer of its solves and says which it was."""
    from collect.bench.retarget import best_projection, optimal_projection

    p = ExactProjector(HAND)
    margin = 0.0005
    checked = 0
    for q in colliding[:4]:
        toward_open = q + 0.6 * (np.clip(np.zeros(16), HAND.lower, HAND.upper) - q)
        start = p.feasible_start(q, margin)  # a clear point on the way to the open hand
        q_s = p.project_from(q, start, margin)
        if q_s is None:
            continue
        checked += 1
        assert HAND.min_distance(q_s) >= margin - 1e-5 and not HAND.in_collision(q_s)
        assert np.linalg.norm(q_s - q) <= np.linalg.norm(start - q) + 1e-9  # it moved back toward the hand
        best, k = best_projection(HAND, p, q, (start, toward_open), margin)
        assert best is not None and 0 <= k <= 3 and HAND.min_distance(best) >= margin - 1e-5
        others = [optimal_projection(HAND, q, margin), p.project(q, margin), q_s]
        clear = [c for c in others if HAND.min_distance(c) >= margin - 1e-5]
        assert np.linalg.norm(best - q) <= min(np.linalg.norm(c - q) for c in clear) + 1e-9
    assert checked >= 3
    # An input already clear is its own projection.
    q_free = np.clip(np.zeros(16), HAND.lower, HAND.upper)
    assert not HAND.in_collision(q_free)
    assert np.array_equal(p.project_from(q_free, q_free, margin), q_free)
