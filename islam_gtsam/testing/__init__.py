"""Fixtures for tests and benchmarks, shipped with the package so both can import them: synthetic
PVGO problems from real ground truth (`problems`) and a rendered sequence that revisits places
(`revisit`). No product module imports this package (tests/test_layering.py)."""
