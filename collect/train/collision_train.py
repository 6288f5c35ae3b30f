"""Training of the CPN and CCN, their evaluation against the exact check, and the weights manifest."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from collect.teleop.collision.nets import CollisionNets, Normaliser, write_runtime_copy
from collect.teleop.collision.runtime import CollisionCorrector, correction_check, manifest_hash
from collect.teleop.collision.structure import chain_angles, groups_to_meta, model_hash, pair_groups
from collect.train.collision_data import KINDS, Dataset, cpu_workers, generate, twin_groups, with_twins

# The options of `collect train-collision train` that a TrainConfig field stands for (for messages).
OPTION_OF = {
    "hidden": "--hidden",
    "layers": "--layers",
    "cpn_members": "--cpn-members",
    "cpn_epochs": "--cpn-epochs",
    "cpn_pair_epochs": "--cpn-pair-epochs",
    "ccn_epochs": "--ccn-epochs",
    "ccn_lr": "--ccn-lr",
    "cpn_lr": "--cpn-lr",
    "grid": "--beta",
    "ccn_penalty": "--ccn-penalty",
    "ccn_margin_logit": "--ccn-margin",
    "ccn_cpn_inputs": "--ccn-cpn-inputs",
    "ccn_samples": "--ccn-samples",
    "ccn_target_margin_mm": "--ccn-target-margin",
    "ccn_warm": "--ccn-warm",
    "distance_weight": "--distance-weight",
    "cpn_far_keep": "--cpn-far-keep",
    "cpn_retrain": "--cpn-group",
    "cpn_warm": "--cpn-warm",
    "threads": "--threads",
    "workers": "--workers",
    "cpn_group_hidden": "--cpn-group-hidden",
    "ccn_hidden": "--ccn-hidden",
}


class TrainConfigError(ValueError):
    """A training option that cannot work; the message names the command-line option."""


@dataclass
class TrainConfig:
    """How the CPN and CCN are trained. The defaults are the shipped recipe's; what was measured
    for each choice is in docs/experiments/2026-12-hand-nets-training-options.md."""

    hidden: int = 128  # each pair group's MLP width
    cpn_group_hidden: tuple = ()  # ((group, width), ...), 0-based: these groups' MLPs at their own width
    layers: int = 3
    cpn_members: int = 1  # MLPs per two-finger group, trained apart, logits averaged
    ccn_hidden: int | None = 64  # the CCN's width (None: hidden); it runs on every predicted frame
    chain_angles: bool = False  # features: sin/cos of the chain angles instead of each joint's own
    cpn_epochs: int = 20  # per group moved by one finger
    cpn_pair_epochs: int | None = 60  # per group moved by two fingers, where the errors are (None: cpn_epochs)
    ccn_epochs: int = 60
    batch: int = 1024
    ccn_lr: float = 3e-3  # the CCN's peak rate (one-cycle)
    cpn_lr: float = 1e-2  # the CPN's peak rate (one-cycle)
    seed: int = 0
    grid: tuple = ((1.0, 0.003), (1.0, 0.01))  # (alpha, beta) of the CCN's loss alpha * MSE + beta * penalty
    # The CCN's penalty on the CPN's largest logit z at q_hat: "hinge" relu(z + margin) or "softplus".
    ccn_penalty: str = "hinge"
    ccn_margin_logit: float = 1.2  # logits; with the distance term, 1.2 * distance_scale_mm = 0.6 mm
    ccn_steps: int = 3  # runtime: CCN re-applied while the CPN calls the hand colliding or barely free
    # Each group's correction scaled by sigmoid(its CPN logit + offset): a group deep in free space stays put.
    ccn_gate_offset: float | None = 2.0  # None: no gate
    ccn_cpn_inputs: float | None = 10.0  # the CCN also reads its group's CPN logits, clipped to +- this (None: q alone)
    ccn_samples: int = 300000  # colliding and near-boundary rows the CCN trains on
    # The CCN's MSE pulls toward the exact nearest configuration this far from contact (mm) instead
    # of toward its input (None: the paper's loss).
    ccn_target_margin_mm: float | None = None
    ccn_warm: bool = False  # the CCN goes on fitting from a trained one (train_all's ccn_init)
    min_free_frac: float = 0.99  # grid choice: least deviation among those whose first CCN step is this often free
    # Near the boundary (|d| < distance_clip_mm) each group's logit is also fitted to -d / distance_scale_mm
    # (Huber), so the CPN learns how far a hand is from contact, not only which side it is on.
    distance_weight: float = 0.3
    distance_scale_mm: float = 0.5
    distance_clip_mm: float = 5.0
    # A group trains on its samples within cpn_far_mm of its own boundary and a weighted cpn_far_keep
    # share of the others: its cost is what its near-boundary data holds, not the whole set.
    cpn_far_keep: float = 0.1
    cpn_far_mm: float = 10.0
    cpn_twins: bool = True  # twin groups (the same geometry on other joints) share one MLP, fitted on both
    cpn_retrain: tuple = ()  # with a trained CPN given: these groups (0-based) are trained again, the rest kept
    cpn_warm: bool = False  # with cpn_retrain: those groups start from the kept MLPs instead of afresh
    threads: int = 1  # torch's CPU threads (these matmuls are too small to split)
    workers: int | None = None  # processes fitting groups and grid points side by side (None: one per core)
    standardise_features: bool = True  # folded into the first layer: free at runtime

    def validate(self, *, cpn_from: bool = False, keep_ccn: bool = False, n_groups: int | None = None) -> None:
        """Refuse options that cannot work together, before any data is read. ``cpn_from``: a
        trained CPN is given; ``keep_ccn``: its CCN is kept; ``n_groups``: the hand's pair groups."""

        def bad(field: str, why: str):
            raise TrainConfigError(f"{OPTION_OF.get(field, field)} {why}")

        for field in ("ccn_lr", "cpn_lr"):
            if not getattr(self, field) > 0:
                bad(field, f"must be > 0, got {getattr(self, field)}")
        if any(not (b > 0) for _, b in self.grid):
            bad("grid", f"each beta must be > 0, got {[b for _, b in self.grid]}")
        for field in ("threads", "cpn_members", "ccn_samples", "hidden", "layers"):
            if getattr(self, field) < 1:
                bad(field, f"must be >= 1, got {getattr(self, field)}")
        if self.workers is not None and self.workers < 1:
            bad("workers", f"must be >= 1, got {self.workers}")
        if not 0 < self.cpn_far_keep <= 1:
            bad("cpn_far_keep", f"must be in (0, 1], got {self.cpn_far_keep}")
        for field in ("ccn_cpn_inputs", "ccn_margin_logit", "distance_weight", "ccn_target_margin_mm"):
            v = getattr(self, field)
            if v is not None and not v >= 0:
                bad(field, f"must be >= 0, got {v}")
        if self.ccn_penalty not in CCN_PENALTIES:
            bad("ccn_penalty", f"must be {' or '.join(CCN_PENALTIES)}, got {self.ccn_penalty!r}")
        if self.cpn_retrain and not cpn_from:
            bad("cpn_retrain", "retrains groups of a trained CPN: name it with --cpn-from")
        if self.cpn_warm and not self.cpn_retrain:
            bad("cpn_warm", "goes on fitting the groups named by --cpn-group: name them")
        if keep_ccn and not (cpn_from and (self.cpn_retrain or self.cpn_members > 1)):
            raise TrainConfigError(
                "--keep-ccn keeps --cpn-from's CCN beside CPN groups or members trained here: "
                "give --cpn-from with --cpn-group (or --cpn-members)"
            )
        if self.ccn_warm and (not cpn_from or keep_ccn):
            bad(
                "ccn_warm",
                "goes on fitting --cpn-from's CCN: give --cpn-from, and not --keep-ccn (which trains no CCN)",
            )
        groups = [g for g, _ in self.cpn_group_hidden]
        if len(set(groups)) != len(groups):
            bad("cpn_group_hidden", "names a group twice")
        if any(w < 1 for _, w in self.cpn_group_hidden):
            bad("cpn_group_hidden", "needs widths >= 1")
        if groups and cpn_from and not set(groups) <= set(self.cpn_retrain):
            bad(
                "cpn_group_hidden",
                "with --cpn-from: the groups made wider are trained again; name them with --cpn-group",
            )
        if n_groups is not None:
            for field, gs in (("cpn_group_hidden", groups), ("cpn_retrain", self.cpn_retrain)):
                if any(not 0 <= g < n_groups for g in gs):
                    bad(
                        field,
                        f"must be 1..{n_groups} (this hand's pair groups), got {', '.join(str(g + 1) for g in gs)}",
                    )


