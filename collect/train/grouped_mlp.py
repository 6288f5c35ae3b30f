"""The torch side of the collision networks: one small MLP per pair group, batched.

``structure.pair_groups`` splits the hand's checked link pairs into groups that each move with at
most 8 joints (a finger against the palm, or two fingers). A ``GroupedMLP`` holds one MLP per group,
each reading only its group's joints, all evaluated as one batched matmul per layer:
- as the CPN, each group's MLP gives the collision logits of its links;
- as the CCN, each gives a correction of its own joints, summed over the groups (see
  ``nets.CollisionNets.correct``).
The runtime evaluates the same weights in numpy (``nets.NumpyGroupedMLP``).
MLPs may differ in width (``hidden`` per MLP): the shipped CPN's thumb-index and middle-thumb
groups, where its errors were, are 256 wide and the others 128 (``TrainConfig.cpn_group_hidden``).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn as nn

from collect.teleop.collision.nets import member_average, mlp_layers


class GroupedMLP(nn.Module):
    def __init__(
        self,
        gather: list[list[int]],
        n_out: list[int],
        hidden,
        layers: int,
        lower,
        upper,
        pad_value: float,
        chain=None,
        n_extra: int = 0,
        member_of: list[int] | None = None,
    ):
        """``gather``: per group, the joint indices it reads; ``n_out``: per group, its outputs;
        ``hidden``: the hidden layers' width, one for every MLP or a list (per MLP). MLPs of several
        widths are held padded to the widest (the padding zero, never read: ``forward`` runs one
        batch per width) and packed in files (``file_state``);
        ``lower``/``upper``: joint limits, for the sin/cos features of the joint angles;
        ``pad_value``: what a group's unused output slots read (-30 logits, or a 0 correction);
        ``chain``: (joints, joints) ``structure.chain_angles``, the angles whose sin/cos are
        features (default: each joint's own); ``n_extra``: per group, inputs given beside the joint
        angles (``forward``'s ``extra``: the CCN reads its group's CPN logits there);
        ``member_of``: per MLP, the output group it belongs to (None: one MLP per group). MLPs of
        the same group are an ensemble: independently initialised and fitted, their outputs averaged
        (``ensemble_members``)."""
        super().__init__()
        widths = [int(hidden)] * len(gather) if np.ndim(hidden) == 0 else [int(h) for h in hidden]
        if len(widths) != len(gather) or min(widths) < 1:
            raise ValueError(f"hidden: one width >= 1, or one per MLP ({len(gather)}), got {hidden}")
        n_in, n_slots = max(len(g) for g in gather), max(n_out)
        n_joints = len(lower)
        # A group with fewer joints reads index n_joints (a constant) as padding.
        self.register_buffer("gather", torch.tensor([list(g) + [n_joints] * (n_in - len(g)) for g in gather]))
        self.register_buffer("valid", torch.tensor([[s < n for s in range(n_slots)] for n in n_out]))
        lo, hi = np.asarray(lower, np.float32), np.asarray(upper, np.float32)
        self.register_buffer("q_mid", torch.tensor(np.append((lo + hi) / 2, 0.0).astype(np.float32)))
        self.register_buffer("q_half", torch.tensor(np.append((hi - lo) / 2, 0.0).astype(np.float32)))
        C = np.eye(n_joints + 1, dtype=np.float32)
        if chain is not None:
            C[:n_joints, :n_joints] = np.asarray(chain, np.float32)
        self.register_buffer("chain", torch.tensor(C))
        member_of = list(range(len(gather))) if member_of is None else [int(m) for m in member_of]
        if len(member_of) != len(gather) or sorted(set(member_of)) != list(range(max(member_of) + 1)):
            raise ValueError(
                f"member_of {member_of} must name, for each of the {len(gather)} MLPs, one of "
                f"groups 0..n-1, every group at least once"
            )
        for k, m in enumerate(member_of):
            if list(gather[k]) != list(gather[member_of.index(m)]) or n_out[k] != n_out[member_of.index(m)]:
                raise ValueError(f"MLP {k} is a member of group {m} but reads other joints or gives other outputs")
        self.register_buffer("member_of", torch.tensor(member_of))
        self._set_average()
        # Each group's features are standardised (fit_feature_scale): the sin/cos of joints with small
        # ranges barely vary at their raw scale. The runtime folds the scaling into the first layer.
        self.n_extra = int(n_extra)
        self.register_buffer("feature_mean", torch.zeros(len(gather), 3 * n_in + self.n_extra))
        self.register_buffer("feature_std", torch.ones(len(gather), 3 * n_in + self.n_extra))
        self.pad_value = float(pad_value)
        self._set_widths(widths)
        dims = [3 * n_in + self.n_extra] + [self.hidden] * layers + [n_slots]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for a, b in zip(dims[:-1], dims[1:]):  # nn.Linear's default initialisation, per group
            if self.width_classes is None:
                bound = 1.0 / np.sqrt(a)
                self.weights.append(nn.Parameter(torch.empty(len(gather), a, b).uniform_(-bound, bound)))
                self.biases.append(nn.Parameter(torch.empty(len(gather), b).uniform_(-bound, bound)))
                continue
            self.weights.append(nn.Parameter(torch.empty(len(gather), a, b).uniform_(-1, 1)))
            self.biases.append(nn.Parameter(torch.empty(len(gather), b).uniform_(-1, 1)))
        if self.width_classes is not None:  # each MLP's block at its own fan-in, the padding zero
            with torch.no_grad():
                raw = [p.clone() for p in self.weights], [p.clone() for p in self.biases]
                for p in self.parameters():
                    p.zero_()
                for m, h in enumerate(widths):
                    for (W, c), (W0, c0) in zip(self.layer_blocks(m), self._blocks(*raw, m, h)):
                        W.copy_(W0 / np.sqrt(W0.shape[0]))
                        c.copy_(c0 / np.sqrt(W0.shape[0]))

    def _set_widths(self, widths: list[int]) -> None:
        """Per-MLP widths: ``widths``, ``hidden`` (the widest), and for several widths the ``width``
        buffer (saved: files of one width have none) and ``width_classes`` (per width, its MLPs)."""
        self.widths, self.hidden = list(widths), max(widths)
        if len(set(widths)) == 1:
            self.width_classes = None
            self._buffers.pop("width", None)
            return
        self.register_buffer("width", torch.tensor(widths))
        self.width_classes = [
            (torch.tensor([m for m, w in enumerate(widths) if w == h]), h) for h in sorted(set(widths))
        ]
        self._class_order = torch.argsort(torch.cat([idx for idx, _ in self.width_classes]))

    @staticmethod
    def _blocks(weights, biases, index, h: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The layers of the MLPs ``index`` (one, or a tensor of several, all ``h`` wide) without the
        padding: per layer (weights, biases). The first layer reads every feature, the last gives
        every slot; the hidden units are the first ``h``."""
        last = len(weights) - 1
        return [
            (
                W[index, : (W.shape[1] if k == 0 else h), : (h if k < last else W.shape[2])],
                b[index, : (h if k < last else b.shape[1])],
            )
            for k, (W, b) in enumerate(zip(weights, biases))
        ]

    def layer_blocks(self, m: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """MLP ``m``'s layers without the padding: per layer (weights (in, out), biases (out,)), views."""
        return self._blocks(self.weights, self.biases, m, self.widths[m])

    def file_state(self) -> dict:
        """The state as a weights file holds it (detached copies): ``state_dict()``, with the layers of
        MLPs of several widths packed (``nets.mlp_layers``: each MLP's block alone, flattened)."""
        state = {k: v.detach().clone() for k, v in self.state_dict().items()}
        if self.width_classes is not None:
            blocks = [self.layer_blocks(m) for m in range(len(self.widths))]  # per MLP, per layer
            for k in range(len(self.weights)):
                state[f"weights.{k}"] = torch.cat([mlp[k][0].detach().reshape(-1) for mlp in blocks])
                state[f"biases.{k}"] = torch.cat([mlp[k][1].detach().reshape(-1) for mlp in blocks])
        return state

    def load_file_state(self, state: dict) -> None:
        """``load_state_dict`` of a ``file_state`` (packed layers too)."""
        state = dict(state)
        if "width" in state:
            if [int(h) for h in state["width"].tolist()] != self.widths:
                raise ValueError(f"the file's MLPs are {state['width'].tolist()} wide, this net's {self.widths}")
            padded = [torch.zeros_like(W) for W in self.weights], [torch.zeros_like(b) for b in self.biases]
            for idx, Ws, bs in mlp_layers({k: v.numpy() for k, v in state.items()}):
                for j, m in enumerate(idx):  # each MLP's block into its place, the padding zero
                    for (W, b), W_file, b_file in zip(self._blocks(*padded, m, self.widths[m]), Ws, bs):
                        W.copy_(torch.from_numpy(W_file[j]))
                        b.copy_(torch.from_numpy(b_file[j]))
            for k in range(len(self.weights)):
                state[f"weights.{k}"], state[f"biases.{k}"] = padded[0][k], padded[1][k]
        self.load_state_dict(state)

    def features(self, u: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        """(B, joints) normalised -> (B, groups, 3 * n_in + n_extra): each group's joints, with sin
        and cos of their chain angles (the terms its links' relative pose is made of), then its
        ``extra`` inputs (B, groups, n_extra), if the net has any."""
        x = torch.cat([u, torch.zeros_like(u[:, :1])], dim=1)
        a = (x * self.q_half + self.q_mid) @ self.chain.T
        parts = [x[:, self.gather], torch.sin(a)[:, self.gather], torch.cos(a)[:, self.gather]]
        if self.n_extra:
            if extra is None or extra.shape[1:] != (self.gather.shape[0], self.n_extra):
                raise ValueError(
                    f"this net reads {self.n_extra} extra inputs per group, got "
                    f"{None if extra is None else tuple(extra.shape)}"
                )
            parts.append(extra)
        return torch.cat(parts, dim=2)

    @torch.no_grad()
    def fit_feature_scale(
        self, u: torch.Tensor, min_std: float = 1e-3, extra: torch.Tensor | None = None, chunk: int = 1 << 16
    ) -> None:
        """Set each group's feature standardisation from sample inputs ``u`` (B, joints) (and their
        ``extra`` inputs), before training. A feature that hardly varies (a padding column, a
        constant) keeps scale 1. The features are summed ``chunk`` rows at a time (in float64): all
        of them at once are ~1 KB a sample (10 groups, 24 features, with torch's temporaries), which
        on 3.58M samples made this the trainer's peak, 10.8 GB of the 23 GB VM."""
        n = len(u)
        if n < 2:
            raise ValueError(f"the feature scale needs at least 2 samples, got {n}")
        total = sq = None
        for i in range(0, n, chunk):
            f = self.features(u[i : i + chunk], None if extra is None else extra[i : i + chunk]).double()
            s, s2 = f.sum(dim=0), (f * f).sum(dim=0)
            total, sq = (s, s2) if total is None else (total + s, sq + s2)
        mean = total / n
        std = ((sq - n * mean * mean).clamp_min(0.0) / (n - 1)).sqrt()  # unbiased, as Tensor.std
        mean, std = mean.float(), std.float()
        self.feature_mean.copy_(mean)
        self.feature_std.copy_(torch.where(std > min_std, std, torch.ones_like(std)))

    def forward(self, u: torch.Tensor, extra: torch.Tensor | None = None) -> torch.Tensor:
        x = (self.features(u, extra) - self.feature_mean) / self.feature_std
        if self.width_classes is None:
            x = self._layers(x, self.weights, self.biases)
        else:  # one batch per width, on each MLP's own block of the padded weights
            parts = []
            for idx, h in self.width_classes:
                Ws, bs = zip(*self._blocks(self.weights, self.biases, idx, h))
                parts.append(self._layers(x[:, idx], Ws, bs))
            x = torch.cat(parts, dim=1)[:, self._class_order]
        x = torch.where(self.valid, x, torch.full_like(x, self.pad_value))
        if self.average is not None:  # an ensemble: each group's members averaged
            x = torch.einsum("gh,bhs->bgs", self.average.to(x.dtype), x)
        return x

    @staticmethod
    def _layers(x, weights, biases):
        last = len(weights) - 1
        for k, (W, b) in enumerate(zip(weights, biases)):
            x = torch.einsum("bgi,gio->bgo", x, W) + b
            if k < last:
                x = nn.functional.silu(x)
        return x

    def _set_average(self) -> None:
        # Derived from member_of, so not saved (persistent=False): files carry member_of alone.
        A = member_average(self.member_of.tolist())
        self.register_buffer("average", None if A is None else torch.from_numpy(A), persistent=False)

    def group(self, g: int) -> GroupedMLP:
        """A copy of group ``g``'s MLP alone (a one-group ``GroupedMLP`` with the same padding), to
        train on its own: the groups share no weights and the loss is a sum over groups, so each
        can be fitted separately, with the epochs its boundary needs (``train_cpn``). ``g`` indexes
        the MLPs (an ensemble's members each on their own), not the output groups."""
        sub = copy.deepcopy(self)
        for name in ("gather", "valid", "feature_mean", "feature_std"):
            setattr(sub, name, getattr(self, name)[g : g + 1].clone())
        sub.member_of = torch.zeros(1, dtype=self.member_of.dtype)
        sub._set_average()
        sub._set_widths([self.widths[g]])
        for k, (W, b) in enumerate(self.layer_blocks(g)):
            sub.weights[k] = nn.Parameter(W.detach()[None].clone())
            sub.biases[k] = nn.Parameter(b.detach()[None].clone())
        return sub

    def set_group(self, g: int, sub: GroupedMLP) -> None:
        """Write a one-group MLP (from ``group``, of MLP ``g``'s width) back as group ``g``."""
        if sub.widths != [self.widths[g]]:
            raise ValueError(f"MLP {g} is {self.widths[g]} wide, the one given {sub.widths}")
        with torch.no_grad():
            for (W, b), (W_sub, b_sub) in zip(self.layer_blocks(g), sub.layer_blocks(0)):
                W.copy_(W_sub)
                b.copy_(b_sub)
            self.feature_mean[g] = sub.feature_mean[0]
            self.feature_std[g] = sub.feature_std[0]

    def zero_output(self) -> None:
        """Start as a zero map (the CCN starts as the identity)."""
        nn.init.zeros_(self.weights[-1])
        nn.init.zeros_(self.biases[-1])


def ensemble_members(groups, members: int) -> list[int]:
    """``member_of`` for a CPN with ``members`` MLPs for each two-finger group (one for the others):
    the groups first, in order, then the further members. The two-finger groups hold most of the
    CPN's errors, and part of them is the fit's variance, which averaged members reduce; each member
    costs the runtime its share of the CPN call again, so the shipped CPN has one."""
    if members < 1:
        raise ValueError(f"members must be >= 1, got {members}")
    extra = [g for g, grp in enumerate(groups) if grp.branches > 1]
    return list(range(len(groups))) + extra * (members - 1)


def build_cpn(groups, hidden, layers: int, lower, upper, chain=None, member_of: list[int] | None = None) -> GroupedMLP:
    """``hidden``: one width, or one per MLP; ``member_of``: see ``GroupedMLP`` (``ensemble_members``
    for the trainer's)."""
    order = range(len(groups)) if member_of is None else member_of
    return GroupedMLP(
        [groups[g].joints for g in order],
        [len(groups[g].links) for g in order],
        hidden,
        layers,
        lower,
        upper,
        -30.0,
        chain,
        member_of=member_of,
    )


def cpn_from_payload(payload: dict) -> GroupedMLP:
    """The trained CPN of a weights file written by the trainer (``torch.load`` of it)."""
    from collect.teleop.collision.structure import groups_from_meta

    meta = payload["meta"]
    state = dict(payload["cpn"])
    member_of = state["member_of"].tolist() if "member_of" in state else None  # older files: one MLP per group
    hidden = state["width"].tolist() if "width" in state else meta["hidden"]  # MLPs of several widths
    net = build_cpn(
        groups_from_meta(meta["groups"]), hidden, meta["layers"], meta["lower"], meta["upper"], member_of=member_of
    )
    state.setdefault("member_of", net.member_of)
    state.setdefault("chain", net.chain)  # weights written before chain angles: each joint's own
    for name in ("feature_mean", "feature_std"):  # weights written before standardised features
        state.setdefault(name, getattr(net, name))
    net.load_file_state(state)
    return net


def widen(sub: GroupedMLP, width: int, seed: int = 0) -> GroupedMLP:
    """A one-group MLP ``width`` wide computing what ``sub`` (narrower or as wide) computes: each
    hidden unit copied (Net2WiderNet, Chen et al. 2016), the next layer's weights from a unit
    split between its copies in random shares (0.4-0.6 of two), so the copies learn apart. A
    wider MLP can then go on from a trained one's fit (``train --cpn-warm``) instead of from a
    fresh start. Exact up to float rounding."""
    (h,) = sub.widths
    if width < h:
        raise ValueError(f"widen: a {h}-wide MLP cannot be narrowed to {width}")
    wide = copy.deepcopy(sub)
    wide._set_widths([width])
    gen = torch.Generator().manual_seed(seed)
    source = torch.arange(width) % h  # the unit each new unit copies
    blocks, last = sub.layer_blocks(0), len(sub.weights) - 1
    with torch.no_grad():
        for k, (W, b) in enumerate(blocks):
            W, b = W.detach().clone(), b.detach().clone()
            if k > 0:  # the inputs are the copies: each one's share of its unit's weights
                share = 1.0 + 0.2 * (torch.rand(width, W.shape[1], generator=gen) - 0.5)
                total = torch.zeros(h, W.shape[1]).index_add_(0, source, share)
                W = W[source] * share / total[source]
            if k < last:
                W, b = W[:, source], b[source]
            wide.weights[k] = nn.Parameter(W[None].contiguous())
            wide.biases[k] = nn.Parameter(b[None].contiguous())
    return wide


def build_ccn(groups, hidden: int, layers: int, lower, upper, chain=None, cpn_inputs: bool = False) -> GroupedMLP:
    """``cpn_inputs``: each group's MLP also reads its group's CPN logits at the input (clipped,
    ``cpn_input_features``), one per link slot of the CPN's group."""
    n_extra = max(len(g.links) for g in groups) if cpn_inputs else 0
    net = GroupedMLP(
        [g.joints for g in groups], [len(g.joints) for g in groups], hidden, layers, lower, upper, 0.0, chain, n_extra
    )
    net.zero_output()
    return net


def cpn_input_features(logits: torch.Tensor, clip: float) -> torch.Tensor:
    """The CPN's logits as the CCN reads them: clipped to +-``clip`` (beyond the distance term's
    range they are not a distance, only a side)."""
    return torch.clamp(logits, -clip, clip)


def apply_correction(
    ccn: GroupedMLP, u: torch.Tensor, gate: torch.Tensor, extra: torch.Tensor | None = None
) -> torch.Tensor:
    """u_hat = clip(u + sum over groups of gate_g * correction_g on the group's joints), (B, joints).
    ``gate`` (B, groups): the CPN's collision probability of each group at u, so that a group the
    CPN calls free moves nothing; ``extra``: the CCN's extra inputs (its groups' CPN logits), if any."""
    r = ccn(u, extra) * gate[:, :, None]  # (B, G, n_in)
    B, n = u.shape
    delta = torch.zeros(B, n + 1, dtype=u.dtype).index_add_(1, ccn.gather.reshape(-1), r.reshape(B, -1))
    return torch.clamp(u + delta[:, :n], -1.0, 1.0)
