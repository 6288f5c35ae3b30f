"""Benchmark: the CPN's weights at a lower precision, what that does to its decisions, and what the
batch-1 kernels for it cost on this machine.

Why: the runtime's CPN call reads 3.1 MB of float32 weights per frame (more than a core's L2), and
its time is mostly that read (the retarget benchmark's anatomy pass). Fewer bytes per
weight would cut it only if (a) the rounded weights keep the CPN's decisions and (b) a kernel reads
them at batch 1 faster than numpy reads float32. This measures both, so the question is answered
by numbers on the machine at hand, not assumed.

(a) The shipped CPN's runtime weights (the standardisation and signs already folded in, as
``NumpyGroupedMLP`` holds them) are rounded to float16, bfloat16 or int8 (symmetric, one scale per
output unit), the hidden layers only or every layer; activations stay float32. Each variant's
largest logit is compared with the float32 CPN's on the retarget benchmark's sets
(``retarget.cpn_eval_sets``): how far the logits move, the fraction of 'any collision' decisions
that flip, and the balanced accuracy against the exact labels.
(b) One 256 x 256 layer at batch 1 on one core: numpy float32 (the runtime's), torch float32,
torch bfloat16 (oneDNN, native bf16 dot products where the CPU has them) and torch's int8
weight-only kernel (``torch._weight_int8pack_mm``, bfloat16 activations).

Last line: one JSON object with ``fp32_balanced_accuracy_20k`` and, per variant
(``fp16_hidden``, ``bf16_hidden``, ``int8_hidden``, ``fp16_all``, ``bf16_all``, ``int8_all``),
``<variant>_flip_frac_20k``, ``<variant>_balanced_accuracy_20k``, ``<variant>_max_logit_change_20k``;
and ``numpy_fp32_256_us``, ``torch_fp32_256_us``, ``torch_bf16_256_us``, ``torch_int8_256_us``,
``torch_bf16_vs_numpy`` (time ratio, > 1: slower than numpy), ``torch_int8_vs_numpy``.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np

from collect.bench.retarget import cpn_eval_sets
from collect.teleop.collision.nets import CollisionNets
from collect.teleop.collision.runtime import DEFAULT_WEIGHTS
from collect.train.collision_train import binary_metrics


def round_fp16(w: np.ndarray) -> np.ndarray:
    return w.astype(np.float16).astype(np.float32)


def round_bf16(w: np.ndarray) -> np.ndarray:
    """float32 -> the nearest bfloat16 (round half to even), back as float32."""
    bits = np.ascontiguousarray(w, np.float32).view(np.uint32).astype(np.uint64)
    bits = (bits + 0x7FFF + ((bits >> 16) & 1)) & 0xFFFF0000
    return bits.astype(np.uint32).view(np.float32).reshape(w.shape)


def round_int8(w: np.ndarray) -> np.ndarray:
    """Symmetric int8 with one scale per output unit (``w``: (MLPs, in, out)), back as float32."""
    scale = np.maximum(np.abs(w).max(axis=-2, keepdims=True), np.float32(1e-30)) / np.float32(127.0)
    return (np.clip(np.round(w / scale), -127, 127) * scale).astype(np.float32)


ROUNDINGS = {"fp16": round_fp16, "bf16": round_bf16, "int8": round_int8}


def rounded_nets(weights: Path, rounding, layers: str) -> CollisionNets:
    """The nets from ``weights`` with the CPN's runtime weights rounded in place (``layers``:
    'hidden', every layer but the first and last, or 'all')."""
    nets = CollisionNets.load(weights)
    for _, W, _ in nets.cpn._classes:
        picked = range(1, len(W) - 1) if layers == "hidden" else range(len(W))
        for k in picked:
            W[k][...] = rounding(W[k])  # in place: the runtime's buffers keep pointing at them
    return nets


def largest_logits(nets: CollisionNets, qs: np.ndarray) -> np.ndarray:
    return np.array([nets.group_logits(q).max() for q in qs])


def _time_us(fn, n: int = 3000) -> float:
    for _ in range(min(200, n)):
        fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        ts.append(time.perf_counter_ns() - t0)
    return float(np.median(ts)) / 1e3


def kernel_times(width: int = 256, n: int = 3000) -> dict:
    import torch

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    w = (rng.standard_normal((width, width)) / np.sqrt(width)).astype(np.float32)
    x = rng.standard_normal((1, width)).astype(np.float32)
    out = np.empty((1, width), np.float32)
    wt, xt = torch.from_numpy(w.T.copy()), torch.from_numpy(x)  # torch's linear: (out, in)
    wb, xb = wt.bfloat16(), xt.bfloat16()
    wi = torch.from_numpy(np.ascontiguousarray(np.clip(np.round(w.T * 127 / np.abs(w).max()), -127, 127), np.int8))
    scales = torch.full((width,), float(np.abs(w).max() / 127), dtype=torch.bfloat16)
    return {
        "numpy_fp32": _time_us(lambda: np.matmul(x, w, out=out), n),
        "torch_fp32": _time_us(lambda: torch.nn.functional.linear(xt, wt), n),
        "torch_bf16": _time_us(lambda: torch.nn.functional.linear(xb, wb), n),
        "torch_int8": _time_us(lambda: torch._weight_int8pack_mm(xb, wi, scales), n),
    }


def main(weights: Path = DEFAULT_WEIGHTS) -> dict:
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    boundary, uniform, boundary_20k = cpn_eval_sets()
    sets = {"boundary_3k": boundary, "boundary_20k": boundary_20k, "uniform_3k": uniform}
    base = CollisionNets.load(weights)
    threshold = base.logit_threshold
    z32 = {k: largest_logits(base, s.q) for k, s in sets.items()}
    acc32 = {k: binary_metrics(z32[k] > threshold, s.any)["balanced_accuracy"] for k, s in sets.items()}
    print(f"CPN weights {weights}: float32 balanced accuracy " + ", ".join(f"{k} {v:.4f}" for k, v in acc32.items()))
    print(f"{'weights':<14}{'set':<14}{'max |dlogit|':>13}{'p99 |dlogit|':>13}{'flipped':>10}{'bal. acc':>10}")
    figures = {"fp32_balanced_accuracy_20k": round(acc32["boundary_20k"], 4)}
    for layers in ("hidden", "all"):
        for name, rounding in ROUNDINGS.items():
            nets = rounded_nets(weights, rounding, layers)
            variant = f"{name}_{layers}"
            for k, s in sets.items():
                z = largest_logits(nets, s.q)
                dz = np.abs(z - z32[k])
                flips = float(np.mean((z > threshold) != (z32[k] > threshold)))
                acc = binary_metrics(z > threshold, s.any)["balanced_accuracy"]
                print(f"{variant:<14}{k:<14}{dz.max():>13.3f}{np.percentile(dz, 99):>13.3f}{flips:>10.5f}{acc:>10.4f}")
                if k == "boundary_20k":
                    figures.update(
                        {
                            f"{variant}_flip_frac_20k": round(flips, 5),
                            f"{variant}_balanced_accuracy_20k": round(acc, 4),
                            f"{variant}_max_logit_change_20k": round(float(dz.max()), 4),
                        }
                    )
    t = kernel_times()
    print("one 256 x 256 layer at batch 1, one core (median us): " + ", ".join(f"{k} {v:.2f}" for k, v in t.items()))
    figures.update({f"{k}_256_us": round(v, 2) for k, v in t.items()})
    figures["torch_bf16_vs_numpy"] = round(t["torch_bf16"] / t["numpy_fp32"], 2)
    figures["torch_int8_vs_numpy"] = round(t["torch_int8"] / t["numpy_fp32"], 2)
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
