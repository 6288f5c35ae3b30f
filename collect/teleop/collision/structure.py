"""Which joints can move which checked link pair: the structure the collision networks are built on.

The relative pose of two links depends only on the joints on the kinematic path between them
(the symmetric difference of their ancestor chains). For a hand that is at most two fingers' joints:
index against middle moves with joints 0-7 and nothing else, a fingertip against the palm with its
own finger's 4. So the checked link pairs fall into a few groups, each a function of at most 8 of
the 16 joints, and the CPN learns each group's collision boundary in its own low-dimensional space
instead of one 16-D boundary for everything (measured by the retarget benchmark).

A group is the set of branches (the subtrees below the root link: the fingers) that the pair's
path joints lie in, and its joints are all of those branches' joints: one group per finger (against
the palm or itself, 4 joints) and one per pair of fingers (8 joints). Nothing here is specific to
the LEAP hand; a model from another URDF gets its own groups.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class PairGroup:
    joints: tuple[int, ...]  # named joint indices (q order), sorted
    links: tuple[str, ...]  # the links that occur in this group's pairs, in the hand's link order
    # How many branches (fingers) move it: 1 for a finger against the palm or itself, 2 for two
    # fingers. Training only (the two-finger boundaries need longer fitting); not in the weights file.
    branches: int = field(default=1, compare=False)


def _ancestors(model, joint_id: int) -> frozenset[int]:
    out = set()
    while joint_id > 0:
        out.add(joint_id)
        joint_id = model.parents[joint_id]
    return frozenset(out)


def pair_groups(hand, links: list[str]) -> tuple[list, list]:
    """The hand's checked geometry pairs grouped by the joints that move them.

    Returns ``(groups, pair_slots)``: ``groups`` a list of ``PairGroup``; ``pair_slots`` (P, 3) int,
    for each collision pair of ``hand.geom_model`` its group and the slots (index into that group's
    ``links``) of its two links."""
    model, geom = hand.model, hand.geom_model
    named = {j: int(model.names[j]) for j in range(1, model.njoints)}
    link_of = [model.frames[g.parentFrame].name for g in geom.geometryObjects]
    branch = {}
    for j in range(1, model.njoints):  # the root's child joint that each joint descends from
        k = j
        while model.parents[k] > 0:
            k = model.parents[k]
        branch[j] = k
    pair_branches = []
    for cp in geom.collisionPairs:
        a = _ancestors(model, geom.geometryObjects[cp.first].parentJoint)
        b = _ancestors(model, geom.geometryObjects[cp.second].parentJoint)
        pair_branches.append(frozenset(branch[j] for j in a ^ b))
    keys = sorted(set(pair_branches), key=lambda s: (len(s), sorted(s)))
    group_of = [keys.index(s) for s in pair_branches]
    joints_of = [sorted(named[j] for j in range(1, model.njoints) if branch[j] in k) for k in keys]
    members = [set() for _ in keys]
    for cp, g in zip(geom.collisionPairs, group_of):
        members[g].update((link_of[cp.first], link_of[cp.second]))
    groups = [
        PairGroup(tuple(joints_of[g]), tuple(lk for lk in links if lk in members[g]), len(keys[g]))
        for g in range(len(keys))
    ]
    slots = np.array(
        [
            (g, groups[g].links.index(link_of[cp.first]), groups[g].links.index(link_of[cp.second]))
            for cp, g in zip(geom.collisionPairs, group_of)
        ],
        dtype=np.int64,
    ).reshape(-1, 3)
    return groups, slots


def groups_to_meta(groups: list[PairGroup]) -> list[dict]:
    """The groups as the weights file's metadata stores them."""
    return [{"joints": list(g.joints), "links": list(g.links)} for g in groups]


def groups_from_meta(meta_groups: list[dict]) -> list[PairGroup]:
    return [PairGroup(tuple(g["joints"]), tuple(g["links"])) for g in meta_groups]


def link_labels_from_groups(group_labels: np.ndarray, groups: list[PairGroup], links: list[str]) -> np.ndarray:
    """Per-link labels (N, links) from per-group ones (N, G, slots): a link collides if it does in any group."""
    out = np.zeros((len(group_labels), len(links)), bool)
    for g, grp in enumerate(groups):
        for s, lk in enumerate(grp.links):
            out[:, links.index(lk)] |= group_labels[:, g, s]
    return out


def chain_angles(hand) -> np.ndarray:
    """(joints, joints) C such that C @ q gives, for every joint, the angle of its link about its
    axis relative to the last joint above it whose axis is not parallel: a finger's flexion joints
    turn about parallel axes, so a link's direction in the finger's plane is the signed sum of the
    flexion angles above it, and its position is linear in the sines and cosines of those sums.
    A joint whose parent's axis is not parallel to its own gets its own angle (identity row).
    Axes are compared in the world frame at the neutral configuration (a joint's rotation leaves
    its own axis fixed, so parallel there is parallel everywhere)."""
    import pinocchio as pin

    model, data = hand.model, hand.model.createData()
    q0 = pin.neutral(model)
    pin.computeJointJacobians(model, data, q0)
    named = {j: int(model.names[j]) for j in range(1, model.njoints)}
    axis = {}
    for j in range(1, model.njoints):
        J = pin.getJointJacobian(model, data, j, pin.ReferenceFrame.WORLD)
        w = J[3:, model.idx_vs[j]]
        axis[j] = w / np.linalg.norm(w)
    n = len(named)
    C = np.zeros((n, n))
    for j in range(1, model.njoints):  # parents come before children in pinocchio's order
        row = np.zeros(n)
        row[named[j]] = 1.0
        p = model.parents[j]
        if p > 0:
            dot = float(axis[j] @ axis[p])
            if abs(dot) > 1.0 - 1e-6:
                row += np.sign(dot) * C[named[p]]
        C[named[j]] = row
    return C


def model_hash(hand) -> str:
    """Hash of the hand model the nets were trained for: joint limits and collision geometry
    (written in a weights file's manifest; the runtime refuses a file whose hash is not its hand's)."""
    h = hashlib.sha256()
    h.update(np.asarray(hand.lower).tobytes() + np.asarray(hand.upper).tobytes())
    for g in hand.geom_model.geometryObjects:
        h.update(g.name.encode() + np.asarray(g.placement.homogeneous).tobytes())
    return h.hexdigest()[:16]