def binary_metrics(pred: np.ndarray, truth: np.ndarray) -> dict:
    pred, truth = np.asarray(pred, bool), np.asarray(truth, bool)
    tp, tn = np.sum(pred & truth), np.sum(~pred & ~truth)
    fp, fn = np.sum(pred & ~truth), np.sum(~pred & truth)
    tpr = tp / max(1, tp + fn)
    tnr = tn / max(1, tn + fp)
    return {
        "n": int(len(truth)),
        "accuracy": float((tp + tn) / max(1, len(truth))),
        "balanced_accuracy": float((tpr + tnr) / 2),
        "precision": float(tp / max(1, tp + fp)),
        "recall": float(tpr),
        "positive_frac": float(truth.mean()) if len(truth) else 0.0,
    }


def _progress(desc: str, total: int, enabled: bool):
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    if not enabled:
        return None
    p = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.completed}/{task.total}"),
        TimeRemainingColumn(),
        transient=True,
    )
    p.start()
    p.add_task(desc, total=total)
    return p


def fit(net, n: int, batch_loss, epochs: int, lr: float, batch: int, desc: str, show: bool) -> list[float]:
    """AdamW + one-cycle schedule over shuffled mini-batches; ``batch_loss(indices)`` gives the loss."""
    import torch

    # Saturated SiLU units give denormal floats, which the CPU computes slowly: flush them to zero
    # (a flag of the whole process, so it is cleared again when training ends).
    torch.set_flush_denormal(True)
    try:
        return _fit_loop(net, n, batch_loss, epochs, lr, batch, desc, show)
    finally:
        torch.set_flush_denormal(False)


