"""Self-collision networks: exact ground truth, a tiny training run that learns, the shipped
weights, and a runtime that never returns a colliding hand."""

import warnings

import numpy as np
import pytest

from collect.robots.leap import HandModel
from collect.teleop.collision.nets import CollisionNets, Normaliser
from collect.teleop.collision.runtime import DEFAULT_WEIGHTS, CollisionCorrector
from collect.teleop.collision.structure import groups_to_meta, link_labels_from_groups, pair_groups
from collect.teleop.safety import CommandSafety, HoldIfUnsafe, JointSafetyFilter
from collect.train.collision_data import KINDS, Dataset, generate, hand_links, label_batch
from collect.train.collision_train import TrainConfig, binary_metrics, kept_ccn_record, train_all

HAND = HandModel.project_right()


def _runtime_meta(links, groups, **extra) -> dict:
    """The weights file's meta that ``CollisionNets`` reads, for nets built in a test (one CCN step)."""
    return {
        "links": links,
        "lower": list(map(float, HAND.lower)),
        "upper": list(map(float, HAND.upper)),
        "ccn_steps": 1,
        "groups": groups_to_meta(groups),
        **extra,
    }


def test_labels_agree_with_the_exact_check_and_the_mix_is_balanced(tmp_path):
    ds = generate(400, 400, 400, seed=5, workers=2)
    assert ds.q.shape == (1200, 16) and ds.labels.shape == (1200, len(hand_links(HAND)))
    exact = np.array([HAND.in_collision(q) for q in ds.q])
    assert np.array_equal(exact, ds.any)
    uniform, boundary = ds.any[ds.kind == 0].mean(), ds.any[ds.kind == 1].mean()
    assert uniform > 0.7 and 0.3 < boundary < 0.7  # near-boundary samples fall on both sides
    ds.save(tmp_path / "d.npz")
    back = Dataset.load(tmp_path / "d.npz")
    assert np.array_equal(back.labels, ds.labels) and back.links == ds.links
    with_d = generate(0, 40, 0, seed=6, workers=1, with_distance=True)
    with_d.save(tmp_path / "e.npz")
    assert Dataset.load(tmp_path / "e.npz").distance_range == with_d.distance_range < 1.0
    lean = Dataset.load(tmp_path / "e.npz", link_distance=False)  # what the trainer loads
    assert lean.link_distance is None and with_d.link_distance is not None
    assert np.array_equal(lean.group_distance, with_d.group_distance) and lean.digest() == with_d.digest()
    lab, dist, link_dist, glab, group_dist = label_batch(HAND, ds.q[:20], with_distance=True)
    assert np.all((dist <= 1e-9) == lab.any(axis=1))  # signed distance <= 0 exactly when colliding
    # Per link: the smallest distance of its pairs; the overall minimum is the links' minimum, and a
    # link is labelled colliding exactly when its own distance is <= 0.
    assert link_dist.shape == lab.shape and np.allclose(link_dist.min(axis=1), dist)
    assert np.array_equal(link_dist <= 1e-9, lab)
    # Per group: the smallest distance of its pairs, <= 0 exactly when the group's labels say so.
    assert group_dist.shape == glab.shape[:2] and np.allclose(group_dist.min(axis=1), dist)
    assert np.array_equal(group_dist <= 1e-9, glab.any(axis=2))


