"""Offline training of the learned parts (ground truth from the robot models, fitting, manifests).

Like the benchmarks, this sits beside the runtime flow: it may read robot models and write the
weights that collect/teleop loads; nothing at runtime imports it.
"""
