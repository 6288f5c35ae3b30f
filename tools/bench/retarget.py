#!/usr/bin/env python
"""Retargeting benchmark (same as `collect bench retarget`): see collect/bench/retarget.py."""
import runpy

runpy.run_module("collect.bench.retarget", run_name="__main__")
