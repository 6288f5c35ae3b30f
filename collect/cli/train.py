"""`collect train-collision`: exact labels, training and merging of the hand's CPN + CCN."""

from __future__ import annotations

from pathlib import Path

import typer

from collect.cli.common import console, fail, train_app


def _generate(
    out: Path,
    uniform: int,
    boundary: int,
    glove: int,
    seed: int,
    urdf: Path | None,
    distance: bool,
    group_boundary: int,
    jitters: tuple[float, ...],
    boundary_groups: tuple[int, ...] = (),
):
    from rich.progress import Progress

    from collect.train.collision_data import generate

    total = uniform + glove + 2 * (boundary + group_boundary)
    with Progress(console=console, transient=True) as progress:
        bar = progress.add_task(
            f"exact labels ({uniform} uniform, {boundary} boundary, {glove} glove, {group_boundary} group boundary)",
            total=total,
        )
        ds = generate(
            uniform,
            boundary,
            glove,
            seed=seed,
            urdf_path=str(urdf) if urdf else None,
            with_distance=distance,
            boundary_sigma=jitters,
            n_group_boundary=group_boundary,
            boundary_groups=boundary_groups or None,
            progress=lambda n: progress.advance(bar, n),
        )
    out.parent.mkdir(parents=True, exist_ok=True)
    ds.save(out)
    console.print(
        f"{len(ds.q)} samples -> {out}; collide: {ds.any.mean():.3f} "
        f"(uniform {ds.any[ds.kind == 0].mean() if uniform else float('nan'):.3f}, "
        f"boundary {ds.any[ds.kind == 1].mean() if boundary else float('nan'):.3f}, "
        f"glove {ds.any[ds.kind == 2].mean() if glove else float('nan'):.3f}, "
        f"group boundary {ds.any[ds.kind == 3].mean() if group_boundary else float('nan'):.3f})"
    )
    return ds


@train_app.command("generate")
def train_generate(
    out: Path = typer.Option(Path("datasets/collision/train.npz"), "--out"),
    uniform: int = typer.Option(60000, "--uniform"),
    boundary: int = typer.Option(160000, "--boundary"),
    glove: int = typer.Option(60000, "--glove"),
    group_boundary: int = typer.Option(
        300000, "--group-boundary", help="Samples near one pair group's boundary at a time."
    ),
    seed: int = typer.Option(0, "--seed"),
    boundary_group: list[int] | None = typer.Option(
        None,
        "--boundary-group",
        help="Draw the group-boundary samples near this group only (repeat for several; numbered "
        "as `train` logs them, 'CPN group N/10'); default: every group in turn.",
    ),
    jitter: list[float] | None = typer.Option(
        None,
        "--jitter",
        help="The jitter (rad, normal) around boundary points; repeat to split the boundary samples "
        "over several (default: the recipe's 0.02, 0.05 and 0.1). Small ones put the samples closer to "
        "contact, where the CPN errs most.",
    ),
    urdf: Path | None = typer.Option(None, "--urdf", help="Another hand URDF (default: the project's LEAP)."),
    distance: bool = typer.Option(
        True,
        "--distance/--no-distance",
        help="Also the signed distances, exact within 10 mm of contact, for the CPN's distance term.",
    ),
) -> None:
    """Exact self-collision labels (pinocchio + coal) for uniform, near-boundary, glove-like and
    per-group near-boundary hands."""
    from collect.train.collision_data import RECIPE_JITTERS

    jitters = tuple(jitter) if jitter else RECIPE_JITTERS
    if any(not (j > 0) for j in jitters):
        fail(f"--jitter must be > 0 rad, got {', '.join(map(str, jitters))}")
    groups = tuple(g - 1 for g in boundary_group or ())
    if groups:
        from collect.robots.leap import HandModel
        from collect.train.collision_data import n_pair_groups

        n_groups = n_pair_groups(HandModel.load(urdf))
        if any(not 0 <= g < n_groups for g in groups):
            fail(
                f"--boundary-group must be 1..{n_groups} (this hand's pair groups), got "
                f"{', '.join(map(str, boundary_group))}"
            )
        if group_boundary == 0:
            fail("--boundary-group needs group-boundary samples (--group-boundary > 0)")
    _generate(out, uniform, boundary, glove, seed, urdf, distance, group_boundary, jitters, groups)


