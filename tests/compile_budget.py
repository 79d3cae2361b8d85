"""Pytest plugin: the fast suite's compile budget, and a per-test compile log.

Most of a fresh clone's ``make test`` is XLA compiling, so the number of executables the fast
suite asks XLA for is what keeps it fast.  This plugin counts the executables of the test
processes (persistent-cache hits included, so the count does not depend on what an earlier run
left in the cache; CLI subprocesses are not counted), sums them over the xdist workers, and
fails a run of the whole fast suite (``-m "not slow"`` over the testpaths, no ``-k``, at most
``MAX_WORKERS`` workers) whose sum exceeds ``COMPILE_BUDGET``.

``$PROBGRASP_COMPILE_BUDGET`` overrides the budget and applies the check to any selection (to try
it on a few files); ``$PROBGRASP_COMPILE_LOG=path`` appends one JSON line per test (its
executables, cache hits, compile seconds and the jitted functions' names) to find the tests
that compile most.
"""

import json
import os

import pytest
from jax_compiles import compile_counter

# Set from measurement: the whole fast suite (`-n 2 -m "not slow"`, --dist loadfile, empty
# compilation cache, fresh clone) asked XLA for 2636 executables on 2026-12-17 after engines of
# equal settings shared their compiled functions (3161 before), and for 3189 later that day,
# after issues 22, 23 and 28 added ~90 tests (the new boundary, report-consistency, outcome and
# session checks run small engines of their own).  About 16% above that leaves room for the
# scheduling of files onto the two workers (files sharing an executable on one worker compile it
# once; which files share a worker changes from run to run: 3002 and 3026 in two warm-cache runs
# of the same commit) but not for a new family of configurations.
COMPILE_BUDGET = 3700
MAX_WORKERS = 2  # more workers compile more duplicates; the budget was measured at -n 2

_COUNTER = compile_counter()
_WORKER_TOTALS: list[int] = []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    before = _COUNTER.snapshot()
    yield
    path = os.environ.get("PROBGRASP_COMPILE_LOG")
    if path:
        n, hits, secs, k = _COUNTER.snapshot()
        rec = {"test": item.nodeid, "compiles": n - before[0], "hits": hits - before[1],
               "seconds": round(secs - before[2], 3), "names": _COUNTER.names[before[3]:k]}
        with open(path, "a") as fh:
            fh.write(json.dumps(rec) + "\n")


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """xdist controller: collect each worker's count."""
    count = getattr(node, "workeroutput", {}).get("xla_executables")
    if count is not None:
        _WORKER_TOTALS.append(count)


def _budget(config) -> int | None:
    """The budget that applies to this run, or None when the run is not the whole fast suite."""
    override = os.environ.get("PROBGRASP_COMPILE_BUDGET")
    if override:
        return int(override)
    whole_fast_suite = (
        config.args_source == pytest.Config.ArgsSource.TESTPATHS
        and config.option.markexpr == "not slow"
        and not config.option.keyword
        and (getattr(config.option, "numprocesses", None) or 0) <= MAX_WORKERS
    )
    return COMPILE_BUDGET if whole_fast_suite else None


def pytest_sessionfinish(session, exitstatus):
    config = session.config
    if hasattr(config, "workerinput"):  # an xdist worker: report to the controller
        config.workeroutput["xla_executables"] = _COUNTER.executables
        return
    total = sum(_WORKER_TOTALS) if _WORKER_TOTALS else _COUNTER.executables
    budget = _budget(config)
    config.stash[_RESULT] = (total, budget)
    if budget is not None and total > budget and exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


_RESULT = pytest.StashKey[tuple]()


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    total, budget = config.stash.get(_RESULT, (None, None))
    if total is None:
        return
    line = f"XLA executables compiled by the test processes: {total}"
    if budget is None:
        terminalreporter.write_line(line)
    elif total > budget:
        terminalreporter.write_sep(
            "=", f"FAILED compile budget: {total} XLA executables > budget {budget} (share "
            "compiled configurations across tests, or raise COMPILE_BUDGET in "
            "tests/compile_budget.py saying why)", red=True)
    else:
        terminalreporter.write_line(f"{line} (budget {budget})")
