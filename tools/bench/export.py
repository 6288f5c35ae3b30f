#!/usr/bin/env python
"""Export benchmark (same as `collect bench export`): see collect/bench/export.py."""
import runpy

runpy.run_module("collect.bench.export", run_name="__main__")
