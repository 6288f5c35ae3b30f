#!/usr/bin/env python
"""Preview benchmark (same as `collect bench preview`): see collect/bench/preview.py."""
import runpy

runpy.run_module("collect.bench.preview", run_name="__main__")
