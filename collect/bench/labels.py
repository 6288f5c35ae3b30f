"""Benchmark: the collision data generator's exact labeller, broad phase against all pairs.

The same hands (the generator's own mix: whole-hand and per-group near-boundary, uniform,
glove-like) are labelled twice on one core: by the narrow phase on every checked pair
(``label_batch_all_pairs``, the labeller the generator used before, and the reference) and by
coal's broad phase naming the pairs to check (``label_batch``), with and without the signed
distances; the two must agree label for label and distance for distance. Then ``generate``'s
throughput on all cores with the training recipe's mix. Last line: one JSON object with
``broadphase_us_per_hand``, ``allpairs_us_per_hand``, ``speedup_with_distance``,
``broadphase_labels_only_us_per_hand``, ``allpairs_labels_only_us_per_hand``,
``speedup_labels_only``, ``label_mismatches``, ``max_distance_diff_m``, ``generate_samples_per_s``,
``generate_workers``.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from collect.robots.leap import HandModel
from collect.train import collision_data as cd


def _timed(fn, *args):
    t0 = time.perf_counter()
    out = fn(*args)
    return out, time.perf_counter() - t0


def main(n: int = 600, n_generate: int = 20000) -> dict:
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core for the per-hand timings
        cores = None
    except (AttributeError, OSError):
        cores = 1
    hand = HandModel.project_right()
    cd.init_worker(None)  # the generator's samplers, in this process
    rng = np.random.default_rng(0)
    k = n // 4
    qs = np.concatenate(
        [
            cd.boundary_chunk((1, k, 0.05)),
            cd.group_boundary_chunk((2, k, 0.05)),
            rng.uniform(hand.lower, hand.upper, (k, 16)),
            cd.glove_like(rng, n - 3 * k, hand.lower, hand.upper),
        ]
    )
    rows = {}
    for with_distance in (True, False):
        new, t_new = _timed(cd.label_batch, hand, qs, with_distance)
        ref, t_ref = _timed(cd.label_batch_all_pairs, hand, qs, with_distance)
        mismatches = int(np.sum((new[0] != ref[0]).any(axis=1) | (new[3] != ref[3]).any(axis=(1, 2))))
        diff = max(float(np.nanmax(np.abs(new[j] - ref[j]))) for j in (1, 2, 4)) if with_distance else 0.0
        rows[with_distance] = (t_new / len(qs) * 1e6, t_ref / len(qs) * 1e6, mismatches, diff)
    try:
        os.sched_setaffinity(0, set(range(os.cpu_count() or 1)))
    except (AttributeError, OSError):
        pass
    workers = cores or cd.cpu_workers(None)
    share = n_generate // 10  # the recipe's mix: uniform, boundary, glove, group boundary
    t0 = time.perf_counter()
    cd.generate(
        share,
        3 * share,
        share,
        seed=5,
        with_distance=True,
        workers=workers,
        boundary_sigma=cd.RECIPE_JITTERS,
        n_group_boundary=n_generate - 5 * share,
    )
    rate = n_generate / (time.perf_counter() - t0)

    print(f"labeller benchmark: {len(qs)} hands (near-boundary, per-group near-boundary, uniform, glove), one core")
    print(f"{'':<28}{'broad phase us':>16}{'all pairs us':>14}{'speed-up':>10}{'mismatches':>12}")
    for with_distance, label in ((True, "labels + distances"), (False, "labels only")):
        b, a, m, _ = rows[with_distance]
        print(f"{label:<28}{b:>16.0f}{a:>14.0f}{a / b:>10.1f}{m:>12d}")
    print(
        f"largest distance difference: {rows[True][3]:.2e} m (distances exact within "
        f"{cd.DISTANCE_RANGE_M * 1e3:g} mm of contact, that value beyond)"
    )
    print(
        f"generate (recipe mix, with distances) on {workers} processes: {rate:.0f} samples/s "
        f"(580000 in {580000 / rate / 60:.1f} min)"
    )
    figures = {
        "broadphase_us_per_hand": round(rows[True][0], 1),
        "allpairs_us_per_hand": round(rows[True][1], 1),
        "speedup_with_distance": round(rows[True][1] / rows[True][0], 2),
        "broadphase_labels_only_us_per_hand": round(rows[False][0], 1),
        "allpairs_labels_only_us_per_hand": round(rows[False][1], 1),
        "speedup_labels_only": round(rows[False][1] / rows[False][0], 2),
        "label_mismatches": rows[True][2] + rows[False][2],
        "max_distance_diff_m": rows[True][3],
        "generate_samples_per_s": round(rate, 1),
        "generate_workers": workers,
    }
    print(json.dumps(figures))
    return figures


if __name__ == "__main__":
    main()
