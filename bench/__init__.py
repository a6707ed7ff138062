"""Benchmarks that print a table and write JSON under build/bench/; run from the repository root
as modules, e.g. `.venv/bin/python -m bench.render --quick`."""
