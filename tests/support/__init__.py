"""Test support that is not the product: imported by the tests (tests/ is on their path) and by
scripts/bench_fuzz.py, never by pipeline, node, replay or msgs."""