def _fit_loop(net, n, batch_loss, epochs, lr, batch, desc, show) -> list[float]:
    import torch

    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-5)
    steps = epochs * ((n + batch - 1) // batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=max(1, steps))
    bar = _progress(desc, epochs, show)
    losses = []
    for _ in range(epochs):
        perm = torch.randperm(n)
        total = 0.0
        for i in range(0, n, batch):
            idx = perm[i : i + batch]
            loss = batch_loss(idx)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            total += loss.item() * len(idx)
        losses.append(total / n)
        if bar:
            bar.update(bar.task_ids[0], advance=1, description=f"{desc} loss {losses[-1]:.5f}")
    if bar:
        bar.stop()
    return losses


def train_cpn(
    train: Dataset,
    cfg: TrainConfig,
    norm: Normaliser,
    groups,
    show: bool = True,
    log=print,
    chain=None,
    keep=None,
    twins: dict[int, int] | None = None,
    retrain: tuple[int, ...] | None = None,
) -> tuple:
    """BCE on each group's link labels (``Dataset.group_labels``). ``chain``: the
    ``structure.chain_angles`` of the hand, for the features (None: each joint's own angle).

    The groups share no weights and the loss is a sum over them, so each group's MLP is fitted on
    its own (``GroupedMLP.group``): ``cfg.cpn_epochs`` for a finger against the palm or itself,
    ``cfg.cpn_pair_epochs`` for two fingers, whose 8-joint boundaries hold most of the errors and
    were still underfitted at 20 epochs (measured on the benchmark's near-boundary set).

    ``keep``: a trained CPN whose MLPs become the first ones of this one (same width and depth);
    only the further ensemble members (``cfg.cpn_members``) are trained, on ``train``.

    ``retrain`` (with ``keep``): these groups' MLPs (0-based, every member of each) are trained
    again on ``train``; the kept CPN's other MLPs are kept bit for bit. A group and its twin are
    one MLP, so naming either retrains both. For data made near some groups only
    (``generate --boundary-group``), whose other groups would gain nothing from it. With
    ``cfg.cpn_warm`` they start from the kept MLPs (weights and feature scaling) and go on fitting.

    ``twins``: {twin: group} (``collision_data.twin_groups``): each twin's MLPs are copies of its
    group's, which are fitted on both groups' samples, the twin's with its joints in the group's
    places."""
    import torch

    from collect.train.grouped_mlp import build_cpn, ensemble_members, widen

    if train.group_labels is None:
        raise ValueError(
            "the training data has no per-group labels (made by an older generator); "
            "run `collect train-collision generate` again"
        )
    torch.manual_seed(cfg.seed)
    x = torch.from_numpy(norm.to_unit(train.q.astype(np.float32)))
    # The labels and distances stay in the data's own arrays (bool, float64) until a job takes its
    # group's rows (job_data): as float32 tensors of every group at once they were another ~2 GB
    # on 3.58M samples (10 groups, 8 slots), and the CPN's groups are fitted one at a time anyway.
    member_of = ensemble_members(groups, cfg.cpn_members)
    kept = 0 if keep is None else len(keep.member_of)
    twin_of = dict(twins or {})  # twin -> the group whose MLPs it copies
    twin_in = {a: b for b, a in twin_of.items()}
    if cfg.cpn_warm and retrain is None:
        raise ValueError("cpn_warm continues the fit of retrained groups: name them (cpn_retrain)")
    if retrain is not None:
        if keep is None:
            raise ValueError("retraining some CPN groups needs the trained CPN that holds the others")
        bad = [g for g in retrain if not 0 <= g < len(groups)]
        if bad or not retrain:
            raise ValueError(f"the groups to retrain must be 1..{len(groups)}, got {[g + 1 for g in retrain]}")
        retrain = set().union(*(with_twins(g, twin_of) for g in retrain))
    if keep is not None:
        if keep.member_of.tolist() != member_of[:kept] or (kept >= len(member_of) and retrain is None):
            raise ValueError(
                f"the kept CPN's MLPs (groups {keep.member_of.tolist()}) are not the first of "
                f"{cfg.cpn_members} members per two-finger group: nothing to add"
            )
        chain = keep.chain[:-1, :-1].numpy()
    # The MLPs taken from ``keep`` as they are: all of its own, or those of the groups not retrained.
    kept_mlps = {k for k in range(kept) if retrain is None or member_of[k] not in retrain}
    widths = cpn_widths(cfg, member_of, twin_of, keep, kept_mlps)
    net = build_cpn(groups, widths, cfg.layers, norm.lower, norm.upper, chain, member_of=member_of)
    if cfg.standardise_features:
        net.fit_feature_scale(x)
    for k in range(kept) if cfg.cpn_warm else kept_mlps:  # warm: the retrained ones go on from the kept fit too
        sub = keep.group(k)
        # Warm at a larger width: the kept MLP widened (its function unchanged), then fitted on.
        net.set_group(k, sub if sub.widths == [widths[k]] else widen(sub, widths[k], seed=cfg.seed * 1000 + k))
    if tuple(train.group_labels.shape[1:]) != (len(groups), net.valid.shape[1]):
        raise ValueError(
            f"the training data's group labels {tuple(train.group_labels.shape[1:])} do not fit this "
            f"hand's groups {(len(groups), net.valid.shape[1])}: generate the data for this model"
        )
    use_distance = cfg.distance_weight > 0
    if use_distance:
        if train.group_distance is None:
            raise ValueError(
                "the distance term (distance_weight > 0) needs the data's per-group distances: run "
                "`collect train-collision generate --distance`, or train with --distance-weight 0"
            )
        if cfg.distance_clip_mm > train.distance_range * 1e3:
            raise ValueError(
                f"the distance term reads distances up to {cfg.distance_clip_mm} mm from contact, but "
                f"the data's are exact only to {train.distance_range * 1e3:g} mm"
            )

    def label(k):  # "CPN group 5/10", and for a further member of it "CPN group 5/10 member 2"
        g, member = member_of[k], member_of[: k + 1].count(member_of[k])
        return f"CPN group {g + 1}/{len(groups)}" + (f" member {member}" if member > 1 else "")

    def job_data(g, k, n_slots):  # one group's samples for MLP k: rows, labels, distance targets, weights
        rows, weight = cpn_rows(train, g, cfg, k)
        labels = train.group_labels[rows, g : g + 1, :n_slots].astype(np.float32)
        target = near = None
        if use_distance:
            d_mm = train.group_distance[rows, g].astype(np.float32) * np.float32(1e3)
            near = (np.abs(d_mm) < cfg.distance_clip_mm).astype(np.float32)
            target = -d_mm / np.float32(cfg.distance_scale_mm)
        return rows, labels, target, near, np.ones(len(rows), np.float32) if weight is None else weight

    jobs = []
    for k, g in enumerate(member_of):  # k: the MLP (an ensemble's members each on their own), g: its group
        if k in kept_mlps or g in twin_of:
            continue
        grp = groups[g]
        n_slots = len(grp.links)
        epochs = cfg.cpn_pair_epochs if grp.branches > 1 and cfg.cpn_pair_epochs else cfg.cpn_epochs
        rows, yk, tk, nk, wk = job_data(g, k, n_slots)
        job = {"g": k, "sub": net.group(k), "epochs": epochs, "rows": rows, "desc": label(k), "twin_rows": None}
        if g in twin_in:  # the twin's samples too, its joints read in this group's places
            b = twin_in[g]
            rows_b, yb, tb, nb, wb = job_data(b, k + len(member_of), n_slots)
            yk, wk = np.concatenate([yk, yb]), np.concatenate([wk, wb])
            tk, nk = (None, None) if tk is None else (np.concatenate([tk, tb]), np.concatenate([nk, nb]))
            job.update(twin_rows=rows_b, twin_joints=(list(grp.joints), list(groups[b].joints)))
        job.update(y=yk, target=tk, near=nk, weight=None if np.all(wk == 1.0) else wk)
        jobs.append(job)
    # The longest first, so that the workers finish together.
    jobs.sort(key=lambda j: -j["epochs"])
    first, last = 0.0, 0.0
    for k, state, losses in _map_jobs(_train_cpn_group, jobs, {"x": x.numpy()}, cfg, show, "CPN groups"):
        sub = net.group(k)
        sub.load_state_dict(state)
        net.set_group(k, sub)
        first, last = first + losses[0] / len(jobs), last + losses[-1] / len(jobs)
        log(
            f"{label(k)} (joints {list(groups[member_of[k]].joints)}): loss {losses[0]:.4f} -> {losses[-1]:.4f} "
            f"over {len(losses)} epochs"
        )
    for k, g in enumerate(member_of):  # a twin's MLPs: copies of its group's, member for member
        if k in kept_mlps or g not in twin_of:
            continue
        rank = [j for j, m in enumerate(member_of) if m == g].index(k)
        source = [j for j, m in enumerate(member_of) if m == twin_of[g]][rank]
        net.set_group(k, net.group(source))
        log(f"{label(k)} (joints {list(groups[g].joints)}): the MLP of {label(source)}, its twin, fitted on both")
    return net, [first, last]


def cpn_widths(
    cfg: TrainConfig, member_of: list[int], twin_of: dict[int, int], keep=None, kept_mlps: set[int] = frozenset()
) -> list[int]:
    """Each CPN MLP's width: ``cfg.cpn_group_hidden``'s for its group (or its twin's: one MLP), else
    the kept CPN's for an MLP it had, else ``cfg.hidden``. An MLP kept as it is keeps its width."""
    n_groups = max(member_of) + 1
    wide = {}
    for g, h in cfg.cpn_group_hidden:
        if not 0 <= g < n_groups or int(h) < 1:
            raise ValueError(
                f"cpn_group_hidden: group {g + 1} at width {h}: the groups are 1..{n_groups}, a width >= 1"
            )
        for same in with_twins(g, twin_of):
            wide[same] = int(h)
    kept = 0 if keep is None else len(keep.member_of)
    widths = []
    for k, g in enumerate(member_of):
        h = wide.get(g, keep.widths[k] if k < kept else cfg.hidden)
        if k in kept_mlps and h != keep.widths[k]:
            raise ValueError(
                f"CPN group {g + 1} is kept as it is, {keep.widths[k]} wide: retrain it "
                f"(cpn_retrain, --cpn-group {g + 1}) to make it {h} wide"
            )
        widths.append(h)
    return widths


def cpn_rows(train: Dataset, g: int, cfg: TrainConfig, k: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The samples group ``g``'s MLP ``k`` trains on, and their loss weights (``cpn_far_keep``):
    (rows, weights), or (all rows, None) when every sample is used."""
    n = len(train.q)
    if train.group_distance is None or cfg.cpn_far_keep >= 1.0:
        return np.arange(n), None
    if not 0.0 < cfg.cpn_far_keep:
        raise ValueError(f"cpn_far_keep must be in (0, 1], got {cfg.cpn_far_keep}")
    if cfg.cpn_far_mm > train.distance_range * 1e3:
        raise ValueError(
            f"cpn_far_mm {cfg.cpn_far_mm} mm: the data's distances are exact only to {train.distance_range * 1e3:g} mm"
        )
    # (A sample at the data's range reads the range itself: far, even through float32 rounding.)
    far = np.abs(train.group_distance[:, g]) * 1e3 >= cfg.cpn_far_mm * (1 - 1e-6)
    rng = np.random.default_rng([cfg.seed, k])  # the MLP's own draw, whatever process runs it
    rows = np.flatnonzero(~far | (rng.random(n) < cfg.cpn_far_keep))
    weight = np.where(far[rows], 1.0 / cfg.cpn_far_keep, 1.0).astype(np.float32)
    return rows, weight


_WORKER: dict = {}  # a training worker's shared inputs (set once per process by _init_worker)


def _init_worker(shared: dict, cfg: TrainConfig) -> None:
    import torch

    torch.set_num_threads(cfg.threads)
    _WORKER.update({k: torch.from_numpy(v) for k, v in shared.items()}, cfg=cfg)


def _map_jobs(fn, jobs: list[dict], shared: dict, cfg: TrainConfig, show: bool, what: str):
    """``fn(job)`` for each job, on ``cfg.workers`` processes (in this one when 1), yielding results
    as they finish; ``shared``: numpy arrays every job reads (sent once per process, as tensors in
    ``_WORKER``). Each job seeds its own generator, so the result does not depend on how many
    workers there are or in which order they finish (checked by a test)."""
    workers = min(cpu_workers(cfg.workers), len(jobs))
    if workers <= 1:
        _init_worker(shared, cfg)
        try:
            for job in jobs:
                yield fn({**job, "show": show})
        finally:
            _WORKER.clear()
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    # spawn, not fork: a forked child of a process that has started torch's threads can deadlock.
    bar = _progress(f"{what}: {len(jobs)} on {workers} processes", len(jobs), show)
    with ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn"), initializer=_init_worker, initargs=(shared, cfg)
    ) as pool:
        futures = [pool.submit(fn, {**job, "show": False}) for job in jobs]
        try:
            for fut in as_completed(futures):
                if bar:
                    bar.update(bar.task_ids[0], advance=1)
                yield fut.result()
        finally:
            for fut in futures:  # on a failure, the jobs not yet started are not started
                fut.cancel()
            if bar:
                bar.stop()


def _train_cpn_group(job: dict):
    """One CPN MLP fitted alone (a worker's job): (its index, state_dict, losses). The index, not
    its group, seeds the shuffling, so an ensemble's members see the data in different orders."""
    import torch

    cfg, x = _WORKER["cfg"], _WORKER["x"]
    g, sub = job["g"], job["sub"]
    yg = torch.from_numpy(job["y"])
    target = None if job["target"] is None else torch.from_numpy(job["target"])
    near = None if job["near"] is None else torch.from_numpy(job["near"])
    # Its samples (cpn_far_keep), then its twin group's with the twin's joints in this group's
    # places (train_cpn's twins): y, target, near and weight are theirs, in that order.
    xs = x[torch.from_numpy(job["rows"])]
    if job["twin_rows"] is not None:
        xt = x[torch.from_numpy(job["twin_rows"])]
        mine, theirs = job["twin_joints"]
        xt[:, mine] = xt[:, theirs]
        xs = torch.cat([xs, xt])
    weight = None if job["weight"] is None else torch.from_numpy(job["weight"])
    n_slots = yg.shape[2]

    def batch_loss(idx):
        z = sub(xs[idx])[:, :, :n_slots]
        if weight is None:
            loss = torch.nn.functional.binary_cross_entropy_with_logits(z, yg[idx])
        else:  # per sample, then weighted: the far samples kept stand for those left out
            bce = torch.nn.functional.binary_cross_entropy_with_logits(z, yg[idx], reduction="none").mean(dim=(1, 2))
            loss = (bce * weight[idx]).mean()
        if target is not None:
            fit = torch.nn.functional.smooth_l1_loss(z.amax(dim=2)[:, 0], target[idx], reduction="none") * near[idx]
            loss = loss + cfg.distance_weight * (fit if weight is None else fit * weight[idx]).mean()
        return loss

    torch.manual_seed(cfg.seed * 1000 + g)  # the group's own shuffling, whatever process runs it
    losses = fit(sub, len(xs), batch_loss, job["epochs"], cfg.cpn_lr, cfg.batch, job["desc"], job["show"])
    return g, sub.state_dict(), losses


def _train_ccn_point(job: dict):
    """One point of the CCN grid (a worker's job): (index, CCN, losses)."""
    ccn, losses = train_ccn(
        job["train"],
        job["cpn"],
        _WORKER["cfg"],
        job["norm"],
        job["groups"],
        job["alpha"],
        job["beta"],
        job["show"],
        job.get("target"),
        job.get("init"),
    )
    return job["i"], ccn, losses


CCN_PENALTIES = ("softplus", "hinge")  # ccn_penalty's forms (TrainConfig.ccn_penalty, --ccn-penalty)


def ccn_penalty(z, cfg: TrainConfig) -> torch.Tensor:
    """The CCN's penalty on the CPN's largest logit ``z`` at q_hat (torch, per sample).

    The paper's penalty is the CPN's collision probability of q_hat. Its sigmoid saturates deep
    inside collision (no gradient where the correction is needed most), so the same evidence is
    used in a form that does not: softplus(z + margin) = -log(1 - p) with a margin, or
    relu(z + margin), a hinge. With the CPN's distance term, z near the boundary is
    -d / distance_scale_mm, so the hinge is exactly zero once q_hat is margin * distance_scale_mm
    inside free space: beyond that only the MSE acts, and it pulls the output back toward that
    level set. Softplus never stops pushing, and its outputs settle wherever its tail and the MSE
    balance: on the retarget benchmark the hinge moved less than softplus, as often collision-free
    (docs/experiments/2026-12-hand-nets-training-options.md, ``ccn_penalty``)."""
    import torch

    z = z + cfg.ccn_margin_logit
    if cfg.ccn_penalty == "hinge":
        return torch.relu(z)
    if cfg.ccn_penalty == "softplus":
        return torch.nn.functional.softplus(z)
    raise ValueError(f"ccn_penalty must be one of {CCN_PENALTIES}, got {cfg.ccn_penalty!r}")


def train_ccn(
    train: Dataset,
    cpn,
    cfg: TrainConfig,
    norm: Normaliser,
    groups,
    alpha: float,
    beta: float,
    show: bool = True,
    target: np.ndarray | None = None,
    init: dict | None = None,
) -> tuple:
    """The CCN reads the same features as the CPN (its chain angles). ``target``: per row, the
    configuration its output is pulled toward by the MSE (``ccn_targets``: the exact nearest one
    clear of contact); None: the row itself, the paper's alpha * MSE(q_hat, q). ``init``: a trained
    CCN's file state of the same layout (its feature scaling too) to go on fitting from."""
    import torch

    from collect.train.grouped_mlp import apply_correction, build_ccn, cpn_input_features

    torch.manual_seed(cfg.seed + 1)
    for p in cpn.parameters():
        p.requires_grad_(False)
    x = torch.tensor(norm.to_unit(train.q.astype(np.float32)))
    with torch.no_grad():  # the CPN's logits at the inputs, once, for the gate and the CCN's inputs
        z_in = torch.cat([cpn(x[i : i + 8192]) for i in range(0, len(x), 8192)])
    # Each group's gate: the CPN's collision probability at the input.
    gate = (
        torch.ones(len(x), cpn.valid.shape[0])
        if cfg.ccn_gate_offset is None
        else torch.sigmoid(z_in.amax(dim=2) + cfg.ccn_gate_offset)
    )
    # Each group's CPN logits at the input, as the runtime has them.
    extra = None if cfg.ccn_cpn_inputs is None else cpn_input_features(z_in, cfg.ccn_cpn_inputs)
    net = build_ccn(
        groups,
        cfg.ccn_hidden or cfg.hidden,
        cfg.layers,
        norm.lower,
        norm.upper,
        cpn.chain[:-1, :-1].numpy(),
        cpn_inputs=extra is not None,
    )
    if init is not None:
        try:
            net.load_file_state(init)
        except (RuntimeError, KeyError, ValueError) as exc:  # load_state_dict's size mismatch is a RuntimeError
            raise ValueError(
                "the CCN to start from has another layout than this run's (its width, "
                f"its CPN inputs, the hand's groups): {str(exc).splitlines()[0]}"
            ) from exc
    elif cfg.standardise_features:
        net.fit_feature_scale(x, extra=extra)
    half = torch.tensor(norm.half)
    x_target = x if target is None else torch.tensor(norm.to_unit(np.asarray(target, np.float32)))
    if x_target.shape != x.shape:
        raise ValueError(f"CCN targets {tuple(x_target.shape)} for {tuple(x.shape)} training rows")

    def batch_loss(idx):
        u = x[idx]
        u_hat = apply_correction(net, u, gate[idx], None if extra is None else extra[idx])
        mse = (((u_hat - x_target[idx]) * half) ** 2).mean()  # in rad^2
        pen = ccn_penalty(cpn(u_hat).amax(dim=(1, 2)), cfg).mean()
        return alpha * mse + beta * pen

    losses = fit(net, len(x), batch_loss, cfg.ccn_epochs, cfg.ccn_lr, cfg.batch, f"CCN a={alpha} b={beta}", show)
    return net, losses


def ccn_training_set(train: Dataset, cfg: TrainConfig) -> Dataset:
    """What the CCN learns from: the colliding and near-boundary samples, ``cfg.ccn_samples`` of them
    drawn with ``cfg.seed``."""
    keep = np.flatnonzero(train.any | (train.kind == KINDS["boundary"]))
    if len(keep) > cfg.ccn_samples:
        keep = np.sort(np.random.default_rng(cfg.seed).choice(keep, cfg.ccn_samples, replace=False))
    return Dataset(
        train.q[keep],
        train.labels[keep],
        train.kind[keep],
        train.distance[keep] if len(train.distance) else train.distance,
        train.links,
        train.seed,
    )


def ccn_targets(
    ds: Dataset,
    margin_m: float,
    urdf_path: str | None = None,
    workers: int | None = None,
    cache: Path | None = None,
    show: bool = True,
    log=print,
) -> np.ndarray:
    """The exact nearest configuration at least ``margin_m`` from contact for every row of ``ds``
    (``projection.project_many``; the row itself where it already is). ``cache``: a file that keeps
    them (~20-40 ms a row on one core of this VM, ~0.15-0.4 s for the deepest): read when it was made from the same rows
    and margin, written otherwise."""
    from collect.train.projection import project_many

    digest = ds.digest()
    if cache is not None and Path(cache).exists():
        try:
            with np.load(cache, allow_pickle=False) as z:
                same = str(z["rows_digest"]) == digest and float(z["margin_m"]) == margin_m
                target = z["target"] if same else None
        except Exception as exc:
            raise ValueError(f"{cache}: not a CCN targets file ({type(exc).__name__}: {exc})") from exc
        if target is not None and target.shape == ds.q.shape:
            log(f"CCN targets: {cache} (made from these {len(ds.q)} rows at {margin_m * 1e3:g} mm)")
            return target
        log(f"CCN targets: {cache} was made from other rows or another margin; computing them again")
    bar = _progress(f"CCN targets (exact projection, {margin_m * 1e3:g} mm)", len(ds.q), show)

    def progress(done, total):
        if bar:
            bar.update(bar.task_ids[0], completed=done)

    t0 = time.time()
    try:
        target = project_many(ds.q, margin_m, urdf_path, workers, progress)
    finally:
        if bar:
            bar.stop()
    log(f"CCN targets: {len(ds.q)} rows projected in {time.time() - t0:.0f} s")
    if cache is not None:
        Path(cache).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(cache).with_suffix(".partial.npz")
        np.savez(tmp, rows_digest=digest, margin_m=margin_m, target=target)
        tmp.replace(cache)
    return target


CCN_SETS = ("boundary", "glove")  # what a teleop stream collides with; uniform hands are rarer


VALIDATION_SIZE = 4000


def validation_sets(seed: int = 0, urdf_path: str | None = None) -> dict[str, Dataset]:
    """Fresh near-boundary, uniform and glove-like hands, seeded apart from the training data's
    seeds, on which ``evaluate`` reports the manifest's metrics."""
    return {
        "boundary": generate(0, VALIDATION_SIZE, 0, seed=seed + 101, urdf_path=urdf_path),
        "uniform": generate(VALIDATION_SIZE, 0, 0, seed=seed + 102, urdf_path=urdf_path),
        "glove": generate(0, 0, VALIDATION_SIZE, seed=seed + 103, urdf_path=urdf_path),
    }


def evaluate(nets: CollisionNets, hand, sets: dict[str, Dataset], cpn: bool = True) -> dict:
    """CPN metrics per held-out set; CCN exact collision-free rate and deviation on the colliding
    inputs of the near-boundary and glove-like sets."""
    out = {}
    for name, ds in sets.items():
        if cpn:
            pred = np.array([nets.predicts_collision(q) for q in ds.q])
            out[f"cpn_{name}"] = binary_metrics(pred, ds.any)
    colliding = np.concatenate([ds.q[ds.any] for name, ds in sets.items() if name in CCN_SETS])
    out["ccn"], _ = ccn_metrics(nets, hand, colliding)
    return out


def ccn_metrics(nets: CollisionNets, hand, colliding: np.ndarray) -> tuple[dict, np.ndarray]:
    """The CCN on colliding inputs, judged by the exact check: its rates and deviation, and what
    the runtime's corrector makes of them; also the CCN's outputs (after its steps), per input."""
    fixed = np.array([nets.correct(q) for q in colliding]).reshape(len(colliding), -1)
    free = np.array([not hand.in_collision(q) for q in fixed])
    # The runtime's fast path sends one CCN step (refined on the exact check); more steps cost two
    # net calls each, so how often the first step is already free sets the latency tail.
    first = np.array([not hand.in_collision(nets.correct(q, max_steps=1)) for q in colliding])
    dev = np.linalg.norm(fixed - colliding, axis=1)
    # The runtime's corrector on the same inputs (CCN step, then the exact line search on the hand
    # grown by runtime.CLEARANCE_M, as the rig runs it): how often it is done without more CCN
    # steps, and how far what it sends moves.
    corrector = CollisionCorrector(nets, correction_check(hand))
    sent = np.array([corrector.correct(q) for q in colliding])
    n = max(1, len(colliding))
    metrics = {
        "n": int(len(colliding)),
        "collision_free_frac": float(free.mean()) if len(free) else 0.0,
        "first_step_free_frac": float(first.mean()) if len(first) else 0.0,
        "fast_path_frac": 1.0 - corrector.slow / n if len(colliding) else 0.0,  # as its neighbours
        "mean_deviation_rad": float(dev.mean()) if len(dev) else 0.0,
        "runtime_mean_deviation_rad": float(np.linalg.norm(sent - colliding, axis=1).mean()) if len(sent) else 0.0,
    }
    return metrics, fixed


def choose_grid_point(grid: list[dict], cfg: TrainConfig) -> int:
    """The index of the CCN grid point to ship, judged by the exact collision rate of the CCN's
    first step (the runtime's fast path), then deviation: among the points whose first step is
    collision-free at least ``cfg.min_free_frac`` of the time, the least ``mean_deviation_rad``;
    if none is, the most often free after one step. (The first step, not the up-to-ccn_steps
    result: the extra CCN steps cost two net calls each, so how often the runtime needs them sets
    the p99.)"""

    def key(i):
        ev = grid[i]
        ok = ev["first_step_free_frac"] >= cfg.min_free_frac
        return (ok, -ev["mean_deviation_rad"] if ok else ev["first_step_free_frac"])

    if not grid:
        raise ValueError("the CCN grid is empty")
    return max(range(len(grid)), key=key)


def retrain_record(cpn_record: dict, retrained: dict) -> dict:
    """``cpn_record`` (a CPN's manifest record) with ``retrained`` as its latest ``groups_retrained``;
    the records of earlier retrains are kept, oldest first, in ``groups_retrained_earlier``."""
    record = dict(cpn_record)
    earlier = list(record.pop("groups_retrained_earlier", []))
    for key in ("groups_retrained_before", "groups_retrained"):  # _before: a staged file's name for it
        if key in record:
            earlier.append(record.pop(key))
    return {**record, **({"groups_retrained_earlier": earlier} if earlier else {}), "groups_retrained": retrained}


def merge_cpn_groups(base: dict, takes: list[tuple[int, dict]]) -> tuple[dict, dict]:
    """One weights file from groups retrained side by side: ``base`` ({"payload", "manifest",
    "path"}, as the CLI's ``_load_cpn`` reads a file) with, for each ``(group, donor)`` of
    ``takes`` (group 1-based, donor as ``base``), that group's MLPs (every member, and its twin's,
    which is the same MLP) taken from the donor bit for bit; base's CCN and other MLPs stay.

    A group's MLP depends only on its own data, seed and index (``train_cpn``: the kept ones are
    kept bit for bit), so retraining groups 5 and 6 of a file in two processes, each ``train
    --cpn-from F --cpn-group N --keep-ccn``, and merging them gives what one process retraining
    both would on each one's data, on two cores and with each group's own data.
    Returns (payload, manifest without metrics); the manifest's ``groups_retrained`` lists each
    donor's record of its group (data, fit), the base's own records kept as earlier ones."""
    import copy

    import torch

    from collect.teleop.collision.structure import groups_from_meta
    from collect.train.grouped_mlp import build_cpn, cpn_from_payload

    meta = {k: v for k, v in base["payload"]["meta"].items() if k != "manifest_hash"}
    payload = copy.deepcopy(base["payload"])
    base_net = cpn_from_payload(payload)
    member_of = base_net.member_of.tolist()
    twins = {int(b): int(a) for b, a in base["manifest"]["cpn"].get("twins", {}).items()}  # twin -> group, 0-based
    n_groups = len(meta["groups"])
    records, taken = [], set()
    source = {}  # MLP -> the donor net it is taken from
    for group, donor in takes:
        where = donor["path"]
        if not 1 <= group <= n_groups:
            raise ValueError(f"group {group}: this hand's pair groups are 1..{n_groups}")
        donor_net = None
        if {k: v for k, v in donor["payload"]["meta"].items() if k != "manifest_hash"} == meta:
            donor_net = cpn_from_payload(donor["payload"])
        # The same MLPs reading the same features; a retrained group may have another width.
        if (
            donor_net is None
            or donor_net.member_of.tolist() != member_of
            or any(not torch.equal(getattr(donor_net, b), getattr(base_net, b)) for b in ("gather", "valid", "chain"))
            or len(donor_net.weights) != len(base_net.weights)
        ):
            raise ValueError(
                f"{where}: another CPN layout than {base['path']} (groups, width, members or CCN settings)"
            )
        record = donor["manifest"]["cpn"].get("groups_retrained")
        if not record or group not in record.get("groups", []):
            raise ValueError(
                f"{where}: group {group} was not retrained there (its manifest's groups_retrained: "
                f"{record.get('groups') if record else 'none'})"
            )
        g = group - 1
        group_set = with_twins(g, twins)
        if group_set & taken:
            raise ValueError(f"group {group} (or its twin) is taken twice")
        taken |= group_set
        source.update({k: donor_net for k, m in enumerate(member_of) if m in group_set})
        records.append(
            {**record, "groups": [group], "from": str(donor["manifest"]["cpn"].get("from")), "file": str(where)}
        )
    if not records:
        raise ValueError("nothing to merge: name at least one group and the file it was retrained in")
    widths = [source.get(k, base_net).widths[k] for k in range(len(member_of))]
    merged = build_cpn(
        groups_from_meta(meta["groups"]),
        widths,
        len(base_net.weights) - 1,
        meta["lower"],
        meta["upper"],
        base_net.chain[:-1, :-1].numpy(),
        member_of=member_of,
    )
    for k in range(len(member_of)):  # each MLP bit for bit from its file (features' scaling too)
        merged.set_group(k, source.get(k, base_net).group(k))
    payload["cpn"] = merged.file_state()
    m = dict(base["manifest"])
    m["cpn"] = retrain_record(m["cpn"], {"merged": records})
    m.pop("metrics", None)
    return payload, m


# The TrainConfig fields a manifest's train_config records; the CCN's among them.
TRAIN_CONFIG_KEYS = (
    "hidden",
    "cpn_group_hidden",
    "ccn_hidden",
    "layers",
    "cpn_members",
    "cpn_epochs",
    "cpn_pair_epochs",
    "cpn_lr",
    "ccn_epochs",
    "batch",
    "ccn_lr",
    "seed",
    "chain_angles",
    "distance_weight",
    "ccn_margin_logit",
    "ccn_penalty",
    "ccn_gate_offset",
    "ccn_cpn_inputs",
    "ccn_samples",
    "ccn_steps",
    "ccn_target_margin_mm",
    "ccn_warm",
    "cpn_far_keep",
    "cpn_far_mm",
    "cpn_twins",
    "standardise_features",
)
# What a record of CPN MLPs fitted on a given CPN (groups retrained, members added) says of the fit.
CPN_FIT_KEYS = (
    "cpn_group_hidden",
    "cpn_pair_epochs",
    "cpn_epochs",
    "batch",
    "cpn_lr",
    "distance_weight",
    "cpn_far_keep",
    "cpn_far_mm",
    "cpn_twins",
)
CCN_CONFIG_KEYS = (
    "ccn_hidden",
    "ccn_epochs",
    "ccn_lr",
    "ccn_margin_logit",
    "ccn_penalty",
    "ccn_gate_offset",
    "ccn_cpn_inputs",
    "ccn_samples",
    "ccn_steps",
    "ccn_target_margin_mm",
    "ccn_warm",
)


def config_value(cfg: TrainConfig, key: str) -> object:
    """A TrainConfig field as a manifest records it: groups 1-based, as the CLI and the logs name
    them (cpn_group_hidden: {"5": 256}), the rest as they are."""
    if key == "cpn_group_hidden":
        return {str(g + 1): int(h) for g, h in cfg.cpn_group_hidden}
    return getattr(cfg, key)


def _data_record(train: Dataset) -> dict:
    """What a manifest says of the data a net was fitted on."""
    return {
        "data_seed": train.seed,
        "train_samples": int(len(train.q)),
        "train_digest": train.digest(),
        **({"train_sources": train.sources} if train.sources else {}),
    }


def kept_ccn_record(path, manifest: dict) -> dict:
    """Where a kept CCN was trained: the file it comes from, that file's data digest and CCN
    settings; or, when that file had kept its CCN too, the record it carries (the file that trained
    the CCN, not the last one to copy it: that one's digest and settings are of its CPN's data and
    say nothing of the CCN's)."""
    if manifest.get("ccn_kept_from"):
        return dict(manifest["ccn_kept_from"])
    return {
        "path": str(path),
        "train_digest": manifest.get("train_digest"),
        "train_config": {k: manifest.get("train_config", {}).get(k) for k in CCN_CONFIG_KEYS},
        # a CCN that went on from another file's (ccn_warm): that fit's record too
        **({"ccn_warm_from": manifest["ccn_warm_from"]} if manifest.get("ccn_warm_from") else {}),
    }


def _save_with_kept_ccn(train, val, hand, cfg, out, cpn, cpn_record, kept, t0) -> dict:
    """The CPN trained here with the given file's CCN (its meta: alpha, beta, steps, gate, ...),
    evaluated as it is and saved; the manifest says whose CCN it is."""
    import torch

    meta = {k: v for k, v in kept["payload"]["meta"].items() if k != "manifest_hash"}
    if meta.get("groups") != groups_to_meta(pair_groups(hand, train.links)[0]) or meta.get("hidden") != cfg.hidden:
        raise ValueError(f"{kept['path']}: its CCN was trained for another CPN layout")
    payload = {"cpn": cpn.file_state(), "ccn": {k: v.clone() for k, v in kept["payload"]["ccn"].items()}, "meta": meta}
    metrics = evaluate(CollisionNets(payload), hand, val)
    km = kept["manifest"]
    manifest = {
        "model_hash": model_hash(hand),
        **_data_record(train),
        "cpn": cpn_record,
        # Trained on another CPN's logits: a stage, whose CCN `train --cpn-from` this file trains again.
        "ccn_kept_from": kept_ccn_record(kept["path"], km),
        "ccn_grid": [],
        "chosen": km.get("chosen", {"alpha": meta.get("alpha"), "beta": meta.get("beta")}),
        "metrics": metrics,
        "train_config": {k: config_value(cfg, k) for k in TRAIN_CONFIG_KEYS if k not in CCN_CONFIG_KEYS},
        "train_seconds": round(time.time() - t0, 1),
        "torch": torch.__version__,
    }
    return write_weights(payload, manifest, out)


def write_weights(payload: dict, manifest: dict, out: Path) -> dict:
    """The weights file (its meta holding the manifest's hash) and the manifest beside it."""
    import torch

    text = json.dumps(manifest, indent=2, default=float)
    # Hashed as it is read back (numpy numbers written as floats), so that the runtime's check of
    # the manifest beside a weights file (runtime.check_weights_fit) finds this file's.
    payload["meta"]["manifest_hash"] = manifest_hash(json.loads(text))
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, out)
    out.with_suffix(".json").write_text(text)
    write_runtime_copy(payload, out)  # what the control loop loads, without torch
    return manifest


def weights_payload(cpn, ccn, meta) -> dict:
    return {"cpn": cpn.file_state(), "ccn": ccn.file_state(), "meta": meta}


def train_all(
    train: Dataset,
    val: dict[str, Dataset],
    hand,
    cfg: TrainConfig,
    out: Path,
    show: bool = True,
    log=print,
    cpn=None,
    cpn_record: dict | None = None,
    urdf_path: str | None = None,
    ccn_targets_cache: Path | None = None,
    kept_ccn: dict | None = None,
    ccn_init: dict | None = None,
) -> dict:
    """Train the CPN (unless a trained one is given, with ``cpn_record``: how it was trained, for
    the manifest) and the CCN grid; save weights + manifest. ``urdf_path``: the hand's URDF (None:
    the project's model), for the processes that compute the CCN's targets; ``ccn_targets_cache``:
    where they are kept (``ccn_targets``). ``kept_ccn``: train no CCN, save the given CPN's file's
    (``{"payload": torch.load of it, "manifest": its manifest, "path": where it is}``) beside the
    CPN trained here: a stage whose CCN a later ``train --cpn-from`` it trains again, so that a
    CPN retrain does not pay for a CCN grid that is thrown away. ``ccn_init``: a file as
    ``kept_ccn`` is given, whose CCN every grid point starts from (``cfg.ccn_warm``)."""
    import torch

    torch.set_num_threads(cfg.threads)
    t0 = time.time()
    norm = Normaliser(hand.lower, hand.upper)
    groups, _ = pair_groups(hand, train.links)
    if cpn is None:
        chain = chain_angles(hand) if cfg.chain_angles else None
        twins = twin_groups(hand) if cfg.cpn_twins else {}
        cpn, cpn_losses = train_cpn(train, cfg, norm, groups, show, log, chain=chain, twins=twins)
        cpn_record = {
            "loss_first_last": [cpn_losses[0], cpn_losses[-1]],
            "trained_here": True,
            "twins": {str(b): a for b, a in twins.items()},
            **{
                k: config_value(cfg, k)
                for k in (
                    "hidden",
                    "cpn_group_hidden",
                    "layers",
                    "cpn_members",
                    "cpn_epochs",
                    "cpn_pair_epochs",
                    "batch",
                    "cpn_lr",
                    "seed",
                    "chain_angles",
                    "distance_weight",
                    "distance_scale_mm",
                    "distance_clip_mm",
                    "cpn_far_keep",
                    "cpn_far_mm",
                    "cpn_twins",
                    "standardise_features",
                )
            },
        }
    elif cpn_record is None:
        raise ValueError("a given CPN needs its training record for the manifest")
    elif cfg.cpn_retrain:  # the given CPN, with these groups' MLPs trained again here
        twins = twin_groups(hand) if cfg.cpn_twins else {}
        cpn, cpn_losses = train_cpn(
            train, cfg, norm, groups, show, log, keep=cpn, twins=twins, retrain=tuple(cfg.cpn_retrain)
        )
        cpn_record = retrain_record(
            cpn_record,
            {
                "groups": sorted(g + 1 for g in cfg.cpn_retrain),
                "loss_first_last": [cpn_losses[0], cpn_losses[-1]],
                "twins": {str(b): a for b, a in twins.items()},
                **{k: config_value(cfg, k) for k in CPN_FIT_KEYS + ("cpn_warm", "seed")},
                # The data these groups were fitted on: a later CCN-only run's manifest names its own.
                **_data_record(train),
            },
        )
        cpn_record["cpn_members"] = cfg.cpn_members
    elif cfg.cpn_members > 1:  # the given CPN's MLPs kept as the first members; the others trained here
        twins = twin_groups(hand) if cfg.cpn_twins else {}  # a twin's new member: a copy of its group's
        cpn, cpn_losses = train_cpn(train, cfg, norm, groups, show, log, keep=cpn, twins=twins)
        cpn_record = {
            **cpn_record,
            "cpn_members": cfg.cpn_members,
            "members_added": {
                "loss_first_last": [cpn_losses[0], cpn_losses[-1]],
                "seed": cfg.seed,
                "twins": {str(b): a for b, a in twins.items()},
                **{k: config_value(cfg, k) for k in CPN_FIT_KEYS},
            },
        }
    if kept_ccn is not None:
        return _save_with_kept_ccn(train, val, hand, cfg, out, cpn, cpn_record, kept_ccn, t0)
    # The CPN's decision threshold stays at p = 0.5 (logit 0): no other single or per-group threshold did better.
    meta = {
        "links": train.links,
        "lower": [float(v) for v in hand.lower],
        "upper": [float(v) for v in hand.upper],
        "threshold": 0.5,
        "hidden": cfg.hidden,
        "ccn_hidden": cfg.ccn_hidden or cfg.hidden,
        "layers": cfg.layers,
        "ccn_steps": cfg.ccn_steps,
        "ccn_gate_offset": cfg.ccn_gate_offset,
        "ccn_cpn_inputs": cfg.ccn_cpn_inputs,
        "groups": groups_to_meta(groups),
    }
    # Grid over (alpha, beta), judged on validation by the exact collision-free rate of the CCN's
    # first step, then deviation (choose_grid_point).
    colliding_train = ccn_training_set(train, cfg)
    target = None
    if cfg.ccn_target_margin_mm is not None:
        target = ccn_targets(
            colliding_train, cfg.ccn_target_margin_mm * 1e-3, urdf_path, cfg.workers, ccn_targets_cache, show, log
        )
    # The grid's points are independent (each seeds its own generator): trained side by side.
    if cfg.ccn_warm and ccn_init is None:
        raise ValueError("ccn_warm goes on fitting a trained CCN: give the file it is in (ccn_init)")
    init = ccn_init["payload"]["ccn"] if cfg.ccn_warm else None
    jobs = [
        {
            "i": i,
            "alpha": a,
            "beta": b,
            "train": colliding_train,
            "cpn": cpn,
            "norm": norm,
            "groups": groups,
            "target": target,
            "init": init,
        }
        for i, (a, b) in enumerate(cfg.grid)
    ]
    done = dict((i, (ccn, losses)) for i, ccn, losses in _map_jobs(_train_ccn_point, jobs, {}, cfg, show, "CCN grid"))
    grid, trained = [], []
    for i, (alpha, beta) in enumerate(cfg.grid):
        ccn, losses = done[i]
        nets = CollisionNets(weights_payload(cpn, ccn, meta))
        ev = evaluate(nets, hand, val, cpn=False)["ccn"]
        grid.append({"alpha": alpha, "beta": beta, **ev, "final_loss": losses[-1]})
        log(
            f"CCN alpha={alpha} beta={beta}: collision-free {ev['collision_free_frac']:.4f} "
            f"(after the first step {ev['first_step_free_frac']:.4f}; the runtime without extra steps "
            f"{ev['fast_path_frac']:.4f}), mean deviation {ev['mean_deviation_rad']:.4f} rad"
        )
        trained.append((ccn, alpha, beta))
    ccn, alpha, beta = trained[choose_grid_point(grid, cfg)]
    meta.update(alpha=alpha, beta=beta)
    payload = weights_payload(cpn, ccn, meta)
    nets = CollisionNets(payload)
    metrics = evaluate(nets, hand, val)
    manifest = {
        "model_hash": model_hash(hand),
        **_data_record(train),
        "cpn": cpn_record,
        "ccn_grid": grid,
        "chosen": {"alpha": alpha, "beta": beta},
        "metrics": metrics,
        # A warm CCN's earlier fit: the file that trained the CCN it started from.
        **({"ccn_warm_from": kept_ccn_record(ccn_init["path"], ccn_init["manifest"])} if cfg.ccn_warm else {}),
        "train_config": {k: config_value(cfg, k) for k in TRAIN_CONFIG_KEYS},
        "train_seconds": round(time.time() - t0, 1),
        "torch": torch.__version__,
    }
    return write_weights(payload, manifest, out)
