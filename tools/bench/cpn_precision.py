#!/usr/bin/env python
"""CPN weight precision benchmark (same as `collect bench cpn-precision`): see collect/bench/cpn_precision.py."""
import runpy

runpy.run_module("collect.bench.cpn_precision", run_name="__main__")