def _load_cpn(path: Path, hand, links):
    """The CPN of a weights file written by `train-collision train`, its record for the manifest,
    and the file as read ({"payload", "manifest", "path"}: what ``train_all``'s ``kept_ccn`` takes)."""
    import json

    import torch

    from collect.teleop.collision.runtime import hand_mismatch
    from collect.train.grouped_mlp import cpn_from_payload

    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
        meta = payload["meta"]
        manifest = json.loads(path.with_suffix(".json").read_text())
    except Exception as exc:
        fail(f"{path}: not a collision weights file with its manifest ({type(exc).__name__}: {exc})")
    if hand_mismatch(manifest, meta, hand, links) is not None:
        fail(f"{path}: its CPN was trained for another hand model")
    cpn = cpn_from_payload(payload)
    return (
        cpn,
        {**manifest["cpn"], "from": str(path), "from_train_digest": manifest.get("train_digest")},
        {"payload": payload, "manifest": manifest, "path": path},
    )


@train_app.command("train")
def train_train(
    data: list[Path] = typer.Option(
        [Path("datasets/collision/train.npz")],
        "--data",
        help="Training data (repeat the option to train on several files joined, e.g. more made with another --seed).",
    ),
    out: Path | None = typer.Option(None, "--out", help="Weights file (default: the shipped one)."),
    urdf: Path | None = typer.Option(None, "--urdf"),
    cpn_epochs: int = typer.Option(20, "--cpn-epochs", help="Epochs of each one-finger group's CPN."),
    cpn_pair_epochs: int = typer.Option(60, "--cpn-pair-epochs", help="Epochs of each two-finger group's CPN."),
    ccn_epochs: int = typer.Option(60, "--ccn-epochs"),
    ccn_lr: float = typer.Option(3e-3, "--ccn-lr", help="The CCN's peak learning rate (one-cycle)."),
    beta: list[float] | None = typer.Option(
        None, "--beta", help="The CCN grid's betas (alpha 1; repeat the option; default 0.003, 0.01)."
    ),
    hidden: int = typer.Option(128, "--hidden", help="Hidden width of each pair group's MLP."),
    cpn_group_hidden: list[str] | None = typer.Option(
        None,
        "--cpn-group-hidden",
        help="GROUP=WIDTH: that CPN group's MLP (1-based, as `train` logs them; a twin's too) at its own "
        "width instead of --hidden (repeat for several). With --cpn-from, name the group with "
        "--cpn-group too; with --cpn-warm a wider MLP starts as the kept one widened.",
    ),
    ccn_hidden: int = typer.Option(64, "--ccn-hidden", help="The CCN's width."),
    layers: int = typer.Option(3, "--layers"),
    cpn_members: int = typer.Option(
        1,
        "--cpn-members",
        help="MLPs per two-finger CPN group, trained apart, logits averaged (each one more costs those "
        "groups' training time and their share of the runtime's CPN call again).",
    ),
    distance_weight: float = typer.Option(
        0.3,
        "--distance-weight",
        help="Also fit each group's logit to its signed distance near the boundary (needs generate "
        "--distance; 0: labels only).",
    ),
    ccn_cpn_inputs: float = typer.Option(
        10.0, "--ccn-cpn-inputs", help="The CCN also reads its groups' CPN logits, clipped to +- this (0: q alone)."
    ),
    ccn_penalty: str = typer.Option(
        "hinge", "--ccn-penalty", help="The CCN's CPN penalty: hinge or softplus (of the logit + margin)."
    ),
    ccn_margin: float = typer.Option(1.2, "--ccn-margin", help="Logits added to the CPN's before the penalty."),
    ccn_target_margin: float = typer.Option(
        0.0,
        "--ccn-target-margin",
        help="mm: the CCN's MSE pulls toward the exact nearest configuration this far from contact "
        "(an SLSQP solve on coal's distances per training row, slow) instead of toward its "
        "input (0: the paper's loss).",
    ),
    ccn_samples: int = typer.Option(
        300000, "--ccn-samples", help="Colliding and near-boundary training rows the CCN learns from."
    ),
    ccn_targets_file: Path | None = typer.Option(
        None,
        "--ccn-targets",
        help="With --ccn-target-margin: keep the CCN's targets in this file, and read them from it "
        "when it was made from the same rows and margin.",
    ),
    cpn_far_keep: float = typer.Option(
        0.1,
        "--cpn-far-keep",
        help="Each CPN group trains on its samples within 10 mm of its own boundary and this share of "
        "the others, weighted up (1: every sample; data without distances: every sample).",
    ),
    cpn_twins: bool = typer.Option(
        True,
        "--cpn-twins/--no-cpn-twins",
        help="Twin pair groups (the same geometry on other joints: LEAP's middle-ring and index-middle) "
        "share one CPN MLP, fitted on both groups' samples.",
    ),
    seed: int = typer.Option(0, "--seed"),
    threads: int = typer.Option(
        1, "--threads", help="torch's CPU threads (these small matmuls gain nothing from more)."
    ),
    workers: int | None = typer.Option(
        None,
        "--workers",
        help="Processes that train the CPN's groups and the CCN grid's points side "
        "by side (default: one per core; the weights are the same).",
    ),
    cpn_from: Path | None = typer.Option(
        None,
        "--cpn-from",
        help="Keep the CPN of this weights file; train the CCN only (with "
        "--cpn-members: train the further members only; with --cpn-group: "
        "train those groups again).",
    ),
    cpn_group: list[int] | None = typer.Option(
        None,
        "--cpn-group",
        help="With --cpn-from: train this CPN group again on the data and keep the file's others "
        "(repeat for several; numbered as `train` logs them, 'CPN group N/10'; a group and its "
        "twin are one MLP). For data made near some groups (generate --boundary-group).",
    ),
    cpn_warm: bool = typer.Option(
        False,
        "--cpn-warm/--cpn-fresh",
        help="With --cpn-group: those groups' MLPs start from --cpn-from's and go on fitting on the data "
        "(fresh data continues their fit; use a lower --cpn-lr), instead of a fresh start.",
    ),
    cpn_lr: float = typer.Option(1e-2, "--cpn-lr", help="The CPN's peak learning rate (one-cycle)."),
    ccn_warm: bool = typer.Option(
        False,
        "--ccn-warm/--ccn-fresh",
        help="With --cpn-from: the CCN starts from that file's (same --ccn-hidden and --ccn-cpn-inputs) "
        "and goes on fitting under this run's loss and data (use a lower --ccn-lr), instead of a "
        "fresh start.",
    ),
    keep_ccn: bool = typer.Option(
        False,
        "--keep-ccn",
        help="With --cpn-group or --cpn-members: train no CCN; save the new CPN with --cpn-from's CCN "
        "(a stage: then train its CCN with --cpn-from the stage's file), so that a CPN step "
        "skips the CCN grid that the next step would replace.",
    ),
) -> None:
    """Train the CPN (BCE) and the CCN (alpha * MSE + beta * CPN, grid over alpha/beta); write the
    weights and their manifest (model hash, data seed, metrics)."""
    from collect.robots.leap import HandModel
    from collect.teleop.collision.runtime import DEFAULT_WEIGHTS
    from collect.train.collision_data import Dataset, n_pair_groups
    from collect.train.collision_train import TrainConfig, TrainConfigError, train_all, validation_sets

    group_hidden = []
    for item in cpn_group_hidden or ():
        g, sep, h = item.partition("=")
        if not sep or not g.strip().isdigit() or not h.strip().isdigit():
            fail(f"--cpn-group-hidden {item!r}: give GROUP=WIDTH, e.g. --cpn-group-hidden 5=256")
        group_hidden.append((int(g) - 1, int(h)))
    cfg = TrainConfig(
        hidden=hidden,
        layers=layers,
        cpn_members=cpn_members,
        cpn_epochs=cpn_epochs,
        cpn_pair_epochs=cpn_pair_epochs,
        ccn_epochs=ccn_epochs,
        ccn_lr=ccn_lr,
        seed=seed,
        threads=threads,
        ccn_hidden=ccn_hidden,
        distance_weight=distance_weight,
        ccn_cpn_inputs=ccn_cpn_inputs or None,
        ccn_penalty=ccn_penalty,
        ccn_margin_logit=ccn_margin,
        workers=workers,
        cpn_far_keep=cpn_far_keep,
        cpn_twins=cpn_twins,
        cpn_retrain=tuple(sorted({g - 1 for g in cpn_group or ()})),
        ccn_target_margin_mm=ccn_target_margin or None,
        ccn_samples=ccn_samples,
        cpn_warm=cpn_warm,
        ccn_warm=ccn_warm,
        cpn_lr=cpn_lr,
        cpn_group_hidden=tuple(sorted(group_hidden)),
    )
    if beta:
        cfg.grid = tuple((1.0, float(b)) for b in beta)
    try:
        cfg.validate(cpn_from=cpn_from is not None, keep_ccn=keep_ccn)
    except TrainConfigError as exc:
        fail(str(exc))
    if ccn_targets_file is not None and not ccn_target_margin:
        fail("--ccn-targets keeps the targets of --ccn-target-margin: give the margin too")
    if urdf is not None and out is None:
        fail("--urdf needs --out: the shipped weights belong to the project's LEAP model")
    trains_cpn = cpn_from is None or cpn_members > 1 or bool(cpn_group)  # what the data must hold depends on it
    parts = []
    for path in data:
        if not path.exists():
            fail(f"{path}: no training data; run: collect train-collision generate --out {path}")
        try:
            part = Dataset.load(path, link_distance=False)  # training reads the groups' distances, not these
        except Exception as exc:
            fail(f"{path}: not a collision dataset ({type(exc).__name__}: {exc})")
        if part.group_labels is None and trains_cpn:
            fail(
                f"{path}: no per-group labels (made by an older generator); run: collect train-collision generate "
                f"--out {path}"
            )
        if distance_weight > 0 and part.group_distance is None and trains_cpn:
            fail(
                f"{path}: no per-group distances for the CPN's distance term; run: collect train-collision generate "
                f"--distance --out {path} (or train with --distance-weight 0)"
            )
        parts.append(part)
    try:
        ds = Dataset.join(parts, consume=True)  # the parts' arrays let go as they are joined
        del parts, part
    except ValueError as exc:
        fail(f"{' + '.join(map(str, data))}: {exc}")
    if ds.sources:
        for src, path in zip(ds.sources, data):
            src["path"] = str(path)
        console.print(f"training data: {len(ds.q)} samples from {len(data)} files")
    data = data[0] if len(data) == 1 else " + ".join(map(str, data))  # for the messages below
    hand = HandModel.load(urdf)
    cpn, cpn_record, cpn_file = _load_cpn(cpn_from, hand, ds.links) if cpn_from is not None else (None, None, None)
    try:
        cfg.validate(cpn_from=cpn_from is not None, keep_ccn=keep_ccn, n_groups=n_pair_groups(hand))
    except TrainConfigError as exc:
        fail(str(exc))
    if cpn_group and cpn_members < int(cpn_record.get("cpn_members", 1)):
        fail(
            f"{cpn_from} has {cpn_record.get('cpn_members')} members per two-finger group: give --cpn-members "
            f"{cpn_record.get('cpn_members')} to retrain its groups"
        )
    console.print("validation sets: fresh near-boundary and uniform samples")
    u = str(urdf) if urdf else None
    val = validation_sets(seed, u)
    target = out or DEFAULT_WEIGHTS
    if cpn is not None:
        cfg.hidden, cfg.layers = cpn_record["hidden"], cpn_record["layers"]
    try:
        manifest = train_all(
            ds,
            val,
            hand,
            cfg,
            target,
            show=True,
            log=console.print,
            cpn=cpn,
            cpn_record=cpn_record,
            urdf_path=u,
            ccn_targets_cache=ccn_targets_file,
            kept_ccn=cpn_file if keep_ccn else None,
            ccn_init=cpn_file if ccn_warm else None,
        )
    except ValueError as exc:
        fail(f"{data}: {exc}")
    m = manifest["metrics"]
    console.print(
        f"saved {target} and {target.with_suffix('.json')}"
        + (f" (the CCN is {cpn_from}'s: train it again with --cpn-from {target})" if keep_ccn else "")
    )
    console.print(
        f"CPN balanced accuracy: boundary {m['cpn_boundary']['balanced_accuracy']:.4f}, "
        f"uniform {m['cpn_uniform']['balanced_accuracy']:.4f}; CCN collision-free "
        f"{m['ccn']['collision_free_frac']:.4f}, mean deviation {m['ccn']['mean_deviation_rad']:.4f} rad"
    )


