#!/usr/bin/env python
"""Teleop benchmark (same as `collect bench teleop`): see collect/bench/teleop.py."""
import runpy

runpy.run_module("collect.bench.teleop", run_name="__main__")
