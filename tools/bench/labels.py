#!/usr/bin/env python
"""Collision labeller benchmark (same as `collect bench labels`): see collect/bench/labels.py."""
import runpy

runpy.run_module("collect.bench.labels", run_name="__main__")
