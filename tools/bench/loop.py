#!/usr/bin/env python
"""Loop benchmark (same as `collect bench loop`): see collect/bench/loop.py."""
import runpy

runpy.run_module("collect.bench.loop", run_name="__main__")
