"""Benchmarks that print a table and write JSON under build/bench/; run from the repository root
as modules, e.g. `.venv/bin/python -m bench.render --quick`."""

import importlib.util
import sys
import types
from pathlib import Path

# The benchmarks use the test factories (tests.factories, tests.integration.helpers). tests/ is
# a namespace package, and draccus (a lerobot dependency) installs a regular top-level `tests`
# package into site-packages, which wins over it outside pytest: bind the name to ours.
_TESTS = Path(__file__).resolve().parents[1] / "tests"
_spec = importlib.util.find_spec("tests") if "tests" not in sys.modules else None
if _spec is not None and str(_TESTS) not in (_spec.submodule_search_locations or []):
    _ours = types.ModuleType("tests")
    _ours.__path__ = [str(_TESTS)]
    sys.modules["tests"] = _ours
