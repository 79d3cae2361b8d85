"""The compile budget (tests/compile_budget.py) fails a run that compiles more than it allows."""

from pathlib import Path

TESTS = Path(__file__).parent

THREE_EXECUTABLES = """
import jax
import numpy as np

def test_compiles():
    for n in (1, 2, 3):  # three shapes: three executables (NumPy inputs: no other compilation)
        jax.jit(lambda x: x * 2.0)(np.ones(n, np.float32)).block_until_ready()
"""


def _run(pytester, monkeypatch, budget):
    monkeypatch.setenv("PYTHONPATH", str(TESTS))
    monkeypatch.setenv("PROBGRASP_COMPILE_BUDGET", str(budget))
    monkeypatch.setenv("PROBGRASP_CACHE_DIR", "off")
    pytester.makepyfile(test_three=THREE_EXECUTABLES)
    return pytester.runpytest_subprocess("-p", "compile_budget", "-p", "no:cacheprovider",
                                         "-n", "0", timeout=300)


def test_a_run_over_its_compile_budget_fails(pytester, monkeypatch):
    over = _run(pytester, monkeypatch, budget=2)
    assert over.ret == 1
    over.assert_outcomes(passed=1)
    over.stdout.fnmatch_lines(["*FAILED compile budget: 3 XLA executables > budget 2*"])
    # (a run within its budget passes: every `make test` shows it, so no second subprocess here)
