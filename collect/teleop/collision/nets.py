"""The collision prediction network (CPN) and correction network (CCN), and their batch-1 runtime.

Both are grouped MLPs (``collect/train/grouped_mlp.py``): one small MLP per group of checked link
pairs (``structure.pair_groups``: a finger against the palm, or two fingers), reading only the
joints that move that group, with sin and cos of their angles.
CPN: q (16, normalised to [-1, 1] by the joint limits) -> per group, its links' collision logits;
     a link's logit is its largest over the groups it is in.
CCN: q -> q_hat = clip(q + sum over groups of p_g(q) * correction_g(q, z_g(q))), where z_g are
     the CPN's logits of group g (clipped; near the boundary they are its distance estimate, so
     the CCN is told how deep a hand is) and p_g its collision probability: a group the CPN calls
     free moves nothing. Trained to move colliding hands to the nearest collision-free one
     (L = alpha * MSE(q_hat, q) + beta * CPN penalty(q_hat), CPN frozen).

Training uses torch; the control loop runs the same weights in numpy, which at batch 1 is several
times faster than a torch call (measured by the retarget benchmark).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


class Normaliser:
    def __init__(self, lower, upper):
        self.lower, self.upper = np.asarray(lower, np.float32), np.asarray(upper, np.float32)
        self.mid = (self.lower + self.upper) / 2
        self.half = (self.upper - self.lower) / 2

    def to_unit(self, q) -> np.ndarray:
        return (q - self.mid) / self.half

    def from_unit(self, u) -> np.ndarray:
        return u * self.half + self.mid


# The in-place SiLU's constants as float32 scalars: a Python float would be converted on every call.
_EXP_CLIP = np.float32(80.0)
_ONE = np.float32(1.0)


def sigmoid(x) -> np.ndarray:
    # The tanh form: no overflow to guard against, one numpy call fewer than 1 / (1 + exp(-x)).
    return 0.5 + 0.5 * np.tanh(0.5 * x)


def member_average(member_of) -> np.ndarray | None:
    """(groups, MLPs) float32: row g averages group g's members (``GroupedMLP``'s ``member_of``,
    the output group of each MLP); None when every group has one MLP (no ensemble)."""
    member_of = np.asarray(member_of, np.int64)
    n_groups = int(member_of.max()) + 1
    if len(member_of) == n_groups:
        return None
    A = np.zeros((n_groups, len(member_of)), np.float32)
    A[member_of, np.arange(len(member_of))] = 1.0
    return A / A.sum(axis=1, keepdims=True)


def mlp_layers(state: dict) -> list[tuple[list[int], list[np.ndarray], list[np.ndarray]]]:
    """A grouped MLP's layers (``GroupedMLP``'s state, as numpy arrays) by width, narrowest first:
    per width, (its MLPs' indices, per layer their stacked weights (n, in, out), biases (n, out)).

    A state without ``width`` holds every MLP at one width, each layer's weights stacked
    (MLPs, in, out). One with ``width`` (MLPs,) holds each layer packed: each MLP's own block
    (in x out: the features x its width, its width x its width, its width x its slots), flattened,
    one MLP after another, and its biases likewise, so that one wide MLP does not pad the others
    to its width in the file."""
    n = len([k for k in state if k.startswith("weights.")])
    if "width" not in state:
        return [
            (
                list(range(len(state["weights.0"]))),
                [state[f"weights.{k}"] for k in range(n)],
                [state[f"biases.{k}"] for k in range(n)],
            )
        ]
    width = [int(h) for h in np.asarray(state["width"]).ravel()]
    n_mlps = len(width)
    if n < 2 or n_mlps == 0 or min(width) < 1:
        raise ValueError(
            f"a packed grouped MLP needs at least 2 layers and a width >= 1 per MLP, got {n} layers, widths {width}"
        )
    flat_w = [np.asarray(state[f"weights.{k}"]).ravel() for k in range(n)]
    flat_b = [np.asarray(state[f"biases.{k}"]).ravel() for k in range(n)]
    n_in, rem_in = divmod(len(flat_w[0]), sum(width))
    n_slots, rem_slots = divmod(len(flat_b[-1]), n_mlps)
    if rem_in or rem_slots:
        raise ValueError(
            f"packed grouped MLP: {len(flat_w[0])} first-layer weights and {len(flat_b[-1])} output "
            f"biases do not fit the widths {width}"
        )
    blocks_w, blocks_b = [[] for _ in range(n)], [[] for _ in range(n)]
    for k in range(n):
        dims = [(n_in if k == 0 else h, h if k < n - 1 else n_slots) for h in width]
        need_w, need_b = sum(a * c for a, c in dims), sum(c for _, c in dims)
        if len(flat_w[k]) != need_w or len(flat_b[k]) != need_b:
            raise ValueError(
                f"packed grouped MLP, layer {k}: {len(flat_w[k])} weights and {len(flat_b[k])} biases, "
                f"the widths {width} need {need_w} and {need_b}"
            )
        i = j = 0
        for a, c in dims:
            blocks_w[k].append(flat_w[k][i : i + a * c].reshape(a, c))
            blocks_b[k].append(flat_b[k][j : j + c])
            i, j = i + a * c, j + c
    out = []
    for h in sorted(set(width)):
        idx = [m for m, w in enumerate(width) if w == h]
        out.append(
            (
                idx,
                [np.stack([blocks_w[k][m] for m in idx]) for k in range(n)],
                [np.stack([blocks_b[k][m] for m in idx]) for k in range(n)],
            )
        )
    return out


class NumpyGroupedMLP:
    """A ``GroupedMLP``'s weights evaluated with numpy for one configuration, in float32 as trained
    (SiLU hidden layers, linear output): (groups, slots). Written for batch 1, where numpy's call
    overhead is most of the cost: one gather builds every group's features, each layer works in
    place in preallocated buffers, and the last input's answer is kept and returned read only (the
    runtime asks for the same configuration more than once per frame: the gate, then the
    corrector). SiLU is computed through exp with the signs folded into the weights (no negation);
    ONNX Runtime was no faster at batch 1, so no other dependency is used."""

    def __init__(self, state_dict: dict, pad_value: float):
        # MLPs of one width are evaluated as one batched matmul per layer. A net whose MLPs have
        # several widths (GroupedMLP's per-MLP widths) runs one batch per width: ``_classes`` holds,
        # per width, its MLPs' indices, its layers' stacked weights and biases.
        self._classes = []
        by_width = mlp_layers(state_dict)
        invalid = ~np.asarray(state_dict["valid"], bool)  # per MLP
        # An ensemble (several MLPs for a group, grouped_mlp.ensemble_members): its members' outputs
        # are averaged by one (groups, MLPs) matmul; None: one MLP per group, as in older files.
        self.average = member_average(state_dict.get("member_of", np.arange(len(invalid))))
        ensemble = self.average is not None
        for idx, W, b in by_width:
            W = [np.asarray(w, np.float64) for w in W]
            b = [np.asarray(v, np.float64) for v in b]
            if "feature_mean" in state_dict:  # the features' standardisation, folded into the first layer
                mean = np.asarray(state_dict["feature_mean"], np.float64)[idx]
                std = np.asarray(state_dict["feature_std"], np.float64)[idx]
                b[0] = b[0] - np.einsum("gi,gio->go", mean / std, W[0])
                W[0] = W[0] / std[:, :, None]
            # Signs folded into the weights for the SiLU below: each hidden layer computes the negated
            # pre-activation n = -a, so that exp(n) = exp(-a) needs no negation, and hands on -silu(a),
            # which the next layer's weights take back (input sign times output sign, per layer).
            n = len(W)
            last = n - 1
            for k in range(n):
                sign = (-1.0 if k > 0 else 1.0) * (-1.0 if k < last else 1.0)
                W[k] = sign * W[k]
                b[k] = (-1.0 if k < last else 1.0) * b[k]
            if not ensemble:  # a padding slot's output is the pad value itself: no write after the call
                pad = invalid[np.asarray(idx)]  # (n, slots)
                W[last] = W[last] * ~pad[:, None, :]
                b[last] = np.where(pad, pad_value, b[last])
            W = [np.ascontiguousarray(w, dtype=np.float32) for w in W]
            b = [np.asarray(v, dtype=np.float32)[:, None, :].copy() for v in b]
            self._classes.append((np.asarray(idx), W, b))
        self.W, self.b = self._classes[0][1], self._classes[0][2]  # (the first width's; all of them for one)
        self.n_slots = self.W[-1].shape[2]
        if len(self._classes) == 1:  # each layer's output buffer, and one for the SiLU's temporaries
            self._h = [np.empty((len(W), 1, W.shape[2]), np.float32) for W in self.W]
            self._t = [np.empty_like(h) for h in self._h]
        else:
            self._mixed_buffers()
        self.gather = np.asarray(state_dict["gather"], dtype=np.int64)  # per MLP
        self.invalid = invalid
        if ensemble:  # a group's padding, from its first member (all share it)
            self.invalid = self.invalid[np.argmax(self.average > 0, axis=1)]
        self.mid = np.asarray(state_dict["q_mid"], np.float32)
        self.half = np.asarray(state_dict["q_half"], np.float32)
        self.pad_value = np.float32(pad_value)
        m = len(self.mid)  # joints + the padding column
        # The angles whose sin/cos are features (structure.chain_angles; older files: the joints').
        chain = state_dict.get("chain")
        self.chain_T = (
            None
            if chain is None or np.array_equal(chain, np.eye(m))
            else np.ascontiguousarray(np.asarray(chain, np.float32).T)
        )
        # Features of every group from one vector [u, sin(q), cos(q)] (3 m) by one gather.
        self._feature_index = np.concatenate([self.gather, self.gather + m, self.gather + 2 * m], axis=1)
        self.n_extra = self.W[0].shape[1] - self._feature_index.shape[1]  # inputs beside the angles
        # Each width's first-layer input (n, 1, inputs) gathered straight from that vector, the
        # extra inputs (MLP by MLP) appended to it: one gather per width, no (MLPs, inputs) array.
        mlps = len(self.gather)
        extra_index = 3 * m + np.arange(mlps * self.n_extra).reshape(mlps, self.n_extra)
        full_index = np.concatenate([self._feature_index, extra_index], axis=1)
        self._inputs = [full_index[idx][:, None, :] for idx, _, _ in self._classes]
        self._x = np.zeros(m, np.float32)
        self._last_key = None
        self._last_out = None
        self._feature_key = None
        self._features = None
        # Whose ``features`` this net reads: its own, or those of another net with the same gather,
        # normalisation and chain (``share_features_with``: the CCN reads the CPN's, computed for the
        # same configuration one call earlier).
        self._feature_source = self

    def feature_layout(self) -> tuple:
        return (self.gather, self.mid, self.half, self.chain_T)

    def share_features_with(self, other: NumpyGroupedMLP) -> None:
        """Read ``other``'s features (and its one-entry cache) when both nets build the same ones."""
        if all(
            a is b or (a is not None and b is not None and np.array_equal(a, b))
            for a, b in zip(self.feature_layout(), other.feature_layout())
        ):
            self._feature_source = other

    def features(self, u: np.ndarray, key: bytes) -> np.ndarray:
        """(3 m,): [u, sin, cos] of the angles, which every group's features are gathered from;
        the last answer is kept (read only)."""
        if key == self._feature_key:
            return self._features
        x = self._x
        x[:-1] = u
        a = x * self.half + self.mid
        if self.chain_T is not None:
            a = a @ self.chain_T
        v = np.concatenate([x, np.sin(a), np.cos(a)])
        self._feature_key, self._features = key, v
        return v

    def __call__(self, u: np.ndarray, extra: np.ndarray | None = None) -> np.ndarray:
        """``extra`` (groups, n_extra): the inputs beside the joint angles, for a net that has them."""
        u = np.asarray(u, np.float32)
        key = u.tobytes()  # the cache's key: bytes compare in ~0.1 us, np.array_equal takes ~3 us
        if self.n_extra:
            if extra is None or extra.shape != (len(self.gather), self.n_extra):
                raise ValueError(
                    f"this net reads {self.n_extra} extra inputs per group, got "
                    f"{None if extra is None else extra.shape}"
                )
            extra = np.asarray(extra, np.float32)
            key += extra.tobytes()
        if key == self._last_key:
            return self._last_out
        v = self._feature_source.features(u, u.tobytes() if self.n_extra else key)  # (3 m,)
        if self.n_extra:
            v = np.concatenate([v, extra.ravel()])
        if len(self._classes) == 1:
            out = self._layers(v[self._inputs[0]], self.W, self.b, self._h, self._t)
            res = out.copy() if self.average is None else self.average @ out
        else:
            res = self._mixed_layers(v)
            if self.average is not None:
                res = self.average @ res
        if self.average is not None:  # (one MLP per group: the padding is in the last layer)
            res[self.invalid] = self.pad_value
        # Returned as kept, read only (the runtime asks for the same configuration more than once).
        res.flags.writeable = False
        self._last_key, self._last_out = key, res
        return res

    def _mixed_buffers(self) -> None:
        """Several widths: per layer, one flat buffer holding every width's outputs one after
        another (each width's matmul writes its own view), so that the bias and the SiLU are one
        set of calls over all of them, not one per width; the last layer's rows, in width order,
        go back to MLP order by one index."""
        self._flat, self._flat_t, self._flat_b, self._views = [], [], [], []
        for k in range(len(self.W)):
            sizes = [W[k].size // W[k].shape[1] for _, W, _ in self._classes]  # n * out per width
            flat = np.empty(sum(sizes), np.float32)
            offsets = np.cumsum([0] + sizes)
            self._views.append(
                [
                    flat[a:b].reshape(len(W[k]), 1, W[k].shape[2])
                    for (_, W, _), a, b in zip(self._classes, offsets[:-1], offsets[1:])
                ]
            )
            self._flat.append(flat)
            self._flat_t.append(np.empty_like(flat))
            self._flat_b.append(np.concatenate([b[k].ravel() for _, _, b in self._classes]))
        self._mlp_order = np.argsort(np.concatenate([idx for idx, _, _ in self._classes]))

    def _mixed_layers(self, v: np.ndarray) -> np.ndarray:
        """The feature vector (``features``, extra inputs appended) -> (MLPs, slots), for MLPs of
        several widths (``_mixed_buffers``)."""
        ins = [v[index] for index in self._inputs]
        last = len(self.W) - 1
        for k in range(len(self.W)):
            for x, (_, W, _), out in zip(ins, self._classes, self._views[k]):
                np.matmul(x, W[k], out=out)
            out, t = self._flat[k], self._flat_t[k]
            out += self._flat_b[k]
            if k < last:  # as in _layers
                np.minimum(out, _EXP_CLIP, out=t)
                np.exp(t, out=t)
                t += _ONE
                out /= t
            ins = self._views[k]
        return out.reshape(len(self._mlp_order), self.n_slots)[self._mlp_order]

    @staticmethod
    def _layers(h: np.ndarray, W: list, b: list, bufs: list, tmp: list) -> np.ndarray:
        """(n, 1, F) features of n MLPs of one width -> (n, slots), a view of the last buffer."""
        last = len(W) - 1
        for k in range(len(W)):
            out, t = bufs[k], tmp[k]
            np.matmul(h, W[k], out=out)
            out += b[k]
            if k < last:  # out = -a (signs in the weights): -silu(a) = out / (1 + exp(out)), in place
                # float32 exp is vectorised (tanh is not); clipped at 80, where exp is still finite and
                # 80 / (1 + exp(80)) is 0, as silu(-80) is in float32.
                np.minimum(out, _EXP_CLIP, out=t)
                np.exp(t, out=t)
                t += _ONE
                out /= t
            h = out
        return h[:, 0, :]


# The CCN is applied again while the CPN's largest logit is above this (-0.5: 0.25 mm inside free
# space): a hand the CPN barely calls free gets one more step. The runtime's fast path is one step.
RESTEP_LOGIT = -0.5


def _array(v) -> np.ndarray:
    return v if isinstance(v, np.ndarray) else v.numpy()  # a torch tensor from a .pt file


def _sha256(path: Path) -> str:
    import hashlib

    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def write_runtime_copy(payload: dict, weights_path) -> Path:
    """The weights of a trainer's ``.pt`` file (written already) again as ``.safetensors`` beside it,
    which numpy reads without torch (loading torch to read 3.5 MB took ~1.5 s of every start-up).
    The copy holds the ``.pt`` file's hash: it stands for that file only."""
    from safetensors.numpy import save_file

    out = Path(weights_path).with_suffix(".safetensors")
    tensors = {f"{net}.{k}": np.ascontiguousarray(_array(v)) for net in ("cpn", "ccn") for k, v in payload[net].items()}
    meta = {"meta": json.dumps(payload["meta"]), "source_sha256": _sha256(weights_path)}
    save_file(tensors, str(out), metadata=meta)
    return out


def _runtime_copy_of(path: Path) -> Path | None:
    """The ``.safetensors`` copy beside a ``.pt`` file when it was made from that very file (its
    hash, ~4 ms to check); a ``.pt`` saved again or replaced makes its old copy count for nothing."""
    copy = path.with_suffix(".safetensors")
    if path.suffix != ".pt" or not copy.exists() or not path.exists():
        return None
    from safetensors import safe_open

    try:
        with safe_open(str(copy), "np") as f:
            source = (f.metadata() or {}).get("source_sha256")
        return copy if source == _sha256(path) else None
    except (OSError, ValueError):
        return None


class CollisionNets:
    """CPN + CCN at runtime (numpy), from a weights file written by the trainer. ``restep_logit``:
    the CPN logit above which ``correct`` applies the CCN again (``RESTEP_LOGIT``)."""

    def __init__(self, payload: dict, restep_logit: float = RESTEP_LOGIT):
        self.meta = payload["meta"]
        self.norm = Normaliser(self.meta["lower"], self.meta["upper"])
        self.cpn = NumpyGroupedMLP({k: _array(v) for k, v in payload["cpn"].items()}, -30.0)
        self.ccn = NumpyGroupedMLP({k: _array(v) for k, v in payload["ccn"].items()}, 0.0)
        self.threshold = float(self.meta.get("threshold", 0.5))
        self.logit_threshold = float(np.log(self.threshold / (1.0 - self.threshold)))
        self.max_steps = int(self.meta.get("ccn_steps", 1))
        if not restep_logit <= self.logit_threshold:
            raise ValueError(
                f"restep_logit {restep_logit} is above the CPN's decision threshold "
                f"{self.logit_threshold}: the CCN would stop on hands the CPN calls colliding"
            )
        self.restep_logit = float(restep_logit)
        self.links = list(self.meta["links"])
        # (link, group, slot) of every group output, for the per-link view.
        self._link_slots = [
            [(g, grp["links"].index(lk)) for g, grp in enumerate(self.meta["groups"]) if lk in grp["links"]]
            for lk in self.links
        ]
        # The groups' corrections summed onto the joints: one (G * n_in, joints + 1) matmul.
        self._scatter = np.zeros((self.ccn.gather.size, len(self.norm.mid) + 1), np.float32)
        self._scatter[np.arange(self.ccn.gather.size), self.ccn.gather.ravel()] = 1.0
        self.gate_offset = self.meta.get("ccn_gate_offset", 0.0)
        self.cpn_input_clip = self.meta.get("ccn_cpn_inputs")  # None: the CCN reads q alone
        # The CCN's first step reads the configuration the CPN has just read: the same features
        # (sin/cos of the same joints), computed once (~6 us of the step).
        self.ccn.share_features_with(self.cpn)
        if (self.cpn_input_clip is None) != (self.ccn.n_extra == 0):
            raise ValueError(
                f"the CCN reads {self.ccn.n_extra} extra inputs per group but the meta's "
                f"ccn_cpn_inputs is {self.cpn_input_clip}"
            )

    @classmethod
    def load(cls, path) -> CollisionNets:
        """A trainer's ``.pt`` file (read from its ``.safetensors`` copy when one sits beside it) or
        a ``.safetensors`` file."""
        path = Path(path)
        copy = path if path.suffix == ".safetensors" else _runtime_copy_of(path)
        if copy is not None:
            from safetensors import safe_open
            from safetensors.numpy import load_file

            with safe_open(str(copy), "np") as f:
                meta = json.loads((f.metadata() or {})["meta"])
            payload: dict = {"meta": meta, "cpn": {}, "ccn": {}}
            for key, value in load_file(str(copy)).items():
                net, name = key.split(".", 1)
                payload[net][name] = value
            return cls(payload)
        import torch

        return cls(torch.load(path, map_location="cpu", weights_only=True))

    def group_logits(self, q: np.ndarray) -> np.ndarray:
        """(groups, slots) CPN logits, read only."""
        return self.cpn(self.norm.to_unit(np.asarray(q, np.float32)))

    def gate(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(q normalised, its CPN logits): what the runtime's gate reads and its CCN step takes on."""
        u = self.norm.to_unit(np.asarray(q, np.float32))
        return u, self.cpn(u)

    def first_step(self, u: np.ndarray, z: np.ndarray) -> np.ndarray:
        """``correct(q, max_steps=1)`` from ``gate(q)``'s answer (float64 joint angles)."""
        return self.norm.from_unit(self._step(u, z)).astype(np.float64)

    def link_probabilities(self, q: np.ndarray) -> np.ndarray:
        z = self.group_logits(q)
        return sigmoid(np.array([max(z[g, s] for g, s in slots) for slots in self._link_slots]))

    def predicts_collision(self, q: np.ndarray) -> bool:
        return bool(self.group_logits(q).max() > self.logit_threshold)

    def _step(self, u: np.ndarray, z: np.ndarray) -> np.ndarray:
        gate = 1.0 if self.gate_offset is None else sigmoid(z.max(axis=1) + self.gate_offset)[:, None]
        extra = None  # the CCN's CPN inputs; maximum/minimum, as below: np.clip costs ~2 us more
        if self.cpn_input_clip is not None:
            extra = np.minimum(np.maximum(z, -self.cpn_input_clip), self.cpn_input_clip)
        delta = (gate * self.ccn(u, extra)).ravel() @ self._scatter
        u_new = u + delta[: len(u)]
        np.maximum(u_new, -_ONE, out=u_new)  # np.clip costs ~2 us more at this size
        return np.minimum(u_new, _ONE, out=u_new)

    def correct(self, q: np.ndarray, max_steps: int | None = None) -> np.ndarray:
        """CCN, applied again (up to ``max_steps`` in all) while the CPN still predicts a collision
        or barely calls the hand free (its logit above ``restep_logit``): each step is a small
        learned move toward free space, so a few of them approach the nearest free configuration
        instead of one large jump."""
        steps = self.max_steps if max_steps is None else max_steps
        u = self.norm.to_unit(np.asarray(q, np.float32))
        z = self.cpn(u)
        for k in range(steps):
            u = self._step(u, z)
            if k + 1 < steps:
                z = self.cpn(u)
                if z.max() <= self.restep_logit:
                    break
        return self.norm.from_unit(u).astype(np.float64)