def test_a_smaller_jitter_puts_boundary_samples_closer_to_contact(tmp_path):
    from conftest import run_cli

    close = generate(0, 300, 0, seed=41, workers=1, with_distance=True, boundary_sigma=0.005)
    wide = generate(0, 300, 0, seed=41, workers=1, with_distance=True, boundary_sigma=0.1)
    near_close, near_wide = (np.median(np.abs(d.distance)) for d in (close, wide))
    assert near_close < 0.5 * near_wide  # metres; the same bisected points, jittered less
    assert 0.2 < close.any.mean() < 0.8  # still on both sides of the boundary
    out = tmp_path / "j.npz"
    r = run_cli(
        "train-collision",
        "generate",
        "--out",
        out,
        "--uniform",
        0,
        "--boundary",
        60,
        "--glove",
        0,
        "--group-boundary",
        0,
        "--seed",
        41,
        "--jitter",
        0.005,
        "--no-distance",
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert np.array_equal(Dataset.load(out).q, close.q[:60])  # the same chunk seeds and jitter
    for bad in ("0", "-0.01"):
        r = run_cli("train-collision", "generate", "--out", tmp_path / "k.npz", "--jitter", bad)
        assert r.returncode != 0 and "--jitter must be > 0" in r.stdout + r.stderr
        assert not (tmp_path / "k.npz").exists()


def test_datasets_join_into_one_training_set_and_refuse_another_hand():
    a = generate(60, 60, 0, seed=31, workers=1, with_distance=True)
    b = generate(40, 0, 40, seed=32, workers=1, with_distance=True)
    ab = Dataset.join([a, b])
    assert len(ab.q) == 200 and np.array_equal(ab.q[60 + 60 :], b.q) and np.array_equal(ab.labels[:120], a.labels)
    assert np.array_equal(ab.kind, np.concatenate([a.kind, b.kind]))
    assert ab.group_labels.shape == (200, *a.group_labels.shape[1:]) and ab.group_distance.shape == (
        200,
        a.group_distance.shape[1],
    )
    assert [s["seed"] for s in ab.sources] == [31, 32] and [s["samples"] for s in ab.sources] == [120, 80]
    assert ab.sources[1]["digest"] == b.digest() and ab.digest() not in (a.digest(), b.digest())
    assert Dataset.join([a]) is a
    # Distances are exact within the labeller's range; the range travels with the data.
    from collect.train.collision_data import DISTANCE_RANGE_M

    assert a.distance_range == DISTANCE_RANGE_M and np.all(a.group_distance <= DISTANCE_RANGE_M)
    assert ab.distance_range == DISTANCE_RANGE_M
    older = Dataset(
        a.q,
        a.labels,
        a.kind,
        a.distance,
        a.links,
        a.seed,
        a.link_distance,
        a.group_labels,
        a.group_distance,
        distance_range=0.02,
    )  # say, a file exact to 20 mm
    assert Dataset.join([older, b]).distance_range == DISTANCE_RANGE_M  # the narrower of the two
    # A part without distances: the joined set has none (the CPN's distance term then refuses it).
    no_dist = generate(30, 0, 0, seed=33, workers=1)
    assert Dataset.join([a, no_dist]).group_distance is None
    assert no_dist.distance_range == float("inf")
    other = Dataset(b.q, b.labels[:, :-1], b.kind, b.distance, b.links[:-1], b.seed)
    with pytest.raises(ValueError, match="another hand model"):
        Dataset.join([a, other])
    with pytest.raises(ValueError, match="no datasets"):
        Dataset.join([])
    # consume=True (the CLI's, for data near the memory's size): the same set; the parts let go of
    # their arrays as they are joined.
    a2, b2 = (
        Dataset(
            **{
                k: getattr(d, k)
                for k in (
                    "q",
                    "labels",
                    "kind",
                    "distance",
                    "links",
                    "seed",
                    "link_distance",
                    "group_labels",
                    "group_distance",
                )
            }
        )
        for d in (a, b)
    )
    consumed = Dataset.join([a2, b2], consume=True)
    for name in ("q", "labels", "kind", "distance", "link_distance", "group_labels", "group_distance"):
        assert np.array_equal(getattr(consumed, name), getattr(ab, name)), name
        assert getattr(a2, name) is None and getattr(b2, name) is None
    assert consumed.sources == ab.sources and consumed.digest() == ab.digest()


def test_pair_groups_cover_every_pair_and_depend_only_on_their_joints():
    links = hand_links(HAND)
    groups, slots = pair_groups(HAND, links)
    # LEAP: one group per finger (against the palm or itself) and one per pair of fingers.
    assert len(groups) == 10 and sorted(len(g.joints) for g in groups) == [4] * 4 + [8] * 6
    assert len(slots) == len(HAND.geom_model.collisionPairs)
    ds = generate(0, 300, 300, seed=8, workers=2, n_group_boundary=300)
    assert ds.group_labels.shape == (900, 10, max(len(g.links) for g in groups))
    # The per-link labels are the groups' labels, merged.
    assert np.array_equal(link_labels_from_groups(ds.group_labels, groups, links), ds.labels)
    # A group's labels stay the same whatever the joints outside it do. (Up to coal's contact
    # tolerance: at a penetration of ~1e-5 m its GJK answers either way, depending on its warm start
    # from the previous query; one sample of these 1200 sits there.)
    rng = np.random.default_rng(0)
    changed = 0
    for g, grp in enumerate(groups):
        q = ds.q[:120].copy()
        other = [j for j in range(16) if j not in grp.joints]
        q[:, other] = rng.uniform(HAND.lower[other], HAND.upper[other], (len(q), len(other)))
        changed += int((label_batch(HAND, q)[3][:, g] != ds.group_labels[:120, g]).any(axis=1).sum())
    assert changed <= 2, changed
    # The group-boundary kind reaches the groups a whole-hand bisection rarely meets first: a finger
    # against the palm collides in several times as many of them.
    gb = ds.group_labels[ds.kind == KINDS["group_boundary"]].any(axis=2).mean(axis=0)
    whole = ds.group_labels[ds.kind == KINDS["boundary"]].any(axis=2).mean(axis=0)
    single = [g for g, grp in enumerate(groups) if len(grp.joints) == 4]
    assert np.all(gb[single] > 2 * whole[single] + 0.02), (gb, whole)


@pytest.mark.parametrize(
    "with_chain,standardised,cpn_inputs",
    [(False, False, False), (True, False, False), (True, True, False), (True, True, True)],
)
def test_numpy_runtime_matches_the_torch_nets(with_chain, standardised, cpn_inputs):
    import torch

    from collect.teleop.collision.structure import chain_angles
    from collect.train.collision_train import weights_payload
    from collect.train.grouped_mlp import apply_correction, build_ccn, build_cpn, cpn_input_features

    links = hand_links(HAND)
    groups, _ = pair_groups(HAND, links)
    torch.manual_seed(0)
    chain = chain_angles(HAND) if with_chain else None
    cpn = build_cpn(groups, 32, 2, HAND.lower, HAND.upper, chain)
    # The CCN may be narrower, and may read its groups' CPN logits (clipped) beside q.
    ccn = build_ccn(groups, 24, 2, HAND.lower, HAND.upper, chain, cpn_inputs=cpn_inputs)
    torch.nn.init.normal_(ccn.weights[-1], std=0.05)  # not the identity, so the correction is exercised
    clip = 0.05  # small enough that the clip is exercised by these untrained logits
    norm = Normaliser(HAND.lower, HAND.upper)
    if standardised:  # the numpy side folds the scaling into its first layer
        fit = torch.tensor(
            norm.to_unit(np.random.default_rng(7).uniform(HAND.lower, HAND.upper, (64, 16)).astype(np.float32))
        )
        cpn.fit_feature_scale(fit)
        with torch.no_grad():
            extra = cpn_input_features(cpn(fit[:16] * 0.3), clip) if cpn_inputs else None
        ccn.fit_feature_scale(fit[:16] * 0.3, extra=extra)
        assert not torch.allclose(cpn.feature_std, torch.ones_like(cpn.feature_std))
    meta = _runtime_meta(links, groups, ccn_cpn_inputs=clip if cpn_inputs else None)
    nets = CollisionNets(weights_payload(cpn, ccn, meta))
    q = np.random.default_rng(1).uniform(HAND.lower, HAND.upper, (20, 16))
    u = torch.tensor(norm.to_unit(q.astype(np.float32)))
    with torch.no_grad():
        z = cpn(u)
        extra = cpn_input_features(z, clip) if cpn_inputs else None
        u_hat = apply_correction(ccn, u, torch.sigmoid(z.amax(dim=2)), extra)
        if cpn_inputs:  # the logits are read: other logits give another correction
            assert (z.abs() > clip).any() and (z.abs() < clip).any()
            assert not torch.allclose(u_hat, apply_correction(ccn, u, torch.sigmoid(z.amax(dim=2)), extra * 0.5))
    for i in range(len(q)):
        assert np.allclose(nets.group_logits(q[i]), z[i].numpy(), atol=1e-4)
        assert np.allclose(nets.correct(q[i]), norm.from_unit(u_hat[i].numpy()), atol=1e-4)
        # Per link: its largest logit over the groups it is in.
        zl = [
            max(float(z[i, g, grp.links.index(lk)]) for g, grp in enumerate(groups) if lk in grp.links) for lk in links
        ]
        assert np.allclose(nets.link_probabilities(q[i]), 1 / (1 + np.exp(-np.array(zl))), atol=1e-5)
    assert not np.allclose(u_hat.numpy(), u.numpy())
    # The CCN reads the CPN's features (same joints, same angles); asked about a configuration the
    # CPN did not see last, it computes them itself and gives the same correction.
    assert nets.ccn._feature_source is nets.cpn
    extra5 = extra[5].numpy() if cpn_inputs else None
    nets.group_logits(q[6])
    alone = nets.ccn(u[5].numpy(), extra5)
    nets.ccn._feature_source, nets.ccn._last_key = nets.ccn, None
    assert np.array_equal(alone, nets.ccn(u[5].numpy(), extra5))
    # The last-input memo: asking again gives the same answer, which is read only: a caller cannot
    # change what the next caller gets.
    first = nets.group_logits(q[3])
    with pytest.raises(ValueError, match="read-only"):
        first[:] = 123.0
    assert nets.group_logits(q[3]) is first and np.allclose(nets.group_logits(q[3]), z[3].numpy(), atol=1e-4)
    assert np.allclose(nets.group_logits(q[4]), z[4].numpy(), atol=1e-4)


def test_numpy_silu_saturates_like_torchs_without_overflow_warnings():
    """The numpy runtime's SiLU is exp-based (signs folded into the weights): hidden units driven
    to +-hundreds (a far-out input, large weights) must give torch's answer and raise no overflow."""
    import torch

    from collect.train.collision_train import weights_payload
    from collect.train.grouped_mlp import build_ccn, build_cpn

    links = hand_links(HAND)
    groups, _ = pair_groups(HAND, links)
    torch.manual_seed(3)
    cpn = build_cpn(groups, 16, 3, HAND.lower, HAND.upper)
    with torch.no_grad():
        for W in cpn.weights:
            W.mul_(200.0)  # pre-activations far beyond exp's float32 range (|a| > 88)
    ccn = build_ccn(groups, 8, 2, HAND.lower, HAND.upper)
    meta = _runtime_meta(links, groups, ccn_cpn_inputs=None)
    nets = CollisionNets(weights_payload(cpn, ccn, meta))
    norm = Normaliser(HAND.lower, HAND.upper)
    q = np.random.default_rng(2).uniform(HAND.lower, HAND.upper, (10, 16))
    u = torch.tensor(norm.to_unit(q.astype(np.float32)))
    with torch.no_grad():
        z = cpn(u).numpy()
        f = (cpn.features(u) - cpn.feature_mean) / cpn.feature_std
        a = torch.einsum("bgi,gio->bgo", f, cpn.weights[0]) + cpn.biases[0]
    assert a.abs().max() > 200  # the first layer alone already saturates
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for i in range(len(q)):
            out = nets.group_logits(q[i])
            assert np.all(np.isfinite(out))
            assert np.allclose(out, z[i], rtol=1e-4, atol=1e-2 * max(1.0, np.abs(z[i]).max() * 1e-3))


def test_an_ensemble_cpn_averages_its_members_in_torch_and_numpy():
    """Two MLPs for each two-finger group (``ensemble_members``): the CPN's logits for such a group
    are its members' mean, the numpy runtime gives the same, the file round-trips, and a file
    written before ensembles (no ``member_of``) still loads as one MLP per group."""
    import torch

    from collect.train.collision_train import weights_payload
    from collect.train.grouped_mlp import build_ccn, build_cpn, cpn_from_payload, ensemble_members

    links = hand_links(HAND)
    groups, _ = pair_groups(HAND, links)
    member_of = ensemble_members(groups, 2)
    assert member_of == list(range(10)) + [4, 5, 6, 7, 8, 9]  # the two-finger groups get a second member
    assert ensemble_members(groups, 1) == list(range(10))
    with pytest.raises(ValueError, match="members"):
        ensemble_members(groups, 0)
    torch.manual_seed(3)
    cpn = build_cpn(groups, 16, 2, HAND.lower, HAND.upper, member_of=member_of)
    norm = Normaliser(HAND.lower, HAND.upper)
    q = np.random.default_rng(5).uniform(HAND.lower, HAND.upper, (12, 16))
    u = torch.tensor(norm.to_unit(q.astype(np.float32)))
    cpn.fit_feature_scale(u)
    with torch.no_grad():
        z = cpn(u)
        alone = [cpn.group(k)(u)[:, 0] for k in range(len(member_of))]
    assert z.shape == (12, 10, 8)
    for g in range(10):
        members = [k for k, m in enumerate(member_of) if m == g]
        assert torch.allclose(z[:, g], sum(alone[k] for k in members) / len(members), atol=1e-6)
        if len(members) == 2:  # initialised apart: an average of two different nets
            assert not torch.allclose(alone[members[0]], alone[members[1]])
    ccn = build_ccn(groups, 16, 2, HAND.lower, HAND.upper)
    meta = _runtime_meta(links, groups, hidden=16, layers=2)
    payload = weights_payload(cpn, ccn, meta)
    nets = CollisionNets(payload)
    for i in range(len(q)):
        assert np.allclose(nets.group_logits(q[i]), z[i].numpy(), atol=1e-4)
    with torch.no_grad():
        assert torch.allclose(cpn_from_payload(payload)(u), z, atol=1e-6)
    single = build_cpn(groups, 16, 2, HAND.lower, HAND.upper)
    old = weights_payload(single, ccn, meta)
    del old["cpn"]["member_of"], old["ccn"]["member_of"]  # as written before ensembles
    with torch.no_grad():
        assert torch.allclose(cpn_from_payload(old)(u), single(u))
    assert np.allclose(CollisionNets(old).group_logits(q[0]), single(u[:1])[0].detach().numpy(), atol=1e-4)
    from collect.train.grouped_mlp import GroupedMLP

    gather, n_out = [g.joints for g in groups], [len(g.links) for g in groups]
    with pytest.raises(ValueError, match="member_of"):  # not one entry per MLP
        GroupedMLP(gather, n_out, 16, 2, HAND.lower, HAND.upper, -30.0, member_of=[0, 1, 2])
    with pytest.raises(ValueError, match="member_of"):  # group 1 has no MLP
        GroupedMLP(gather[:3], n_out[:3], 16, 2, HAND.lower, HAND.upper, -30.0, member_of=[0, 2, 2])
    with pytest.raises(ValueError, match="other joints"):  # a "member" of group 5 that reads group 0's joints
        GroupedMLP(
            gather + [gather[0]],
            n_out + [n_out[0]],
            16,
            2,
            HAND.lower,
            HAND.upper,
            -30.0,
            member_of=list(range(10)) + [5],
        )


def test_ensemble_members_are_trained_apart_and_the_file_runs(tmp_path):
    from collect.train.collision_train import train_cpn

    train = generate(300, 600, 200, seed=51, workers=2, with_distance=True)
    cfg = TrainConfig(hidden=16, layers=2, cpn_epochs=2, cpn_pair_epochs=3, batch=256, cpn_members=2, workers=1)
    norm, groups = Normaliser(HAND.lower, HAND.upper), pair_groups(HAND, train.links)[0]
    net, (first, last) = train_cpn(train, cfg, norm, groups, show=False, log=lambda *a: None)
    assert net.member_of.tolist() == list(range(10)) + [4, 5, 6, 7, 8, 9] and last < first
    for k, g in enumerate(net.member_of.tolist()[10:], 10):  # a member is not a copy of its group's first MLP
        assert not np.allclose(net.weights[1][k].detach().numpy(), net.weights[1][g].detach().numpy())
    val = {"boundary": generate(0, 200, 0, seed=52, workers=1), "uniform": generate(200, 0, 0, seed=53, workers=1)}
    cfg.ccn_epochs, cfg.grid, cfg.ccn_hidden = 1, ((1.0, 0.01),), 16
    manifest = train_all(train, val, HAND, cfg, tmp_path / "w.pt", show=False, log=lambda *a: None)
    assert manifest["cpn"]["cpn_members"] == 2 and manifest["train_config"]["cpn_members"] == 2
    nets = CollisionNets.load(tmp_path / "w.pt")
    assert nets.cpn.gather.shape[0] == 16 and nets.group_logits(HAND.lower).shape == (10, 8)
    assert np.all(np.isfinite(nets.correct(HAND.upper)))
    # A trained one-member CPN extended (train --cpn-from F --cpn-members 2): its MLPs are kept bit
    # for bit as the first members, and only the new ones are trained.
    single, _ = train_cpn(
        train,
        TrainConfig(hidden=16, layers=2, cpn_epochs=2, cpn_pair_epochs=3, batch=256, workers=1),
        norm,
        groups,
        show=False,
        log=lambda *a: None,
    )
    manifest = train_all(
        train,
        val,
        HAND,
        cfg,
        tmp_path / "x.pt",
        show=False,
        log=lambda *a: None,
        cpn=single,
        cpn_record={"hidden": 16, "layers": 2, "from": "single"},
    )
    assert manifest["cpn"]["from"] == "single" and manifest["cpn"]["cpn_members"] == 2
    first, last = manifest["cpn"]["members_added"]["loss_first_last"]
    assert last < first
    import torch

    from collect.train.grouped_mlp import cpn_from_payload

    extended = cpn_from_payload(torch.load(tmp_path / "x.pt", weights_only=True))
    for k in range(10):
        for mine, theirs in zip(list(extended.group(k).parameters()), list(single.group(k).parameters())):
            assert torch.equal(mine, theirs)
    assert not torch.equal(extended.weights[1][10], extended.weights[1][4])
    # The twin's new member (middle-ring, MLP 15) is index-middle's (MLP 11), fitted on both.
    assert manifest["cpn"]["members_added"]["twins"] == {"9": 5}
    for mine, theirs in zip(list(extended.group(15).parameters()), list(extended.group(11).parameters())):
        assert torch.equal(mine, theirs)
    with pytest.raises(ValueError, match="nothing to add"):  # already two members
        train_cpn(train, cfg, norm, groups, show=False, log=lambda *a: None, keep=extended)


def test_a_ccn_reading_cpn_logits_refuses_to_run_without_them():
    import torch

    from collect.train.collision_train import weights_payload
    from collect.train.grouped_mlp import build_ccn, build_cpn

    links = hand_links(HAND)
    groups, _ = pair_groups(HAND, links)
    cpn = build_cpn(groups, 16, 2, HAND.lower, HAND.upper)
    ccn = build_ccn(groups, 16, 2, HAND.lower, HAND.upper, cpn_inputs=True)
    u = torch.zeros(2, 16)
    with pytest.raises(ValueError, match="extra inputs"):
        ccn(u)
    meta = _runtime_meta(links, groups)
    with pytest.raises(ValueError, match="ccn_cpn_inputs"):  # a file whose meta does not say so
        CollisionNets(weights_payload(cpn, ccn, {**meta, "ccn_cpn_inputs": None}))
    with pytest.raises(ValueError, match="ccn_cpn_inputs"):  # nor the other way round
        CollisionNets(
            weights_payload(cpn, build_ccn(groups, 16, 2, HAND.lower, HAND.upper), {**meta, "ccn_cpn_inputs": 10.0})
        )
    nets = CollisionNets(weights_payload(cpn, ccn, {**meta, "ccn_cpn_inputs": 10.0}))
    with pytest.raises(ValueError, match="extra inputs"):
        nets.ccn(np.zeros(16, np.float32))


def test_one_group_of_a_grouped_mlp_trains_alone_and_goes_back_in_its_place():
    import torch

    from collect.train.grouped_mlp import build_cpn

    groups, _ = pair_groups(HAND, hand_links(HAND))
    assert [g.branches for g in groups] == [1] * 4 + [2] * 6  # two fingers: the longer-trained groups
    torch.manual_seed(0)
    net = build_cpn(groups, 16, 2, HAND.lower, HAND.upper)
    norm = Normaliser(HAND.lower, HAND.upper)
    u = torch.tensor(
        norm.to_unit(np.random.default_rng(2).uniform(HAND.lower, HAND.upper, (32, 16)).astype(np.float32))
    )
    net.fit_feature_scale(u)  # per-group feature scales travel with the group
    with torch.no_grad():
        before = net(u)
        g = 6
        sub = net.group(g)
        assert torch.allclose(sub(u)[:, 0], before[:, g], atol=1e-6)  # the same MLP, padding included
        for p in sub.parameters():
            p.add_(0.1)
        sub.feature_std.mul_(2.0)
        net.set_group(g, sub)
        after = net(u)
    others = [k for k in range(len(groups)) if k != g]
    assert torch.equal(after[:, others], before[:, others])  # nothing else moved
    assert torch.allclose(after[:, g], sub(u)[:, 0]) and not torch.allclose(after[:, g], before[:, g])


def test_mlps_of_several_widths_agree_in_torch_numpy_and_files_and_train_apart():
    """Per-MLP widths: each MLP computes at its own width (its group alone gives the same), the numpy
    runtime and a file round trip give the same logits, the file packs each MLP at its width (no
    padding to the widest), a training step leaves the padding zero, and a packed layer that does
    not fit its widths is refused in one line."""
    import torch

    from collect.teleop.collision.nets import NumpyGroupedMLP
    from collect.train.collision_train import weights_payload
    from collect.train.grouped_mlp import build_ccn, build_cpn, cpn_from_payload

    links = hand_links(HAND)
    groups, _ = pair_groups(HAND, links)
    widths = [16, 16, 16, 16, 48, 16, 24, 16, 16, 16]
    torch.manual_seed(4)
    cpn = build_cpn(groups, widths, 2, HAND.lower, HAND.upper)
    assert cpn.widths == widths and cpn.hidden == 48 and cpn.weights[1].shape == (10, 48, 48)
    norm = Normaliser(HAND.lower, HAND.upper)
    q = np.random.default_rng(6).uniform(HAND.lower, HAND.upper, (24, 16))
    u = torch.tensor(norm.to_unit(q.astype(np.float32)))
    cpn.fit_feature_scale(u)
    with torch.no_grad():
        z = cpn(u)
        for k in (0, 4, 6):
            sub = cpn.group(k)
            assert sub.widths == [widths[k]] and sub.weights[1].shape == (1, widths[k], widths[k])
            assert torch.allclose(sub(u)[:, 0], z[:, k], atol=1e-6)
    state = cpn.file_state()
    assert state["weights.1"].numel() == sum(h * h for h in widths)  # packed: 48 * 48 for one MLP, not ten
    payload = weights_payload(
        cpn, build_ccn(groups, 16, 2, HAND.lower, HAND.upper), _runtime_meta(links, groups, hidden=16, layers=2)
    )
    nets = CollisionNets(payload)
    assert [len(c[1][0]) for c in nets.cpn._classes] == [8, 1, 1]  # one batch per width: 16, 24, 48
    for i in range(len(q)):
        assert np.allclose(nets.group_logits(q[i]), z[i].numpy(), atol=1e-4)
    back = cpn_from_payload(payload)
    assert back.widths == widths
    assert all(torch.equal(a, b) for a, b in zip(back.state_dict().values(), cpn.state_dict().values()))
    # One optimiser step on the whole net: the padded weights get no gradient and stay zero.
    opt = torch.optim.AdamW(cpn.parameters(), lr=1e-2, weight_decay=1e-5)
    cpn(u).pow(2).mean().backward()
    opt.step()
    with torch.no_grad():
        W, b = cpn.weights[1], cpn.biases[0]
        assert W[0, 16:].abs().max() == 0 and W[0, :, 16:].abs().max() == 0 and b[6, 24:].abs().max() == 0
        assert not torch.allclose(cpn(u), z)  # and the real ones moved
    bad = {k: v.numpy() for k, v in state.items()}
    bad["weights.1"] = bad["weights.1"][:-1]
    with pytest.raises(ValueError, match="layer 1"):
        NumpyGroupedMLP(bad, -30.0)
    with pytest.raises(ValueError, match="width"):
        build_cpn(groups, widths[:3], 2, HAND.lower, HAND.upper)
    with pytest.raises(ValueError, match="wide"):  # an MLP goes back only into a slot of its width
        cpn.set_group(0, cpn.group(4))


def test_a_widened_mlp_computes_what_the_narrow_one_did_and_then_learns_apart():
    """``widen`` (Net2WiderNet): 16 -> 40 wide, the same function; the copies of a unit are split
    unequally, so training moves them apart; narrowing is refused."""
    import torch

    from collect.train.grouped_mlp import build_cpn, widen

    groups, _ = pair_groups(HAND, hand_links(HAND))
    torch.manual_seed(5)
    net = build_cpn(groups, 16, 3, HAND.lower, HAND.upper)
    norm = Normaliser(HAND.lower, HAND.upper)
    u = torch.tensor(
        norm.to_unit(np.random.default_rng(8).uniform(HAND.lower, HAND.upper, (64, 16)).astype(np.float32))
    )
    net.fit_feature_scale(u)
    sub = net.group(4)
    wide = widen(sub, 40)
    assert wide.widths == [40] and wide.weights[2].shape == (1, 40, 40)
    with torch.no_grad():
        assert torch.allclose(wide(u), sub(u), atol=1e-5)
    opt = torch.optim.Adam(wide.parameters(), lr=1e-2)
    for _ in range(5):
        opt.zero_grad()
        (wide(u)[..., :8] - 1.0).pow(2).mean().backward()
        opt.step()
    W = wide.weights[0][0].detach()
    assert not torch.allclose(W[:, 0], W[:, 16])  # unit 16 began as a copy of unit 0
    with pytest.raises(ValueError, match="narrowed"):
        widen(wide, 20)


def test_cpn_group_hidden_trains_a_wider_group_fresh_or_warm_and_keeps_the_rest():
    """cpn_group_hidden: the named group (and its twin) trains at its own width; retraining it wider
    warm starts from the kept MLP widened (its first loss is the kept fit's, not chance's); a kept
    group cannot change width without being retrained."""
    import torch

    from collect.train.collision_train import train_cpn

    train = generate(200, 400, 100, seed=78, workers=2, with_distance=True, n_group_boundary=600)
    norm, groups = Normaliser(HAND.lower, HAND.upper), pair_groups(HAND, train.links)[0]
    cfg = TrainConfig(
        hidden=16, layers=2, cpn_epochs=2, cpn_pair_epochs=4, batch=256, workers=1, cpn_group_hidden=((5, 24),)
    )
    base, _ = train_cpn(train, cfg, norm, groups, show=False, log=lambda *a: None, twins={9: 5})
    assert base.widths == [16] * 5 + [24] + [16] * 3 + [24]  # 6 and its twin 10: one MLP
    for a, b in zip(base.group(5).parameters(), base.group(9).parameters()):
        assert torch.equal(a, b)
    more = generate(0, 300, 0, seed=79, workers=2, with_distance=True, n_group_boundary=300, boundary_groups=(4,))
    step = TrainConfig(
        hidden=16,
        layers=2,
        cpn_epochs=2,
        cpn_pair_epochs=1,
        batch=256,
        workers=1,
        cpn_lr=1e-5,
        cpn_group_hidden=((4, 40),),
    )
    fresh, (fresh_first, _) = train_cpn(
        more, step, norm, groups, show=False, log=lambda *a: None, keep=base, retrain=(4,)
    )
    step.cpn_warm = True
    warm, (warm_first, _) = train_cpn(
        more, step, norm, groups, show=False, log=lambda *a: None, keep=base, retrain=(4,)
    )
    assert fresh.widths[4] == warm.widths[4] == 40 and warm.widths[5] == 24  # the kept width of 6 stays
    assert warm_first < fresh_first
    x = torch.tensor(norm.to_unit(more.q[:200].astype(np.float32)))
    with torch.no_grad():
        assert torch.allclose(warm(x)[:, 4], base(x)[:, 4], atol=0.05)  # one epoch at 1e-5: still the kept fit
        assert torch.equal(warm(x)[:, [0, 1, 2, 3, 5, 6, 7, 8, 9]], base(x)[:, [0, 1, 2, 3, 5, 6, 7, 8, 9]])
    from collect.train.collision_train import config_value

    assert config_value(step, "cpn_group_hidden") == {"5": 40}  # manifests name groups 1-based, as the CLI
    step.cpn_group_hidden = ((4, 40), (6, 32))
    with pytest.raises(ValueError, match="kept as it is"):
        train_cpn(more, step, norm, groups, show=False, log=lambda *a: None, keep=base, retrain=(4,))
    step.cpn_group_hidden = ((10, 32),)
    with pytest.raises(ValueError, match="1..10"):
        train_cpn(more, step, norm, groups, show=False, log=lambda *a: None, keep=base, retrain=(4,))


def test_feature_scale_standardises_each_groups_features_and_leaves_constants_alone():
    import torch

    from collect.train.grouped_mlp import build_cpn

    groups, _ = pair_groups(HAND, hand_links(HAND))
    net = build_cpn(groups, 16, 2, HAND.lower, HAND.upper)
    norm = Normaliser(HAND.lower, HAND.upper)
    u = torch.tensor(
        norm.to_unit(np.random.default_rng(4).uniform(HAND.lower, HAND.upper, (2000, 16)).astype(np.float32))
    )
    raw = net.features(u)
    net.fit_feature_scale(u)
    x = (raw - net.feature_mean) / net.feature_std
    varying = raw.std(dim=0) > 1e-3
    assert varying.sum() > 0 and (~varying).sum() > 0  # the one-finger groups' padding columns are constant
    assert torch.allclose(x.mean(dim=0), torch.zeros_like(x[0]), atol=1e-4)
    assert torch.allclose(x.std(dim=0)[varying], torch.ones(int(varying.sum())), atol=1e-3)
    assert torch.all(net.feature_std[~varying] == 1.0)  # a constant is shifted to 0, not blown up
    # Summed a chunk at a time (the trainer's memory), the same scale as from every feature at once,
    # whatever the chunk (one that does not divide the samples included).
    mean, std = net.feature_mean.clone(), net.feature_std.clone()
    for chunk in (7, 2000, 1 << 16):
        net.fit_feature_scale(u, chunk=chunk)
        assert torch.allclose(net.feature_mean, mean, atol=1e-6) and torch.allclose(net.feature_std, std, rtol=1e-5)
    assert torch.allclose(mean, raw.mean(dim=0), atol=1e-6)
    with pytest.raises(ValueError, match="at least 2"):
        net.fit_feature_scale(u[:1])


def test_the_distance_term_makes_the_cpn_logit_track_the_exact_signed_distance():
    """With ``distance_weight`` the CPN's group logits near the boundary follow -d / scale (what
    the term fits), on held-out hands, clearly better than the BCE-only CPN's do."""
    import torch

    from collect.train.collision_train import train_cpn

    train = generate(0, 1000, 0, seed=11, workers=2, with_distance=True, n_group_boundary=2000)
    held = generate(0, 500, 0, seed=12, workers=2, with_distance=True, n_group_boundary=1000)
    norm, groups = Normaliser(HAND.lower, HAND.upper), pair_groups(HAND, train.links)[0]
    d_mm = held.group_distance * 1e3
    near = np.abs(d_mm) < 5.0
    err = {}
    for w in (0.0, 1.0):
        cfg = TrainConfig(hidden=32, layers=2, cpn_epochs=15, cpn_pair_epochs=15, batch=256, distance_weight=w)
        net, _ = train_cpn(train, cfg, norm, groups, show=False, log=lambda *a: None)
        with torch.no_grad():
            z = net(torch.tensor(norm.to_unit(held.q.astype(np.float32)))).amax(dim=2).numpy()
        err[w] = float(np.abs(z + d_mm / cfg.distance_scale_mm)[near].mean())
    assert near.sum() > 1000
    assert err[1.0] < 0.85 * err[0.0], err


def test_the_hinge_penalty_stops_at_the_margin_and_softplus_does_not():
    import torch

    from collect.train.collision_train import ccn_penalty

    z = torch.tensor([-10.0, -2.0, -1.6, -1.0, 0.0, 3.0])
    hinge = ccn_penalty(z, TrainConfig(ccn_penalty="hinge", ccn_margin_logit=1.6))
    # Zero (and no gradient) once the CPN puts q_hat 1.6 logits (0.8 mm with the distance term)
    # inside free space; linear in the logit inside the margin.
    assert torch.equal(hinge[:3], torch.zeros(3)) and torch.allclose(hinge[3:], torch.tensor([0.6, 1.6, 4.6]))
    soft = ccn_penalty(z, TrainConfig(ccn_penalty="softplus", ccn_margin_logit=1.6))
    assert torch.all(soft > 0) and torch.all(soft[1:] > soft[:-1])
    with pytest.raises(ValueError, match="hinge"):
        ccn_penalty(z, TrainConfig(ccn_penalty="square"))


def test_training_refuses_data_without_group_labels():
    from collect.train.collision_train import train_cpn

    ds = generate(50, 0, 0, seed=2, workers=1)
    old = Dataset(ds.q, ds.labels, ds.kind, ds.distance, ds.links, ds.seed)  # as an older generator wrote it
    with pytest.raises(ValueError, match="generate"):
        train_cpn(
            old,
            TrainConfig(cpn_epochs=1),
            Normaliser(HAND.lower, HAND.upper),
            pair_groups(HAND, ds.links)[0],
            show=False,
        )
    # Distances exact only to 10 mm cannot feed a distance term that reads them to 20 mm.
    near = generate(0, 50, 0, seed=3, workers=1, with_distance=True)
    with pytest.raises(ValueError, match="exact only to 10 mm"):
        train_cpn(
            near,
            TrainConfig(cpn_epochs=1, distance_clip_mm=20.0),
            Normaliser(HAND.lower, HAND.upper),
            pair_groups(HAND, near.links)[0],
            show=False,
        )


def test_tiny_training_learns_something_measurable(tmp_path):
    train = generate(3000, 5000, 2000, seed=1, workers=2, with_distance=True)  # the default recipe's distance term
    val = {"boundary": generate(0, 1000, 0, seed=2, workers=2), "uniform": generate(1000, 0, 0, seed=3, workers=2)}
    cfg = TrainConfig(
        hidden=64,
        layers=3,
        cpn_epochs=40,
        cpn_pair_epochs=50,
        ccn_epochs=3,
        batch=512,
        grid=((1.0, 0.01),),
        ccn_hidden=32,
        chain_angles=True,
    )
    out = tmp_path / "w.pt"
    manifest = train_all(train, val, HAND, cfg, out, show=False, log=lambda *a: None)
    first, last = manifest["cpn"]["loss_first_last"]
    assert last < 0.8 * first
    for name in ("cpn_boundary", "cpn_uniform"):
        m = manifest["metrics"][name]
        # Always answering the majority class scores a balanced accuracy of exactly 0.5.
        assert m["balanced_accuracy"] > 0.62, (name, m)
    m = manifest["metrics"]["cpn_boundary"]
    assert m["accuracy"] > max(m["positive_frac"], 1 - m["positive_frac"])
    nets = CollisionNets.load(out)
    assert nets.links == hand_links(HAND) and out.with_suffix(".json").exists()
    # What the trainer writes is what a rig pointing at it accepts for this hand (its manifest's hash).
    CollisionCorrector.load(out, HAND.in_collision, hand=HAND)
    # The CCN has its own width, and both nets read the chain angles, in the file as trained.
    assert nets.cpn.W[1].shape[1:] == (64, 64) and nets.ccn.W[1].shape[1:] == (32, 32)
    assert nets.cpn.chain_T is not None and nets.ccn.chain_T is not None
    # The default CCN reads its groups' CPN logits beside q, and says so in the file and manifest.
    assert nets.ccn.n_extra == nets.cpn.invalid.shape[1] and nets.cpn_input_clip == cfg.ccn_cpn_inputs
    assert manifest["train_config"]["ccn_penalty"] == "hinge" and manifest["train_config"]["ccn_cpn_inputs"] == 10.0
    import torch

    from collect.train.grouped_mlp import cpn_from_payload

    assert torch.equal(cpn_from_payload(torch.load(out, weights_only=True)).chain[3, 2], torch.tensor(1.0))


def test_training_on_two_processes_gives_the_same_weights_as_on_one(tmp_path):
    """The CPN's groups and the CCN's grid points are trained side by side (``workers``); each job
    seeds itself, so the file does not depend on the number of processes."""
    import torch

    train = generate(600, 1200, 400, seed=21, workers=2, with_distance=True)
    val = {"boundary": generate(0, 200, 0, seed=22, workers=1), "uniform": generate(200, 0, 0, seed=23, workers=1)}
    weights = {}
    for workers in (1, 2):
        cfg = TrainConfig(
            hidden=16,
            layers=2,
            cpn_epochs=2,
            cpn_pair_epochs=3,
            ccn_epochs=2,
            batch=256,
            grid=((1.0, 0.003), (1.0, 0.01)),
            ccn_hidden=16,
            workers=workers,
        )
        out = tmp_path / f"w{workers}.pt"
        manifest = train_all(train, val, HAND, cfg, out, show=False, log=lambda *a: None)
        weights[workers] = (torch.load(out, weights_only=True), manifest)
    (one, m1), (two, m2) = weights[1], weights[2]
    for net in ("cpn", "ccn"):
        assert one[net].keys() == two[net].keys()
        for k in one[net]:
            assert torch.equal(one[net][k], two[net][k]), (net, k)
    assert [g["beta"] for g in m1["ccn_grid"]] == [g["beta"] for g in m2["ccn_grid"]] == [0.003, 0.01]
    assert m1["ccn_grid"] == m2["ccn_grid"] and m1["metrics"] == m2["metrics"]
    # The CPN trained: its groups moved from their initial weights (not skipped by a worker).
    assert m1["cpn"]["loss_first_last"][1] < m1["cpn"]["loss_first_last"][0]


def test_workers_must_be_positive():
    from collect.train.collision_train import cpu_workers

    assert cpu_workers(None) >= 1 and cpu_workers(3) == 3
    with pytest.raises(ValueError, match="workers"):
        cpu_workers(0)


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped weights in this checkout")
def test_shipped_weights_load_and_meet_a_loose_floor():
    import json

    nets = CollisionNets.load(DEFAULT_WEIGHTS)  # weights_only=True inside
    manifest = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    from collect.train.collision_train import model_hash

    assert manifest["model_hash"] == model_hash(HAND)
    fresh = {
        "boundary": generate(0, 800, 0, seed=4242, workers=2),
        "uniform": generate(800, 0, 0, seed=4243, workers=2),
    }
    b = binary_metrics([nets.predicts_collision(q) for q in fresh["boundary"].q], fresh["boundary"].any)
    u = binary_metrics([nets.predicts_collision(q) for q in fresh["uniform"].q], fresh["uniform"].any)
    assert b["balanced_accuracy"] > 0.8 and u["accuracy"] > 0.85
    assert DEFAULT_WEIGHTS.stat().st_size < 5e6


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped weights in this checkout")
def test_the_runtime_reads_the_weights_copy_without_torch_and_ignores_a_stale_copy(tmp_path):
    import shutil
    import subprocess
    import sys

    import torch

    from collect.teleop.collision.nets import _runtime_copy_of

    code = (
        "import sys; from collect.teleop.collision.nets import CollisionNets; "
        "from collect.teleop.collision.runtime import DEFAULT_WEIGHTS; CollisionNets.load(DEFAULT_WEIGHTS); "
        "print('torch' in sys.modules)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.stdout.strip() == "False", r.stdout + r.stderr
    fast = CollisionNets.load(DEFAULT_WEIGHTS)
    slow = CollisionNets(torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True))
    assert fast.meta == slow.meta
    rng = np.random.default_rng(3)
    for q in rng.uniform(fast.norm.lower, fast.norm.upper, (50, 16)):
        assert np.array_equal(fast.group_logits(q), slow.group_logits(q))
        assert np.array_equal(fast.correct(q), slow.correct(q))
    # A .pt saved again beside its old copy (other weights): the copy was made from another file.
    for suffix in (".pt", ".json", ".safetensors"):
        shutil.copy(DEFAULT_WEIGHTS.with_suffix(suffix), tmp_path / f"w{suffix}")
    assert _runtime_copy_of(tmp_path / "w.pt") == tmp_path / "w.safetensors"
    payload = torch.load(tmp_path / "w.pt", map_location="cpu", weights_only=True)
    payload["meta"]["groups"] = payload["meta"]["groups"][:-1]
    torch.save(payload, tmp_path / "w.pt")
    assert _runtime_copy_of(tmp_path / "w.pt") is None
    assert CollisionNets.load(tmp_path / "w.pt").meta["groups"] == payload["meta"]["groups"]


def test_runtime_never_returns_a_colliding_hand_on_adversarial_targets():
    corrector = None
    if DEFAULT_WEIGHTS.exists():
        corrector = CollisionCorrector.load(DEFAULT_WEIGHTS, HAND.in_collision)
    safety = CommandSafety(
        JointSafetyFilter(HAND.lower, HAND.upper, 8.48, 170.0, 0.01),
        [HoldIfUnsafe(HAND.in_collision, "self-collision", bisect_steps=5)],
    )
    safety.reset(np.zeros(16))
    rng = np.random.default_rng(0)
    held = np.repeat(rng.uniform(HAND.lower, HAND.upper, (15, 16)), 10, axis=0)
    targets = np.concatenate(
        [
            rng.uniform(HAND.lower, HAND.upper, (150, 16)),  # mostly colliding
            held,  # held
            np.clip(held + rng.normal(0, 0.02, held.shape), HAND.lower, HAND.upper),  # held, trembling
            np.tile([HAND.upper, HAND.lower], (20, 1)),
        ]
    )  # bang-bang between extremes
    for q_t in targets:
        carried = corrector.temporal if corrector is not None else 0
        q_in = corrector(q_t) if corrector is not None else q_t
        if corrector is not None and corrector.temporal > carried:
            assert not HAND.in_collision(q_in)  # a carried correction passed the exact check
        q = safety(q_in)
        assert q is not None and not HAND.in_collision(q)
    if corrector is not None:  # the held hands went on the last frame's correction (from_previous)
        assert corrector.temporal > 0


def test_exact_line_search_pulls_the_ccn_output_back_and_stays_free():
    if not DEFAULT_WEIGHTS.exists():
        pytest.skip("no shipped weights")
    plain = CollisionCorrector.load(DEFAULT_WEIGHTS)
    refined = CollisionCorrector.load(DEFAULT_WEIGHTS, HAND.in_collision, refine_steps=5)
    data = generate(0, 300, 0, seed=99, workers=1)
    closer = 0
    for q in data.q[data.any][:60]:
        a, b = plain(q), refined(q)
        if HAND.in_collision(a):
            # The CCN's own steps still collide: the corrector's step twice as far may free it, or
            # it returns them to the safety chain's exact check and fallback.
            assert np.allclose(a, b) or not HAND.in_collision(b)
            continue
        assert not HAND.in_collision(b)
        assert np.linalg.norm(b - q) <= np.linalg.norm(a - q) + 1e-12
        closer += np.linalg.norm(b - q) < 0.8 * np.linalg.norm(a - q)
    assert closer > 10 and refined.refined > 0


def test_exact_check_memo_answers_only_for_the_same_configuration():
    """The one-entry memo of the last free configuration must never change an answer."""
    hand = HandModel.project_right()
    rng = np.random.default_rng(3)
    qs = rng.uniform(hand.lower, hand.upper, (300, 16))
    free = next(q for q in qs if not hand.in_collision_all_pairs(q))
    for q in qs:
        for probe in (q, free, q, free + 1e-12, q.copy()):
            assert hand.in_collision(probe) == hand.in_collision_all_pairs(probe)
    assert hand.in_collision(free) is False and hand._last_free is not None
    # A colliding configuration right after the free one is checked for real.
    bad = next(q for q in qs if hand.in_collision_all_pairs(q))
    assert hand.in_collision(bad) is True
    # checks_computed counts the checks made, not the ones the memo answered.
    n = hand.checks_computed
    for probe in (bad, free, free.copy(), bad):
        hand.in_collision(probe)
    assert hand.checks_computed == n + 2  # bad twice (a collision is not remembered), free from the memo


def test_the_grown_hand_calls_free_only_what_is_clear_of_contact_and_tells_the_exact_one():
    """HandModel.with_clearance: every configuration it calls free is free by the exact check with
    every checked pair >= 2 x the margin apart; exact-free ones closer than that it calls colliding;
    its free answer is the exact model's memo; it checks the exact model's pairs; a geometry that is
    not a box has no grown model."""
    import coal

    hand = HandModel.project_right()
    grown = hand.with_clearance(1e-4)
    assert len(grown.geom_model.collisionPairs) == len(hand.geom_model.collisionPairs)
    assert np.allclose(hand.geom_model.geometryObjects[0].geometry.halfSide, BOXES_FIRST_HALF_SIDE)
    qs = generate(0, 400, 0, seed=31, workers=1).q
    grown_hit = np.array([grown.in_collision(q) for q in qs])
    distance = np.array([hand.min_distance(q) for q in qs])
    assert distance[~grown_hit].min() >= 2e-4 - 1e-9 and (~grown_hit).sum() > 50
    near = (distance > 0) & (distance < 2e-4)
    assert near.sum() > 5 and grown_hit[near].all()
    free = qs[np.argmax(~grown_hit)]
    n = hand.checks_computed
    assert grown.in_collision(free) is False and hand.in_collision(free) is False and hand.checks_computed == n
    other = HandModel.project_right()
    other.geom_model.geometryObjects[3].geometry = coal.Sphere(0.01)
    assert other.with_clearance(1e-4) is None


BOXES_FIRST_HALF_SIDE = [0.011, 0.013, 0.017]  # leap_boxes.BOXES[0]'s size / 2: the grown copy leaves it


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped weights in this checkout")
def test_under_the_rigs_acceleration_limit_a_held_contact_does_not_freeze_the_hand():
    """The calibration motion presses fingers into contact and slides along it. With the corrector's
    line search on the exact hand its targets lie on the contact surface, the acceleration-limited
    joint filter's steps between them dip into it, and the safety chain rejects frame after frame:
    the hand holds while the operator moves on. On the hand grown by CLEARANCE_M it follows, and
    nothing sent collides either way."""
    from collect.bench.retarget import glove_stream, hand_safety, tracking
    from collect.config import load_rig
    from collect.teleop.collision.runtime import correction_check
    from collect.teleop.hand import LeapAdapter

    rig = load_rig()
    hand = HandModel.project_right()
    adapter = LeapAdapter(rig.end_effector.glove_map, hand.lower, hand.upper)
    stream = glove_stream(n_random=0)[1000:1300]  # the calibration motion
    raw = np.array([adapter(v) for v in stream])
    dt = 1.0 / rig.control_rate_hz
    nets = CollisionCorrector.load(DEFAULT_WEIGHTS).nets
    results = {}
    for name, check in (("grown", correction_check(hand)), ("exact", hand.in_collision)):
        sent, targets, rejected = tracking(
            CollisionCorrector(nets, check), hand_safety(hand, hand.in_collision, dt), raw, adapter.open_q
        )
        assert not any(hand.in_collision(q) for q in sent)
        results[name] = (float(np.mean(np.linalg.norm(sent - targets, axis=1))), rejected)
    assert results["exact"][1] > 3 * results["grown"][1]
    assert results["grown"][0] < 0.5 * results["exact"][0]


def test_train_cli_refuses_old_data_and_a_bad_cpn_file_in_one_line(tmp_path):
    from conftest import run_cli

    ds = generate(50, 0, 0, seed=2, workers=1)
    old = tmp_path / "old.npz"
    Dataset(ds.q, ds.labels, ds.kind, ds.distance, ds.links, ds.seed).save(old)  # no group labels
    r = run_cli("train-collision", "train", "--data", old, "--out", tmp_path / "w.pt")
    assert r.returncode == 2 and "per-group labels" in r.stderr and "Traceback" not in r.stderr
    bogus = tmp_path / "bogus.pt"
    bogus.write_bytes(b"not a weights file")
    r = run_cli("train-collision", "train", "--data", old, "--out", tmp_path / "w.pt", "--cpn-from", bogus)
    assert r.returncode == 2 and "not a collision weights file" in r.stderr and "Traceback" not in r.stderr
    for bad, why in (
        (["--beta", "0.01", "--beta", "-1"], "must be > 0"),
        (["--ccn-lr", "0"], "must be > 0"),
        (["--threads", "0"], "must be >= 1"),
        (["--distance-weight", "-1"], "must be >= 0"),
        (["--ccn-cpn-inputs", "-1"], "must be >= 0"),
        (["--ccn-penalty", "square"], "softplus or hinge"),
        (["--ccn-margin", "-1"], "must be >= 0"),
        (["--cpn-members", "0"], "must be >= 1"),
    ):
        r = run_cli("train-collision", "train", "--data", old, "--out", tmp_path / "w.pt", *bad)
        assert r.returncode == 2 and why in r.stderr and "Traceback" not in r.stderr
    # Labels without distances: the default recipe's distance term says what to run instead.
    no_dist = tmp_path / "no_dist.npz"
    ds.save(no_dist)
    r = run_cli("train-collision", "train", "--data", no_dist, "--out", tmp_path / "w.pt")
    assert r.returncode == 2 and "generate --distance" in r.stderr and "--distance-weight 0" in r.stderr
    assert "Traceback" not in r.stderr
    # Several files: each is checked on its own, and the message names the one at fault.
    r = run_cli(
        "train-collision",
        "train",
        "--data",
        no_dist,
        "--data",
        tmp_path / "missing.npz",
        "--out",
        tmp_path / "w.pt",
        "--distance-weight",
        "0",
    )
    assert r.returncode == 2 and "missing.npz: no training data" in r.stderr and "Traceback" not in r.stderr
    r = run_cli(
        "train-collision",
        "train",
        "--data",
        no_dist,
        "--data",
        bogus,
        "--out",
        tmp_path / "w.pt",
        "--distance-weight",
        "0",
    )
    assert r.returncode == 2 and "bogus.pt: not a collision dataset" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("train-collision", "train", "--data", no_dist, "--out", tmp_path / "w.pt", "--workers", "0")
    assert r.returncode == 2 and "--workers must be >= 1" in r.stderr
    assert not (tmp_path / "w.pt").exists()


def test_training_leaves_the_processor_able_to_represent_subnormal_floats():
    """Training flushes denormals to zero for speed; the flag is process-wide, and left set it
    breaks any later float code that needs IEEE subnormals (it did: hypothesis refused to run)."""
    import torch

    from collect.train.collision_train import fit

    net = torch.nn.Linear(2, 1)
    x = torch.randn(64, 2)
    fit(net, 64, lambda idx: (net(x[idx]) ** 2).mean(), 1, 1e-3, 32, "t", False)
    tiny = np.array([np.finfo(np.float64).tiny], np.float64)
    assert (tiny / 2)[0] > 0.0  # a subnormal, not flushed to zero
    assert float(torch.tensor([1e-40], dtype=torch.float32)[0]) > 0.0


class _NetsStandIn:
    """What the corrector reads of ``CollisionNets`` beside ``correct``, for the stand-ins below,
    from their ``group_logits`` and ``correct`` (their q is not normalised: the gate's u is q)."""

    logit_threshold = 0.0

    def predicts_collision(self, q):
        return bool(self.group_logits(q).max() > self.logit_threshold)

    def gate(self, q):
        return np.asarray(q, float), (self.group_logits(q) if self.predicts_collision(q) else np.full((1, 1), -1.0))

    def first_step(self, u, z):
        return self.correct(u, max_steps=1)


class _FixedStep(_NetsStandIn):
    """Stands in for the nets: one CCN step always lands on ``q_c``."""

    def __init__(self, q_c):
        self.q_c = np.asarray(q_c, float)
        self.meta = {"lower": HAND.lower, "upper": HAND.upper}

    def group_logits(self, q):  # shallow: the corrector checks the step's midpoint first
        return np.zeros((1, 1))

    def correct(self, q, max_steps=None):
        return self.q_c.copy()


@pytest.mark.parametrize("boundary", [0.05, 0.3, 0.49, 0.51, 0.8, 0.97])
def test_line_search_finds_the_boundary_nearest_the_hand_with_few_exact_checks(boundary):
    """The corrector's bisection between the operator's hand (colliding) and the CCN's output
    (free): the result is free, within 1/2^steps of the segment from the true boundary, and costs
    ``refine_steps`` exact checks, one more (the CCN's output itself) only when every bisection point
    collided, i.e. the boundary is within the last 1/2^steps of the segment."""
    q_raw, q_c = np.zeros(16), np.full(16, 0.2)
    calls = []

    def colliding(q):  # a half-space: colliding below the boundary fraction of the segment
        calls.append(q)
        return float(q[0] / 0.2) < boundary

    steps = 4
    corrector = CollisionCorrector(_FixedStep(q_c), colliding, refine_steps=steps)
    out = corrector.correct(q_raw)
    t = out[0] / 0.2
    assert not colliding(out) and boundary <= t <= boundary + 1 / 2**steps + 1e-12
    assert len(calls) - 1 == (steps if boundary <= 1 - 1 / 2**steps else steps + 1)


class _DeepFixedStep(_FixedStep):
    def group_logits(self, q):  # the CPN calls the hand deep in collision
        return np.full((1, 1), 20.0)


@pytest.mark.parametrize("deep_logit", [None, 12.0])
def test_a_hand_the_cpn_calls_deep_skips_the_midpoint_check(deep_logit):
    """Past the CPN's deep_logit the corrector does not check the CCN step's midpoint (the free point
    is past it on deep hands): one exact check fewer, the bisection over the step's second half."""
    q_raw, q_c = np.zeros(16), np.full(16, 0.2)
    calls = []

    def colliding(q):
        calls.append(q)
        return float(q[0] / 0.2) < 0.8

    corrector = CollisionCorrector(_DeepFixedStep(q_c), colliding, refine_steps=3, deep_logit=deep_logit)
    out = corrector.correct(q_raw)
    t = out[0] / 0.2
    assert not colliding(out) and 0.8 <= t <= 0.875 + 1e-12
    assert len(calls) - 1 == (3 if deep_logit is None else 2)


class _Steps(_NetsStandIn):
    """Stands in for the nets: k CCN steps land on ``ends[k - 1]`` (the last for more steps)."""

    def __init__(self, ends):
        self.ends = [np.asarray(e, float) for e in ends]
        self.meta = {"lower": HAND.lower, "upper": HAND.upper}
        self.asked = []

    def group_logits(self, q):  # shallow: the corrector checks the step's midpoint first
        return np.zeros((1, 1))

    def correct(self, q, max_steps=None):
        self.asked.append(max_steps)
        k = len(self.ends) if max_steps is None else min(max_steps, len(self.ends))
        return self.ends[k - 1].copy()


def test_a_first_step_that_falls_short_is_followed_by_one_more_ccn_step_then_the_line_search():
    """The first step, its midpoint and its double all collide (the hand is free only beyond
    q[1] = 0.25, along a joint the first step does not move): the second step's output is free, and
    the corrector returns a free point on the segment to it, within 1/2^(steps - 2) of it from the
    boundary, without asking for a third step."""
    q_raw = np.zeros(16)
    first = np.zeros(16)
    first[0] = 0.2
    second = first.copy()
    second[1] = 0.4
    nets = _Steps([first, second, second + 1.0])
    calls = []

    def colliding(q):
        calls.append(q)
        return float(q[1]) < 0.25

    corrector = CollisionCorrector(nets, colliding, refine_steps=4)
    out = corrector.correct(q_raw)
    t = out[1] / 0.4
    assert not colliding(out) and 0.25 / 0.4 <= t <= 0.25 / 0.4 + 1 / 2**2 + 1e-12
    assert np.allclose(out, t * second)  # on the segment from the hand to the second step
    assert nets.asked == [1, 2] and corrector.slow == 1 and corrector.extended == 0
    # midpoint, 3 bisection checks, step, double; the second step; 2 bisection checks
    assert len(calls) - 1 == 1 + 3 + 1 + 1 + 1 + 2


def test_the_ccn_steps_again_on_a_hand_the_cpn_barely_calls_free():
    """A first step that lands just inside free space by the CPN (logit in (restep_logit, 0]) gets
    one more step, which lands deeper; stopping at the decision threshold keeps the first step."""
    import torch

    from collect.teleop.collision.nets import RESTEP_LOGIT

    payload = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    nets, at_threshold = CollisionNets(payload), CollisionNets(payload, restep_logit=0.0)
    ds = generate(0, 800, 0, seed=81, workers=1)
    shallow = []
    for q in ds.q[ds.any]:
        z1 = nets.group_logits(nets.correct(q, max_steps=1)).max()
        if RESTEP_LOGIT < z1 <= 0.0:
            shallow.append(q)
    assert shallow, "no first step landed within 0.5 logits of the threshold on 800 near-boundary hands"
    for q in shallow:
        one = nets.correct(q, max_steps=1)
        assert np.array_equal(at_threshold.correct(q), one)
        more = nets.correct(q)
        assert not np.array_equal(more, one)
        assert nets.group_logits(more).max() < nets.group_logits(one).max()
    with pytest.raises(ValueError, match="decision threshold"):
        CollisionNets(payload, restep_logit=0.5)


def test_line_search_leaves_a_colliding_ccn_output_to_the_safety_chain():
    q_c = np.full(16, 0.2)
    corrector = CollisionCorrector(_FixedStep(q_c), lambda q: True, refine_steps=4)
    assert np.array_equal(corrector.correct(np.zeros(16)), q_c)
    assert corrector.slow == 1  # it went on to the further CCN steps (the latency tail evaluate() counts)


def test_chain_angles_sum_the_parallel_joints_above_a_link():
    """A link's orientation depends on its chain angle only: moving one parallel flexion joint by
    +t and the next by -t leaves the distal link's orientation unchanged (and changes it when the
    axes are not parallel, so the sums are exactly the parallel runs)."""
    import pinocchio as pin

    from collect.teleop.collision.structure import chain_angles

    C = chain_angles(HAND)
    assert np.allclose(np.diag(C), 1.0)
    summed = {(int(i), int(j)) for i, j in zip(*np.nonzero(C)) if i != j}
    assert summed == {(3, 2), (7, 6), (11, 10), (15, 14)}  # DIP follows PIP; the thumb's last two
    rng = np.random.default_rng(0)
    model, data = HAND.model, HAND.model.createData()

    def rotation(q, joint_name):
        pin.forwardKinematics(model, data, HAND.to_pin(q))
        return data.oMi[model.getJointId(joint_name)].rotation.copy()

    for _ in range(20):
        q = rng.uniform(HAND.lower, HAND.upper) * 0.5
        for child, parent in ((3, 2), (15, 14), (2, 0)):
            q2 = q.copy()
            q2[parent] += 0.1
            q2[child] -= 0.1
            same = np.allclose(rotation(q, str(child)), rotation(q2, str(child)), atol=1e-9)
            assert same == ((child, parent) in summed)


def test_line_search_goes_further_along_a_step_that_fell_short():
    """The CCN's step still collides: twice as far along it is tried (one exact check), and the
    bisection between the hand and there keeps the free point nearest the hand."""
    q_raw, q_c = np.zeros(16), np.full(16, 0.2)
    corrector = CollisionCorrector(_FixedStep(q_c), lambda q: float(q[0]) < 0.3, refine_steps=4)
    out = corrector.correct(q_raw)
    assert 0.3 <= out[0] <= 0.3 + 0.4 / 8 + 1e-12 and corrector.extended == 1 and corrector.slow == 0
    assert np.allclose(out / out[0], 1.0)  # on the CCN's direction


def test_the_ccn_grid_ships_the_least_deviation_among_points_whose_first_step_is_free_often_enough():
    from collect.train.collision_train import TrainConfig, choose_grid_point

    cfg = TrainConfig(min_free_frac=0.99)

    def point(first, dev, free=1.0):
        return {"first_step_free_frac": first, "mean_deviation_rad": dev, "collision_free_frac": free}

    # The least deviation, but its first step is not free often enough (free after 3 steps or not).
    grid = [point(0.985, 0.10), point(0.995, 0.20), point(0.999, 0.30)]
    assert choose_grid_point(grid, cfg) == 1
    # None qualifies: the most often free after one step, whatever its deviation.
    grid = [point(0.95, 0.1), point(0.98, 0.3), point(0.97, 0.05)]
    assert choose_grid_point(grid, cfg) == 1
    with pytest.raises(ValueError):
        choose_grid_point([], cfg)


def test_train_cli_trains_the_ccn_grid_it_is_given(tmp_path):
    """`--cpn-from` the shipped weights, `--beta` twice, `--ccn-lr`: the manifest's grid holds
    exactly those betas, its config the rate, and the chosen point is one of them."""
    import json

    from conftest import run_cli

    data = tmp_path / "tiny.npz"
    generate(300, 600, 300, seed=5, workers=1).save(data)
    out = tmp_path / "w.pt"
    r = run_cli(
        "train-collision",
        "train",
        "--data",
        data,
        "--out",
        out,
        "--cpn-from",
        DEFAULT_WEIGHTS,
        "--ccn-epochs",
        "1",
        "--beta",
        "0.02",
        "--beta",
        "0.05",
        "--ccn-lr",
        "2e-3",
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    manifest = json.loads(out.with_suffix(".json").read_text())
    assert [p["beta"] for p in manifest["ccn_grid"]] == [0.02, 0.05]
    assert manifest["chosen"]["beta"] in (0.02, 0.05)
    assert manifest["train_config"]["ccn_lr"] == 2e-3
    assert manifest["cpn"]["from"] == str(DEFAULT_WEIGHTS)


def _fresh_all_pairs(q):
    """Labels and pair distances of one hand from a GeometryData that has answered nothing before:
    no query history at all (the reference for the generator's broad-phase labeller)."""
    import pinocchio as pin

    gdata = pin.GeometryData(HAND.geom_model)
    qp = HAND.to_pin(q)
    pin.computeCollisions(HAND.model, HAND.data, HAND.geom_model, gdata, qp, False)
    hit = np.array([r.isCollision() for r in gdata.collisionResults])
    pin.computeDistances(HAND.model, HAND.data, HAND.geom_model, gdata, qp)
    return hit, np.array([r.min_distance for r in gdata.distanceResults])


def test_broad_phase_labeller_matches_a_fresh_all_pairs_narrow_phase():
    from collect.train.collision_data import DISTANCE_RANGE_M, bisect_to_boundary

    links = hand_links(HAND)
    groups, slots = pair_groups(HAND, links)
    rng = np.random.default_rng(12)
    # Hands on both sides of the boundary, some deep in collision, as one long sequence of queries
    # (the labeller's history must not change its answers).
    qs = []
    while len(qs) < 150:
        q_col = rng.uniform(HAND.lower, HAND.upper)
        q_free = np.clip(q_col * rng.uniform(0.0, 0.3), HAND.lower, HAND.upper)
        if HAND.in_collision(q_col) and not HAND.in_collision(q_free):
            qs.append(
                np.clip(bisect_to_boundary(HAND, q_free, q_col) + rng.normal(0, 0.01, 16), HAND.lower, HAND.upper)
            )
    qs = np.concatenate([np.array(qs), rng.uniform(HAND.lower, HAND.upper, (50, 16))])
    labels, dist, link_dist, glabels, gdist = label_batch(HAND, qs, with_distance=True)
    link_of_pair = np.array(
        [
            [
                links.index(HAND.model.frames[HAND.geom_model.geometryObjects[i].parentFrame].name)
                for i in (cp.first, cp.second)
            ]
            for cp in HAND.geom_model.collisionPairs
        ]
    )
    far = 0
    for i, q in enumerate(qs):
        hit, d = _fresh_all_pairs(q)
        want = np.zeros(len(links), bool)
        want[link_of_pair[hit].ravel()] = True
        assert np.array_equal(labels[i], want), i
        want_g = np.zeros(glabels.shape[1:], bool)
        want_g[slots[hit, 0], slots[hit, 1]] = want_g[slots[hit, 0], slots[hit, 2]] = True
        assert np.array_equal(glabels[i], want_g), i
        # Distances: exact within the range, the range itself (a lower bound) beyond it.
        d = np.minimum(d, DISTANCE_RANGE_M)
        assert abs(dist[i] - d.min()) < 1e-9, i
        per_link = np.full(len(links), DISTANCE_RANGE_M)
        np.minimum.at(per_link, link_of_pair[:, 0], d)
        np.minimum.at(per_link, link_of_pair[:, 1], d)
        assert np.allclose(link_dist[i], per_link, atol=1e-9), i
        per_group = np.full(len(groups), DISTANCE_RANGE_M)
        np.minimum.at(per_group, slots[:, 0], d)
        assert np.allclose(gdist[i], per_group, atol=1e-9), i
        far += int(np.sum(per_group >= DISTANCE_RANGE_M))
    assert labels.any(axis=1).mean() > 0.3 and far > 0  # both classes, and groups beyond the range


def test_the_exact_check_answers_from_the_configuration_alone():
    """coal warm-starts a pair's GJK from that pair's last query unless told not to. Asked pair by
    pair (the generator's labeller asks only the pairs the broad phase names, so a pair's last
    query may be many hands back), that history made it call a pair 2.4 mm deep in contact free,
    on ~1 near-boundary hand in 300. The hand's geometry data is told not to
    (models.exact_geometry_data): after a long sequence every hand answers as on fresh data."""
    qs = generate(0, 1500, 0, seed=14, workers=1).q
    with warnings.catch_warnings():  # coal marks the flag deprecated
        warnings.simplefilter("ignore", DeprecationWarning)
        assert not any(r.enable_cached_gjk_guess for r in HAND.geom_data.collisionRequests)
    labels = label_batch(HAND, qs)[0].any(axis=1)
    runtime = np.array([HAND.in_collision(q) for q in qs])
    fresh = np.array([_fresh_all_pairs(q)[0].any() for q in qs])
    assert np.array_equal(labels, fresh), np.flatnonzero(labels != fresh)
    assert np.array_equal(runtime, fresh), np.flatnonzero(runtime != fresh)


def test_group_boundary_samples_can_be_drawn_near_chosen_groups(tmp_path):
    from conftest import run_cli

    chosen = generate(0, 0, 0, seed=9, workers=1, with_distance=True, n_group_boundary=200, boundary_groups=[4])
    every = generate(0, 0, 0, seed=9, workers=1, with_distance=True, n_group_boundary=200)
    near = [float(np.mean(np.abs(d.group_distance[:, 4]) < 0.005)) for d in (chosen, every)]
    assert near[0] > 0.3 and near[0] > 2 * near[1], near  # thumb-index's boundary, not every group's in turn
    with pytest.raises(ValueError, match="groups 0..9"):
        generate(0, 0, 0, seed=9, workers=1, n_group_boundary=10, boundary_groups=[10])
    out = tmp_path / "g.npz"
    for args, message in (
        (("--boundary-group", 11), "--boundary-group must be 1..10"),
        (("--boundary-group", 5, "--group-boundary", 0), "needs group-boundary samples"),
    ):
        r = run_cli("train-collision", "generate", "--out", out, "--uniform", 0, "--boundary", 0, "--glove", 0, *args)
        assert r.returncode != 0 and message in r.stdout + r.stderr, r.stdout + r.stderr
        assert not out.exists()
    r = run_cli(
        "train-collision",
        "generate",
        "--out",
        out,
        "--uniform",
        0,
        "--boundary",
        0,
        "--glove",
        0,
        "--group-boundary",
        40,
        "--boundary-group",
        5,
        "--seed",
        9,
        "--no-distance",
        "--jitter",
        0.02,
        "--jitter",
        0.05,
        "--jitter",
        0.1,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    made = Dataset.load(out)
    assert len(made.q) == 40 and np.array_equal(
        made.q,
        generate(
            0, 0, 0, seed=9, workers=1, n_group_boundary=40, boundary_groups=[4], boundary_sigma=(0.02, 0.05, 0.1)
        ).q,
    )


def test_each_cpn_group_trains_on_its_near_boundary_samples_and_a_weighted_share_of_the_rest():
    from collect.train.collision_train import cpn_rows

    ds = generate(300, 300, 300, seed=21, workers=1, with_distance=True, n_group_boundary=300)
    cfg = TrainConfig(cpn_far_keep=0.25, cpn_far_mm=10.0)
    rows, weight = cpn_rows(ds, 4, cfg, 4)
    far = np.abs(ds.group_distance[:, 4]) >= 0.010
    assert set(np.flatnonzero(~far)) <= set(rows)  # every sample near its boundary
    kept_far = far[rows]
    assert 0.15 < kept_far.sum() / far.sum() < 0.35  # about a quarter of the others
    assert np.all(weight[kept_far] == 4.0) and np.all(weight[~kept_far] == 1.0)
    # Another MLP (an ensemble member) draws its own share; the same MLP the same one again.
    assert not np.array_equal(cpn_rows(ds, 4, cfg, 14)[0], rows) and np.array_equal(cpn_rows(ds, 4, cfg, 4)[0], rows)
    # Every sample: when asked, and when the data has no distances to tell near from far.
    assert len(cpn_rows(ds, 4, TrainConfig(cpn_far_keep=1.0), 4)[0]) == len(ds.q)
    no_d = generate(50, 0, 0, seed=22, workers=1)
    r, w = cpn_rows(no_d, 4, cfg, 4)
    assert len(r) == 50 and w is None
    with pytest.raises(ValueError, match="exact only to 10 mm"):
        cpn_rows(ds, 4, TrainConfig(cpn_far_mm=20.0), 4)


def test_twin_groups_share_one_mlp_fitted_on_both_groups_samples(tmp_path):
    import torch

    from collect.train.collision_data import twin_groups
    from collect.train.collision_train import train_cpn

    assert twin_groups(HAND) == {9: 5}  # middle-ring is index-middle on other joints; the thumb pairs differ
    train = generate(200, 400, 100, seed=61, workers=2, with_distance=True, n_group_boundary=600)
    norm, groups = Normaliser(HAND.lower, HAND.upper), pair_groups(HAND, train.links)[0]
    cfg = TrainConfig(hidden=16, layers=2, cpn_epochs=2, cpn_pair_epochs=4, batch=256, workers=1)
    logged = []
    net, _ = train_cpn(train, cfg, norm, groups, show=False, log=logged.append, twins={9: 5})
    alone, _ = train_cpn(train, cfg, norm, groups, show=False, log=lambda *a: None)
    for mine, theirs in zip(list(net.group(9).parameters()), list(net.group(5).parameters())):
        assert torch.equal(mine, theirs)
    assert not torch.equal(alone.weights[0][9], alone.weights[0][5])
    assert not torch.equal(net.weights[0][5], alone.weights[0][5])  # it saw the twin's samples too
    assert any("CPN group 10/10" in line and "twin" in line for line in logged)
    # The shared MLP reads each group's own joints: group 9's logits at q are group 5's with
    # middle-ring's joints in index-middle's places.
    u = torch.tensor(norm.to_unit(train.q[:50].astype(np.float32)))
    moved = u.clone()
    moved[:, list(groups[5].joints)] = u[:, list(groups[9].joints)]
    with torch.no_grad():
        assert torch.allclose(net(u)[:, 9], net(moved)[:, 5])
    val = {"boundary": generate(0, 200, 0, seed=62, workers=1), "uniform": generate(200, 0, 0, seed=63, workers=1)}
    cfg.ccn_epochs, cfg.grid, cfg.ccn_hidden = 1, ((1.0, 0.01),), 16
    manifest = train_all(train, val, HAND, cfg, tmp_path / "w.pt", show=False, log=lambda *a: None)
    assert manifest["cpn"]["twins"] == {"9": 5} and manifest["train_config"]["cpn_twins"] is True
    nets = CollisionNets.load(tmp_path / "w.pt")
    q = train.q[7].copy()
    q_moved = q.copy()
    q_moved[list(groups[5].joints)] = q[list(groups[9].joints)]
    assert np.allclose(nets.group_logits(q)[9], nets.group_logits(q_moved)[5], atol=1e-5)


def test_retraining_some_cpn_groups_keeps_the_others_bit_for_bit(tmp_path):
    """train --cpn-from F --cpn-group N: the named groups (and a named group's twin) are trained
    again on the data; every other MLP is F's, bit for bit, and the manifest says which."""
    import torch

    from collect.train.collision_train import train_cpn

    train = generate(200, 400, 100, seed=71, workers=2, with_distance=True, n_group_boundary=600)
    norm, groups = Normaliser(HAND.lower, HAND.upper), pair_groups(HAND, train.links)[0]
    cfg = TrainConfig(hidden=16, layers=2, cpn_epochs=2, cpn_pair_epochs=3, batch=256, workers=1)
    base, _ = train_cpn(train, cfg, norm, groups, show=False, log=lambda *a: None, twins={9: 5})
    more = generate(0, 300, 0, seed=72, workers=2, with_distance=True, n_group_boundary=300, boundary_groups=(4, 9))
    logged = []
    net, (first, last) = train_cpn(
        more, cfg, norm, groups, show=False, log=logged.append, keep=base, twins={9: 5}, retrain=(4, 9)
    )  # 9 is 5's twin: 5 is retrained with it
    assert last < first
    for k in range(10):
        same = all(torch.equal(a, b) for a, b in zip(net.group(k).parameters(), base.group(k).parameters()))
        assert same == (k not in (4, 5, 9)), k
    for a, b in zip(net.group(9).parameters(), net.group(5).parameters()):  # still one MLP
        assert torch.equal(a, b)
    assert sum("loss" in line for line in logged) == 2  # groups 5 and 6 trained, group 10 copied
    with pytest.raises(ValueError, match="1..10"):
        train_cpn(more, cfg, norm, groups, show=False, log=lambda *a: None, keep=base, retrain=(10,))
    with pytest.raises(ValueError, match="trained CPN"):
        train_cpn(more, cfg, norm, groups, show=False, log=lambda *a: None, retrain=(4,))
    val = {"boundary": generate(0, 200, 0, seed=73, workers=1), "uniform": generate(200, 0, 0, seed=74, workers=1)}
    cfg.ccn_epochs, cfg.grid, cfg.ccn_hidden, cfg.cpn_retrain = 1, ((1.0, 0.01),), 16, (4,)
    manifest = train_all(
        more,
        val,
        HAND,
        cfg,
        tmp_path / "w.pt",
        show=False,
        log=lambda *a: None,
        cpn=base,
        cpn_record={"hidden": 16, "layers": 2, "from": "base"},
    )
    record = manifest["cpn"]["groups_retrained"]
    assert manifest["cpn"]["from"] == "base" and record["groups"] == [5] and record["twins"] == {"9": 5}
    assert "cpn_retrain" not in manifest["train_config"]  # the record above says it, 1-based
    assert record["train_samples"] == len(more.q) and "groups_retrained_earlier" not in manifest["cpn"]


def test_warm_retraining_goes_on_from_the_kept_groups():
    """train --cpn-from F --cpn-group N --cpn-warm: the named groups start from F's MLPs (weights
    and feature scaling), not from a fresh draw, and the others stay F's bit for bit."""
    import torch

    from collect.train.collision_train import train_cpn

    train = generate(200, 400, 100, seed=76, workers=2, with_distance=True, n_group_boundary=600)
    norm, groups = Normaliser(HAND.lower, HAND.upper), pair_groups(HAND, train.links)[0]
    cfg = TrainConfig(hidden=16, layers=2, cpn_epochs=2, cpn_pair_epochs=6, batch=256, workers=1)
    base, _ = train_cpn(train, cfg, norm, groups, show=False, log=lambda *a: None)
    more = generate(0, 300, 0, seed=77, workers=2, with_distance=True, n_group_boundary=300, boundary_groups=(4,))
    step = TrainConfig(hidden=16, layers=2, cpn_epochs=2, cpn_pair_epochs=1, batch=256, workers=1, cpn_lr=1e-5)
    fresh, (fresh_first, _) = train_cpn(
        more, step, norm, groups, show=False, log=lambda *a: None, keep=base, retrain=(4,)
    )
    step.cpn_warm = True
    warm, (warm_first, _) = train_cpn(
        more, step, norm, groups, show=False, log=lambda *a: None, keep=base, retrain=(4,)
    )
    # One epoch at a tiny rate: the warm MLP is still (nearly) F's; the fresh one is a new draw.
    for a, b, c in zip(warm.group(4).parameters(), base.group(4).parameters(), fresh.group(4).parameters()):
        assert torch.allclose(a, b, atol=1e-3) and not torch.allclose(c, b, atol=1e-3)
    assert torch.equal(warm.feature_mean[4], base.feature_mean[4]) and torch.equal(
        warm.feature_std[4], base.feature_std[4]
    )
    assert warm_first < fresh_first  # it starts from a fit, not from chance
    for k in range(10):
        if k != 4:
            assert all(torch.equal(a, b) for a, b in zip(warm.group(k).parameters(), base.group(k).parameters()))
    with pytest.raises(ValueError, match="name them"):
        train_cpn(more, step, norm, groups, show=False, log=lambda *a: None, keep=base)


def test_cpn_group_needs_a_trained_cpn_and_a_real_group(tmp_path):
    from conftest import run_cli

    data = tmp_path / "tiny.npz"
    generate(100, 100, 100, seed=75, workers=1, with_distance=True).save(data)
    out = tmp_path / "w.pt"
    r = run_cli("train-collision", "train", "--data", data, "--out", out, "--cpn-group", "5")
    assert r.returncode != 0 and "--cpn-from" in r.stderr + r.stdout and not out.exists()
    r = run_cli(
        "train-collision", "train", "--data", data, "--out", out, "--cpn-from", DEFAULT_WEIGHTS, "--cpn-group", "11"
    )
    assert r.returncode != 0 and "1..10" in r.stderr + r.stdout and not out.exists()
    r = run_cli("train-collision", "train", "--data", data, "--out", out, "--cpn-from", DEFAULT_WEIGHTS, "--cpn-warm")
    assert r.returncode != 0 and "--cpn-group" in r.stderr + r.stdout and not out.exists()
    r = run_cli("train-collision", "train", "--data", data, "--out", out, "--cpn-lr", "0")
    assert r.returncode != 0 and "--cpn-lr" in r.stderr + r.stdout and not out.exists()
    r = run_cli("train-collision", "train", "--data", data, "--out", out, "--cpn-from", DEFAULT_WEIGHTS, "--keep-ccn")
    assert r.returncode != 0 and "--cpn-group" in r.stderr + r.stdout and not out.exists()
    r = run_cli("train-collision", "train", "--data", data, "--out", out, "--cpn-group-hidden", "5:256")
    assert r.returncode != 0 and "GROUP=WIDTH" in r.stderr + r.stdout and not out.exists()
    r = run_cli("train-collision", "train", "--data", data, "--out", out, "--cpn-group-hidden", "11=256")
    assert r.returncode != 0 and "1..10" in r.stderr + r.stdout and not out.exists()
    r = run_cli(
        "train-collision",
        "train",
        "--data",
        data,
        "--out",
        out,
        "--cpn-from",
        DEFAULT_WEIGHTS,
        "--cpn-group",
        "5",
        "--cpn-group-hidden",
        "6=256",
    )
    assert r.returncode != 0 and "trained again" in r.stderr + r.stdout and not out.exists()


def test_a_cpn_stage_keeps_the_ccn_and_the_next_run_trains_it(tmp_path):
    """`train --cpn-from F --cpn-group N --keep-ccn`: the named group is fitted again, F's CCN is
    saved beside it bit for bit (no CCN grid), and the manifest keeps F's retrain records and names
    the data of this one; `train --cpn-from` that stage then trains a CCN on that CPN, keeping the
    CPN's whole record."""
    import json

    import torch
    from conftest import run_cli

    data = tmp_path / "tiny.npz"
    generate(100, 300, 100, seed=78, workers=1, with_distance=True).save(data)
    stage = tmp_path / "stage.pt"
    r = run_cli(
        "train-collision",
        "train",
        "--data",
        data,
        "--out",
        stage,
        "--cpn-from",
        DEFAULT_WEIGHTS,
        "--cpn-group",
        "1",
        "--cpn-warm",
        "--cpn-lr",
        "1e-3",
        "--cpn-epochs",
        "1",
        "--keep-ccn",
        "--workers",
        "1",
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    shipped, staged = (torch.load(p, map_location="cpu", weights_only=True) for p in (DEFAULT_WEIGHTS, stage))
    assert staged["ccn"].keys() == shipped["ccn"].keys()
    assert all(torch.equal(staged["ccn"][k], shipped["ccn"][k]) for k in shipped["ccn"])
    assert not all(torch.equal(staged["cpn"][k], shipped["cpn"][k]) for k in shipped["cpn"])
    assert {k: v for k, v in staged["meta"].items() if k != "manifest_hash"} == {
        k: v for k, v in shipped["meta"].items() if k != "manifest_hash"
    }
    before = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())["cpn"]
    m = json.loads(stage.with_suffix(".json").read_text())
    shipped_manifest = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    assert m["ccn_kept_from"] == kept_ccn_record(DEFAULT_WEIGHTS, shipped_manifest) and m["ccn_grid"] == []
    assert m["metrics"]["ccn"]["n"] > 0 and 0 <= m["metrics"]["ccn"]["collision_free_frac"] <= 1
    retrained = m["cpn"]["groups_retrained"]
    assert retrained["groups"] == [1] and retrained["cpn_warm"] is True and retrained["train_samples"] == 500
    assert retrained["data_seed"] == 78 and retrained["train_digest"] == Dataset.load(data).digest()
    earlier = [before[k] for k in ("groups_retrained_before", "groups_retrained") if k in before]
    assert m["cpn"]["groups_retrained_earlier"] == before.get("groups_retrained_earlier", []) + earlier
    out = tmp_path / "w.pt"
    r = run_cli(
        "train-collision",
        "train",
        "--data",
        data,
        "--out",
        out,
        "--cpn-from",
        stage,
        "--ccn-epochs",
        "1",
        "--beta",
        "0.01",
        "--ccn-samples",
        "40",
        "--workers",
        "1",
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    final = torch.load(out, map_location="cpu", weights_only=True)
    assert all(torch.equal(final["cpn"][k], staged["cpn"][k]) for k in staged["cpn"])
    assert not all(torch.equal(final["ccn"][k], shipped["ccn"][k]) for k in shipped["ccn"])
    m2 = json.loads(out.with_suffix(".json").read_text())
    assert "ccn_kept_from" not in m2 and len(m2["ccn_grid"]) == 1
    assert m2["cpn"]["groups_retrained"] == retrained and m2["cpn"]["from"] == str(stage)


def test_a_warm_ccn_goes_on_from_the_files_ccn_and_the_manifest_names_it(tmp_path):
    """`train --cpn-from F --ccn-warm`: the CCN starts from F's (weights and feature scaling), so
    one epoch at a tiny rate leaves it F's within rounding where a fresh start is a new net; the
    manifest names the file that trained the CCN it went on from."""
    import json

    import torch
    from conftest import run_cli

    data = tmp_path / "tiny.npz"
    generate(0, 300, 0, seed=79, workers=1).save(data)
    outs = {}
    for mode in ("--ccn-warm", "--ccn-fresh"):
        outs[mode] = tmp_path / f"{mode[6:]}.pt"
        r = run_cli(
            "train-collision",
            "train",
            "--data",
            data,
            "--out",
            outs[mode],
            "--cpn-from",
            DEFAULT_WEIGHTS,
            mode,
            "--ccn-epochs",
            "1",
            "--ccn-lr",
            "1e-6",
            "--beta",
            "0.01",
            "--ccn-samples",
            "60",
            "--ccn-margin",
            "0.7",
            "--workers",
            "1",
            timeout=600,
        )
        assert r.returncode == 0, r.stderr
    shipped = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)["ccn"]
    warm, fresh = (
        torch.load(outs[m], map_location="cpu", weights_only=True)["ccn"] for m in ("--ccn-warm", "--ccn-fresh")
    )
    assert all(torch.allclose(warm[k], shipped[k], atol=1e-4) for k in shipped)
    assert torch.equal(warm["feature_std"], shipped["feature_std"])
    assert not all(torch.allclose(fresh[k], shipped[k], atol=1e-2) for k in shipped)
    m = json.loads(outs["--ccn-warm"].with_suffix(".json").read_text())
    shipped_manifest = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    assert m["train_config"]["ccn_warm"] is True
    assert m["ccn_warm_from"] == kept_ccn_record(DEFAULT_WEIGHTS, shipped_manifest)
    # The file that trained the shipped CCN is the one named (the shipped file, or, had it kept
    # its CCN from another, that one), with the fits that CCN itself went on from.
    trained_it = shipped_manifest.get("ccn_kept_from", {}).get("path", str(DEFAULT_WEIGHTS))
    assert m["ccn_warm_from"]["path"] == trained_it
    if "ccn_warm_from" in shipped_manifest:
        assert m["ccn_warm_from"]["ccn_warm_from"] == shipped_manifest["ccn_warm_from"]
    assert "ccn_warm_from" not in json.loads(outs["--ccn-fresh"].with_suffix(".json").read_text())


def test_a_warm_ccn_refuses_a_file_of_another_layout_and_a_run_without_one(tmp_path):
    import torch
    from conftest import run_cli

    from collect.train.collision_train import train_ccn
    from collect.train.grouped_mlp import cpn_from_payload

    payload = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    train = generate(0, 200, 0, seed=80, workers=1)
    norm, groups = Normaliser(HAND.lower, HAND.upper), pair_groups(HAND, train.links)[0]
    cfg = TrainConfig(ccn_hidden=32, ccn_epochs=1, batch=64, workers=1)  # the file's CCN is 64 wide
    with pytest.raises(ValueError, match="another layout"):
        train_ccn(train, cpn_from_payload(payload), cfg, norm, groups, 1.0, 0.01, show=False, init=payload["ccn"])
    out = tmp_path / "w.pt"
    for extra in ((), ("--cpn-from", DEFAULT_WEIGHTS, "--cpn-group", "1", "--keep-ccn")):
        r = run_cli("train-collision", "train", "--out", out, "--ccn-warm", *extra)
        assert r.returncode != 0 and "--ccn-warm" in r.stderr + r.stdout and not out.exists()


def test_a_ccn_kept_through_several_stages_names_the_file_that_trained_it():
    """A file that keeps another's CCN names where that CCN was trained; keeping it again from that
    file must still name the first (the second file's digest and CCN settings are not the CCN's)."""
    trained = {"train_digest": "aaaa", "train_config": {"ccn_epochs": 150, "ccn_margin_logit": 0.7, "hidden": 128}}
    first = kept_ccn_record("trained.pt", trained)
    assert first["path"] == "trained.pt" and first["train_digest"] == "aaaa"
    assert first["train_config"]["ccn_epochs"] == 150 and "hidden" not in first["train_config"]
    stage = {"train_digest": "bbbb", "train_config": {"hidden": 128}, "ccn_kept_from": first}
    assert kept_ccn_record("stage.pt", stage) == first
    stage2 = {"train_digest": "cccc", "ccn_kept_from": kept_ccn_record("stage.pt", stage)}
    assert kept_ccn_record("stage2.pt", stage2) == first
    # A CCN that went on from the first (ccn_warm) names its own fit and carries the first's record.
    warm = {"train_digest": "dddd", "train_config": {"ccn_epochs": 100, "ccn_warm": True}, "ccn_warm_from": first}
    record = kept_ccn_record("warm.pt", warm)
    assert record["path"] == "warm.pt" and record["train_config"]["ccn_warm"] is True
    assert record["ccn_warm_from"] == first and "ccn_warm_from" not in first


def test_train_cli_pulls_the_ccn_toward_exact_projections_when_asked(tmp_path):
    """`--ccn-target-margin 1 --ccn-targets F`: the CCN's targets are computed for its training
    rows, kept in F (each clear of 1 mm, the rows' digest with them) and named in the manifest."""
    import json

    from conftest import run_cli

    data = tmp_path / "tiny.npz"
    generate(0, 300, 0, seed=6, workers=1).save(data)
    out, cache = tmp_path / "w.pt", tmp_path / "targets.npz"
    r = run_cli(
        "train-collision",
        "train",
        "--data",
        data,
        "--out",
        out,
        "--cpn-from",
        DEFAULT_WEIGHTS,
        "--ccn-epochs",
        "1",
        "--beta",
        "0.01",
        "--ccn-samples",
        "40",
        "--ccn-target-margin",
        "1",
        "--ccn-targets",
        cache,
        "--workers",
        "1",
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    manifest = json.loads(out.with_suffix(".json").read_text())
    assert manifest["train_config"]["ccn_target_margin_mm"] == 1.0
    with np.load(cache) as z:
        target, margin = z["target"], float(z["margin_m"])
    assert target.shape == (40, 16) and margin == 0.001
    assert all(HAND.min_distance(q) >= 0.001 - 1e-5 for q in target)


def test_merging_groups_retrained_side_by_side_takes_each_groups_mlps_bit_for_bit():
    """`train-collision merge`: the named groups' MLPs (a twin's with its group's) come from their
    donors, everything else (other groups, the CCN, the meta) from the base file; the manifest keeps
    the base's retrain records as earlier ones and names each donor's."""
    import copy
    import json

    import torch

    from collect.train.collision_train import merge_cpn_groups
    from collect.train.grouped_mlp import cpn_from_payload

    payload = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    manifest = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    base = {"payload": payload, "manifest": manifest, "path": DEFAULT_WEIGHTS}
    n = len(payload["cpn"]["gather"])

    def donor(group, shift, **meta):
        p = copy.deepcopy(payload)
        net = cpn_from_payload(p)
        with torch.no_grad():  # every MLP differs from the base's: only the named group's may be taken
            for v in list(net.parameters()) + [net.feature_mean]:
                v.add_(shift)
        p["cpn"] = net.file_state()  # (packed, if the file's MLPs have several widths)
        p["meta"].update(meta)
        m = copy.deepcopy(manifest)
        m["cpn"]["groups_retrained"] = {"groups": [group], "train_samples": 1000 + group}
        return {"payload": p, "manifest": m, "path": f"g{group}.pt"}

    d6, d5 = donor(6, 0.1), donor(5, 0.2)
    merged, m = merge_cpn_groups(base, [(6, d6), (5, d5)])
    twins = {int(b): a for b, a in manifest["cpn"]["twins"].items()}
    assert twins == {9: 5}  # middle-ring (10) is index-middle's (6) twin: one MLP
    source = {5: d6, 9: d6, 4: d5}
    nets_of = {id(d): cpn_from_payload(d["payload"]) for d in (base, d6, d5)}
    merged_net = cpn_from_payload(merged)
    for k in range(n):
        mine, theirs = merged_net.group(k), nets_of[id(source.get(k, base))].group(k)
        assert all(torch.equal(a, b) for a, b in zip(mine.parameters(), theirs.parameters())), k
        assert torch.equal(mine.feature_mean, theirs.feature_mean) and torch.equal(mine.feature_std, theirs.feature_std)
    assert all(torch.equal(merged["ccn"][k], payload["ccn"][k]) for k in payload["ccn"])
    assert merged["meta"] == payload["meta"]
    q = np.random.default_rng(3).uniform(HAND.lower, HAND.upper, (20, 16))
    nets = {
        name: CollisionNets(p)
        for name, p in (("merged", merged), ("base", payload), ("d6", d6["payload"]), ("d5", d5["payload"]))
    }
    for x in q:
        z = {name: net.group_logits(x) for name, net in nets.items()}
        assert np.allclose(z["merged"][[5, 9]], z["d6"][[5, 9]]) and np.allclose(z["merged"][4], z["d5"][4])
        rest = [g for g in range(10) if g not in (4, 5, 9)]
        assert np.allclose(z["merged"][rest], z["base"][rest])
    record = m["cpn"]["groups_retrained"]["merged"]
    assert [r["groups"] for r in record] == [[6], [5]] and [r["file"] for r in record] == ["g6.pt", "g5.pt"]
    assert record[0]["train_samples"] == 1006 and "metrics" not in m
    assert m["cpn"]["groups_retrained_earlier"][-1] == manifest["cpn"]["groups_retrained"]
    assert payload["cpn"]["weights.0"].equal(base["payload"]["cpn"]["weights.0"])  # the base is not modified
    with pytest.raises(ValueError, match="not retrained"):
        merge_cpn_groups(base, [(8, d6)])
    with pytest.raises(ValueError, match="twice"):
        merge_cpn_groups(base, [(6, d6), (10, donor(10, 0.3))])  # 10 is 6's twin
    with pytest.raises(ValueError, match="layout"):
        merge_cpn_groups(base, [(6, donor(6, 0.1, hidden=64))])
    with pytest.raises(ValueError, match="1..10"):
        merge_cpn_groups(base, [(11, d6)])
    with pytest.raises(ValueError, match="nothing to merge"):
        merge_cpn_groups(base, [])


def test_merge_takes_a_group_retrained_wider_and_packs_the_file():
    """A group retrained at another width (--cpn-group-hidden) merges in at its width; the others stay
    the base's, bit for bit, and the runtime reads the packed file."""
    import copy
    import json

    import torch

    from collect.train.collision_train import merge_cpn_groups
    from collect.train.grouped_mlp import build_cpn, cpn_from_payload

    payload = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    manifest = json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text())
    base = {"payload": payload, "manifest": manifest, "path": DEFAULT_WEIGHTS}
    shipped = cpn_from_payload(payload)
    groups = pair_groups(HAND, hand_links(HAND))[0]
    widths = list(shipped.widths)
    widths[4] = 2 * widths[4]
    torch.manual_seed(9)
    wider = build_cpn(groups, widths, len(shipped.weights) - 1, HAND.lower, HAND.upper, shipped.chain[:-1, :-1].numpy())
    for k in range(10):
        if k != 4:
            wider.set_group(k, shipped.group(k))
    d = copy.deepcopy(payload)
    d["cpn"] = wider.file_state()
    m = copy.deepcopy(manifest)
    m["cpn"]["groups_retrained"] = {"groups": [5], "train_samples": 7}
    merged, _ = merge_cpn_groups(base, [(5, {"payload": d, "manifest": m, "path": "g5w.pt"})])
    assert merged["cpn"]["width"].tolist() == widths and merged["cpn"]["weights.1"].ndim == 1
    net = cpn_from_payload(merged)
    for k in range(10):
        src = wider if k == 4 else shipped
        assert all(torch.equal(a, b) for a, b in zip(net.group(k).parameters(), src.group(k).parameters())), k
    q = np.random.default_rng(4).uniform(HAND.lower, HAND.upper, (10, 16))
    nets, base_nets = CollisionNets(merged), CollisionNets(payload)
    u = torch.tensor(Normaliser(HAND.lower, HAND.upper).to_unit(q.astype(np.float32)))
    with torch.no_grad():
        zw = wider(u).numpy()
    for i, x in enumerate(q):
        z, zb = nets.group_logits(x), base_nets.group_logits(x)
        assert np.allclose(z[4], zw[i, 4], atol=1e-4) and not np.allclose(z[4], zb[4], atol=1e-2)
        assert np.array_equal(z[[0, 1, 2, 3, 5, 6, 7, 8, 9]], zb[[0, 1, 2, 3, 5, 6, 7, 8, 9]])


def test_merge_cli_refuses_a_bad_take_in_one_line(tmp_path):
    from conftest import run_cli

    out = tmp_path / "m.pt"
    r = run_cli("train-collision", "merge", "--into", DEFAULT_WEIGHTS, "--take", "five=x.pt", "--out", out)
    assert r.returncode != 0 and "x.pt: no such weights file" in r.stderr + r.stdout and not out.exists()
    r = run_cli(
        "train-collision", "merge", "--into", DEFAULT_WEIGHTS, "--take", f"five={DEFAULT_WEIGHTS}", "--out", out
    )
    assert r.returncode != 0 and "GROUP=FILE" in r.stderr + r.stdout and not out.exists()
    # (The shipped file's last retrain was of group 6 and its twin 10: group 7 was not retrained there.)
    r = run_cli("train-collision", "merge", "--into", DEFAULT_WEIGHTS, "--take", f"7={DEFAULT_WEIGHTS}", "--out", out)
    assert r.returncode != 0 and "group 7 was not retrained there" in r.stderr + r.stdout and not out.exists()


class _HalfSpace(_NetsStandIn):
    """Stands in for the nets: the CPN calls a hand colliding below ``boundary`` on joint 0, and one
    CCN step moves it to ``boundary + 0.05`` on joint 0 and by ``side`` on joint 1 (a way out with a
    detour); counts the CCN's steps."""

    def __init__(self, boundary=0.2, side=0.03):
        self.boundary, self.side = boundary, side
        self.meta = {"lower": HAND.lower, "upper": HAND.upper}
        self.steps = 0

    def predicts_collision(self, q):
        return bool(q[0] < self.boundary)

    def group_logits(self, q):
        return np.full((1, 1), 1.0)

    def correct(self, q, max_steps=None):
        self.steps += 1
        out = np.array(q, float)
        out[0] = max(out[0], self.boundary + 0.05)
        out[1] += self.side
        return out


def _half_space_corrector(**kw):
    nets = _HalfSpace()
    checks = []

    def colliding(q):  # the exact check agrees with the CPN
        checks.append(np.array(q))
        return bool(q[0] < nets.boundary)

    return nets, checks, CollisionCorrector(nets, colliding, **kw)


def test_a_held_collision_goes_on_the_last_frames_correction_without_the_ccn():
    """A hand held in collision, trembling: the first frame asks the CCN, the next
    ``temporal_frames`` go along the last frame's correction (exact checks from the carried offset
    back toward the hand: no CCN step), then the CCN is asked again. Every answer is free by the
    exact check, lies on the segment from the hand along the carried offset, and is within one
    search step of the collision: the point a step nearer the hand collides."""
    from collect.teleop.collision.runtime import TEMPORAL_REACH, TEMPORAL_STEP, TEMPORAL_WALK

    nets, checks, corrector = _half_space_corrector(refine_steps=3, temporal_frames=4)
    rng = np.random.default_rng(0)
    hands = np.zeros((10, 16))
    hands[:, 0] = 0.1 + rng.uniform(-0.01, 0.01, 10)
    previous = None
    for k, q in enumerate(hands):
        steps, n_checks = nets.steps, len(checks)
        out = corrector(q)
        assert out[0] >= nets.boundary  # free by the exact check
        carried = k % 5 != 0  # frames 0 and 5: the CCN; 1-4 and 6-9: carried
        assert nets.steps - steps == (0 if carried else 1)
        if carried:
            assert 1 <= len(checks) - n_checks <= TEMPORAL_WALK + 2  # fewer than a bisection of the segment
            offset = previous[1] - previous[0]
            t = (out[:2] - q[:2]) / offset[:2]  # on the segment q -> q + reach * offset (joints 0, 1 move)
            assert np.allclose(t, t[0]) and 0 < t[0] <= TEMPORAL_REACH + 1e-12
            assert np.allclose(out[2:], q[2:])
            nearer = q + (t[0] - TEMPORAL_STEP * TEMPORAL_REACH) * offset
            assert nearer[0] < nets.boundary
        previous = (q, out)
    assert corrector.temporal == 8 and nets.steps == 2 and corrector.temporal_misses == 0
    # ``correct`` is per frame: no memory read or written.
    before = corrector._previous
    corrector.correct(hands[0])
    assert corrector._previous is before and nets.steps == 3


def test_the_last_frames_correction_is_dropped_on_a_jump_a_free_frame_or_a_miss():
    nets, checks, corrector = _half_space_corrector(refine_steps=3)
    hand = np.zeros(16)
    hand[0] = 0.15
    corrector(hand)
    assert nets.steps == 1
    # A jump beyond temporal_radius on one joint (joint 5, which the collision does not involve).
    jumped = hand.copy()
    jumped[5] += 0.2
    corrector(jumped)
    assert nets.steps == 2 and corrector.temporal == 0
    # A frame the CPN calls free clears the memory: the next colliding frame asks the CCN.
    free = hand.copy()
    free[0] = 0.3
    assert np.array_equal(corrector(free), free)
    corrector(hand)
    assert nets.steps == 3 and corrector.temporal == 0
    # Deeper by 0.09 (within the radius): the carried offset (~0.05 on joint 0) still collides there,
    # one exact check is spent on it and the CCN answers, free.
    deeper = hand.copy()
    deeper[0] = 0.06
    out = corrector(deeper)
    assert corrector.temporal_misses == 1 and nets.steps == 4 and out[0] >= nets.boundary
    # forget(): a new stream.
    corrector.forget()
    corrector(deeper)
    assert nets.steps == 5
    # temporal_radius 0: every colliding frame asks the CCN.
    nets, _, off = _half_space_corrector(temporal_radius=0.0)
    for _ in range(3):
        off(hand)
    assert nets.steps == 3 and off.temporal == 0


def test_the_carried_search_follows_a_hand_that_goes_deeper_or_comes_out():
    """The carried offset's search starts at the last frame's offset: a hand pressed a little
    deeper is freed at the segment's far end (no CCN step), and a hand coming out of the collision
    is walked back toward, with every point returned checked free and no more checks than the walk."""
    from collect.teleop.collision.runtime import TEMPORAL_WALK

    nets, checks, corrector = _half_space_corrector(refine_steps=3)
    hand = np.zeros(16)
    hand[0] = 0.1
    first = corrector(hand)
    offset0 = first[0] - hand[0]
    deeper = hand.copy()
    deeper[0] -= 0.15 * offset0  # the offset alone no longer frees it; 1.25 times it does
    n_checks = len(checks)
    out = corrector(deeper)
    assert nets.steps == 1 and corrector.temporal == 1 and out[0] >= nets.boundary
    assert len(checks) - n_checks <= 3 and out[0] - deeper[0] > offset0
    corrector.forget()
    corrector(hand)
    out_of = hand.copy()
    out_of[0] += 0.05  # closer to free: the way out is shorter than the last frame's
    n_checks = len(checks)
    out = corrector(out_of)
    assert nets.steps == 2 and corrector.temporal == 2 and out[0] >= nets.boundary
    assert len(checks) - n_checks <= TEMPORAL_WALK + 2
    assert out[0] - out_of[0] < first[0] - hand[0]  # walked back toward the hand
    assert all(c[0] >= nets.boundary for c in checks[n_checks:] if np.allclose(c, out))


def test_a_correction_the_exact_check_rejects_is_not_carried():
    """The CCN's every answer collides (the safety chain's fallback takes it): nothing is carried
    to the next frame, which asks the CCN again."""
    nets = _HalfSpace()
    corrector = CollisionCorrector(nets, lambda q: True, refine_steps=3)
    hand = np.zeros(16)
    corrector(hand)
    asked = nets.steps
    corrector(hand)
    assert corrector._previous is None and corrector.temporal == 0 and nets.steps == 2 * asked


def _shipped_copy(tmp_path, name="mine.pt", **manifest_changes):
    """The shipped weights written again by the trainer's writer (its manifest beside it, the meta
    holding its hash), with ``manifest_changes``: a file as `train-collision train` would leave it."""
    import json

    import torch

    from collect.train.collision_train import write_weights

    payload = torch.load(DEFAULT_WEIGHTS, map_location="cpu", weights_only=True)
    manifest = {**json.loads(DEFAULT_WEIGHTS.with_suffix(".json").read_text()), **manifest_changes}
    out = tmp_path / name
    write_weights(payload, manifest, out)
    return out


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped weights in this checkout")
def test_the_runtime_refuses_nets_that_were_not_trained_for_its_hand(tmp_path):
    import shutil

    ok = _shipped_copy(tmp_path)
    assert (
        CollisionCorrector.load(ok, HAND.in_collision, hand=HAND).nets.links
        == CollisionNets.load(DEFAULT_WEIGHTS).links
    )
    # Another hand model's file: its manifest names another model.
    other = _shipped_copy(tmp_path, "other.pt", model_hash="0123456789abcdef")
    with pytest.raises(ValueError, match="trained for another hand model"):
        CollisionCorrector.load(other, HAND.in_collision, hand=HAND)
    # Without the hand, the file loads as before (the benchmark, the trainer's validation).
    assert CollisionCorrector.load(other, HAND.in_collision).nets is not None
    # No manifest beside the weights.
    bare = tmp_path / "bare.pt"
    shutil.copy(ok, bare)
    with pytest.raises(ValueError, match="no manifest bare.json"):
        CollisionCorrector.load(bare, HAND.in_collision, hand=HAND)
    # Another file's manifest copied beside it: the meta's hash tells.
    shutil.copy(_shipped_copy(tmp_path, "seed9.pt", data_seed=9).with_suffix(".json"), bare.with_suffix(".json"))
    with pytest.raises(ValueError, match="belongs to another weights file"):
        CollisionCorrector.load(bare, HAND.in_collision, hand=HAND)
    # A manifest cut short (a copy interrupted).
    bare.with_suffix(".json").write_text(ok.with_suffix(".json").read_text()[:100])
    with pytest.raises(ValueError, match="unreadable.*JSONDecodeError"):
        CollisionCorrector.load(bare, HAND.in_collision, hand=HAND)
    # Groups the nets were built on that this code does not find on the hand (an older file's).
    import torch

    payload = torch.load(ok, map_location="cpu", weights_only=True)
    older = {**payload, "meta": {k: v for k, v in payload["meta"].items() if k != "manifest_hash"}}
    torch.save(older, bare)
    shutil.copy(ok.with_suffix(".json"), bare.with_suffix(".json"))
    with pytest.raises(ValueError, match="train it again"):
        CollisionCorrector.load(bare, HAND.in_collision, hand=HAND)
    payload["meta"]["groups"] = payload["meta"]["groups"][:-1]
    torch.save(payload, ok)
    with pytest.raises(ValueError, match="link-pair groups"):
        CollisionCorrector.load(ok, HAND.in_collision, hand=HAND)


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped weights in this checkout")
def test_a_rig_pointing_at_another_hands_nets_fails_in_one_line_naming_the_key(tmp_path):
    import dataclasses

    from conftest import SHORT_TASK, FakeClock

    from collect.config import ConfigError, load_rig, load_task
    from collect.rig import build_rig

    base = load_rig()
    task = load_task(str(SHORT_TASK))
    for path, fragment in (
        (_shipped_copy(tmp_path, "other.pt", model_hash="0123456789abcdef"), "another hand model"),
        (tmp_path / "missing.pt", "FileNotFoundError"),
    ):
        cfg = dataclasses.replace(
            base, cameras=(), end_effector=dataclasses.replace(base.end_effector, collision_nets=str(path))
        )
        with pytest.raises(ConfigError) as err:
            build_rig(cfg, task, FakeClock(), keyboard=False)
        msg = str(err.value)
        assert "\n" not in msg and "end_effector.collision_nets" in msg and fragment in msg, msg
    cfg = dataclasses.replace(
        base,
        cameras=(),
        end_effector=dataclasses.replace(base.end_effector, collision_nets=str(_shipped_copy(tmp_path))),
    )
    rig = build_rig(cfg, task, FakeClock(), keyboard=False)
    try:
        assert rig.new_pipeline().corrector is not None
        assert rig.hand_collision.startswith(f"CPN + CCN {tmp_path / 'mine.pt'} (manifest ")
        # The corrector checks on the hand grown by CLEARANCE_M; its free answers reach the rig's model.
        grown = rig.corrector.in_collision.__self__
        assert grown is not rig.hand_model and grown.memo_into is rig.hand_model
    finally:
        rig.close()
    cfg = dataclasses.replace(
        base, cameras=(), end_effector=dataclasses.replace(base.end_effector, collision_nets="off")
    )
    rig = build_rig(cfg, task, FakeClock(), keyboard=False)
    try:
        assert rig.corrector is None and rig.hand_collision == "exact check only (end_effector.collision_nets = off)"
    finally:
        rig.close()


VENDOR_LEAP = (
    __import__("pathlib").Path(__file__).resolve().parents[2]
    / "shared"
    / "robots"
    / "leap_hand"
    / "leap_hand_right.urdf"
)


@pytest.mark.skipif(not VENDOR_LEAP.exists(), reason="../shared/robots (vendor LEAP URDF) not on this machine")
@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped weights in this checkout")
def test_a_lab_urdf_gets_the_exact_check_by_default_and_the_shipped_nets_are_refused_for_it():
    """A rig on the vendor's URDF (meshes, not the project's boxes): with the default nets setting
    only the exact check guards, and says so; pointed at the shipped nets, the rig refuses them."""
    import dataclasses

    from conftest import SHORT_TASK, FakeClock

    from collect.config import ConfigError, load_rig, load_task
    from collect.rig import build_rig

    base = load_rig()
    task = load_task(str(SHORT_TASK))
    ee = dataclasses.replace(base.end_effector, model=str(VENDOR_LEAP))
    rig = build_rig(dataclasses.replace(base, cameras=(), end_effector=ee), task, FakeClock(), keyboard=False)
    try:
        assert rig.corrector is None and rig.hand_collision.startswith(
            "exact check only (the shipped nets are the project's"
        )
    finally:
        rig.close()
    cfg = dataclasses.replace(
        base, cameras=(), end_effector=dataclasses.replace(ee, collision_nets=str(DEFAULT_WEIGHTS))
    )
    with pytest.raises(ConfigError, match="trained for another hand model"):
        build_rig(cfg, task, FakeClock(), keyboard=False)


def test_the_precision_benchmark_rounds_as_torch_does_and_rounds_the_runtime_weights():
    """collect bench cpn-precision: its bfloat16 rounding is torch's (round half to even), its int8
    keeps every weight within half a step of its unit's scale, and a rounded file's CPN moves its
    logits a little but not at all in the first and last layers when only the hidden ones are rounded."""
    import torch

    from collect.bench.cpn_precision import kernel_times, round_bf16, round_fp16, round_int8, rounded_nets

    times = kernel_times(width=32, n=20)
    assert set(times) == {"numpy_fp32", "torch_fp32", "torch_bf16", "torch_int8"} and min(times.values()) > 0

    rng = np.random.default_rng(3)
    w = (rng.standard_normal((3, 40, 24)) * rng.uniform(0.01, 10, (3, 1, 24))).astype(np.float32)
    assert np.array_equal(round_bf16(w), torch.from_numpy(w).bfloat16().float().numpy())
    assert np.array_equal(round_fp16(w), w.astype(np.float16).astype(np.float32))
    q = round_int8(w)
    step = np.abs(w).max(axis=1, keepdims=True) / 127
    assert np.all(np.abs(q - w) <= step / 2 * (1 + 1e-5)) and not np.array_equal(q, w)
    assert len(np.unique(q[0, :, 0])) <= 255

    if not DEFAULT_WEIGHTS.exists():
        return
    base = CollisionNets.load(DEFAULT_WEIGHTS)
    nets = rounded_nets(DEFAULT_WEIGHTS, round_bf16, "hidden")
    for (_, W0, _), (_, W1, _) in zip(base.cpn._classes, nets.cpn._classes):
        assert np.array_equal(W0[0], W1[0]) and np.array_equal(W0[-1], W1[-1])
        assert not np.array_equal(W0[1], W1[1])
    qs = rng.uniform(base.norm.lower, base.norm.upper, (50, 16))
    dz = np.array([np.abs(nets.group_logits(q) - base.group_logits(q)).max() for q in qs])
    assert dz.max() > 0 and np.median(dz) < 1.0


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped weights in this checkout")
def test_the_retarget_benchmarks_anatomy_pass_times_each_part_and_puts_the_pipeline_back():
    """collect bench retarget's per-part pass: every exact check the pipeline makes is counted (the
    same number as a counting checker sees), the parts fit in each frame's total, the CPN runs on
    every frame, the CCN only on predicted ones, and afterwards the pipeline is its own again."""
    from collect.bench.retarget import PARTS, frame_anatomy, glove_stream
    from collect.config import load_rig
    from collect.teleop.hand import LeapAdapter

    rig = load_rig()
    hand = HandModel.project_right()
    adapter = LeapAdapter(rig.end_effector.glove_map, hand.lower, hand.upper)
    counted, counted_guard = [0], [0]

    def check(q):
        counted[0] += 1
        return hand.in_collision(q)

    def check_guard(q):  # the guard's own check (in the rig the corrector's runs on the grown hand)
        counted_guard[0] += 1
        return hand.in_collision(q)

    corrector = CollisionCorrector.load(DEFAULT_WEIGHTS, check)
    safety = CommandSafety(
        JointSafetyFilter(hand.lower, hand.upper, 8.48, 1e6, 1 / rig.control_rate_hz),
        [HoldIfUnsafe(check_guard, "self-collision", bisect_steps=5)],
    )
    stream = glove_stream(n_random=40)[-240:]  # the calibration motion's end, then random hands
    parts = (corrector.nets.cpn, corrector.nets.ccn, corrector.in_collision, safety.joint_filter)
    counted[0] = counted_guard[0] = 0
    computed = hand.checks_computed
    a = frame_anatomy(stream, adapter, corrector, safety, adapter.open_q, (hand,))
    # The guard checked every frame with its own check, the corrector with its own.
    assert counted_guard[0] - 1 >= len(stream) and counted[0] > 0
    checks_in_pass = counted[0] + counted_guard[0] - 1  # less the reset's check of the open hand
    # The checks the hand model computed, frame by frame: all of them but the reset's (computed or
    # remembered); some calls answered from its memory (the guard's check of the hand step's result).
    assert a["exact_computed"].sum() in (hand.checks_computed - computed - 1, hand.checks_computed - computed)
    assert 0 < a["exact_computed"].sum() < a["exact_checks"].sum()
    assert np.all(a["exact_computed"] <= a["exact_checks"])
    assert (corrector.nets.cpn, corrector.nets.ccn, corrector.in_collision, safety.joint_filter) == parts
    assert safety.guards[0].is_unsafe is check_guard
    assert a["exact_checks"].sum() == checks_in_pass > len(stream)
    assert a["predicted"].any() and not a["predicted"].all()
    assert np.all(a["cpn"] > 0) and np.all(a["map"] > 0) and np.all(a["filter"] > 0)
    assert np.all(a["ccn"][~a["predicted"]] == 0) and np.any(a["ccn"][a["predicted"]] > 0)
    assert np.all(sum(a[p] for p in PARTS) <= a["total"]) and np.all(a["rest"] >= 0)


@pytest.mark.skipif(not DEFAULT_WEIGHTS.exists(), reason="no shipped weights in this checkout")
def test_the_trainers_runtime_deviation_is_what_the_rigs_corrector_sends():
    """``ccn_metrics``' runtime figures come from the corrector as the rig runs it, its line search on
    the hand grown by CLEARANCE_M: what it sends is >= 0.2 mm clear, so it moves further than one
    whose line search stops on the contact surface."""
    from collect.teleop.collision.runtime import correction_check
    from collect.train.collision_train import ccn_metrics

    nets = CollisionCorrector.load(DEFAULT_WEIGHTS).nets
    data = generate(0, 200, 0, seed=98, workers=1)
    colliding = data.q[data.any][:40]
    metrics, _ = ccn_metrics(nets, HAND, colliding)
    rig_like = CollisionCorrector(nets, correction_check(HAND))
    on_contact = CollisionCorrector(nets, HAND.in_collision)
    dev = [np.mean([np.linalg.norm(c.correct(q) - q) for q in colliding]) for c in (rig_like, on_contact)]
    assert metrics["runtime_mean_deviation_rad"] == pytest.approx(dev[0], rel=1e-9)
    assert dev[0] > dev[1]
