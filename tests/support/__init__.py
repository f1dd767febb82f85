"""Helpers shared by the tests and the benchmarks: independent reference solutions, stiff
cases, a Jacobian check, scene builders and a real ``parscale serve`` process.

Imported as ``from tests.support.analytic import ...`` from the repository root (pytest's
``pythonpath = ["."]``; the benchmarks run as ``python -m bench.<name>`` from there).
"""
