#!/usr/bin/env python
"""Align benchmark (same as `collect bench align`): see collect/bench/align.py."""
import runpy

runpy.run_module("collect.bench.align", run_name="__main__")