@train_app.command("merge")
def train_merge(
    into: Path = typer.Option(..., "--into", help="The weights file whose CCN and other CPN groups are kept."),
    take: list[str] = typer.Option(
        ...,
        "--take",
        help="GROUP=FILE: pair group GROUP's CPN MLPs (1-based, as `train` logs them) from "
        "FILE, a `train --cpn-from INTO --cpn-group GROUP --keep-ccn` output; repeat.",
    ),
    out: Path = typer.Option(..., "--out"),
    urdf: Path | None = typer.Option(None, "--urdf"),
    seed: int = typer.Option(0, "--seed", help="Seed of the validation sets the manifest's metrics are on."),
) -> None:
    """Merge CPN groups retrained side by side (one `train --cpn-group` process each) into one
    weights file, with its manifest and metrics."""
    from collect.robots.leap import HandModel
    from collect.teleop.collision.nets import CollisionNets
    from collect.train.collision_data import hand_links
    from collect.train.collision_train import evaluate, merge_cpn_groups, validation_sets, write_weights

    hand = HandModel.load(urdf)
    links = hand_links(hand)
    for path in [into] + [Path(t.partition("=")[2]) for t in take]:
        if not path.exists():
            fail(f"{path}: no such weights file")
    _, _, base = _load_cpn(into, hand, links)
    takes = []
    for t in take:
        group, sep, path = t.partition("=")
        if not sep or not group.strip().isdigit():
            fail(f"--take {t!r}: give GROUP=FILE, e.g. --take 5=datasets/collision/g5.pt")
        takes.append((int(group), _load_cpn(Path(path), hand, links)[2]))
    try:
        payload, manifest = merge_cpn_groups(base, takes)
    except ValueError as exc:
        fail(str(exc))
    manifest["metrics"] = evaluate(CollisionNets(payload), hand, validation_sets(seed, str(urdf) if urdf else None))
    write_weights(payload, manifest, out)
    m = manifest["metrics"]
    console.print(
        f"saved {out} and {out.with_suffix('.json')}: groups "
        f"{', '.join(str(g) for g, _ in takes)} from {', '.join(str(d['path']) for _, d in takes)}"
    )
    console.print(
        f"CPN balanced accuracy: boundary {m['cpn_boundary']['balanced_accuracy']:.4f}, "
        f"uniform {m['cpn_uniform']['balanced_accuracy']:.4f}; CCN collision-free "
        f"{m['ccn']['collision_free_frac']:.4f}, mean deviation {m['ccn']['mean_deviation_rad']:.4f} rad"
    )
