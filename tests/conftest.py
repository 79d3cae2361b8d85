import json
import os

# NUTS runs chains in parallel on host devices; the count must be set before JAX starts.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("MPLBACKEND", "Agg")

import pytest  # noqa: E402
from jax_compiles import compile_counter  # noqa: E402

from probgrasp.jaxconfig import configure  # noqa: E402

# The persistent compilation cache from the first compilation on (the CLI commands that tests
# run in-process would turn it on later anyway): the two xdist workers and the CLI
# subprocesses then load what another process already compiled instead of compiling it again,
# which on an empty cache (a fresh clone) is most of the fast suite's time.  Same directory as
# the CLI's ($PROBGRASP_CACHE_DIR, else the user cache dir; PROBGRASP_CACHE_DIR=off disables).
configure()

# --- the fast suite's compile budget --------------------------------------------------------
# Most of a fresh clone's `make test` is XLA compiling, so the number of executables the fast
# suite asks XLA for is what keeps it fast.  The test processes' executables (persistent-cache
# hits included, so the count does not depend on what an earlier run left in the cache; CLI
# subprocesses not included) are summed over the xdist workers, and a run of the whole fast
# suite (`-m "not slow"`, no paths or -k) with at most two workers fails when the sum exceeds
# COMPILE_BUDGET.  $PROBGRASP_COMPILE_BUDGET overrides the budget and applies the check to any
# selection (to try it on a few files).  Set from measurement: see the comment on the number.
COMPILE_BUDGET = 4000  # provisional, replaced by a measured figure
_MAX_WORKERS = 2  # more workers compile more duplicates; the budget was measured at -n 2

_COUNTER = compile_counter()
_WORKER_TOTALS: list[int] = []


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """Append each test's compilations to ``$PROBGRASP_COMPILE_LOG`` (JSON lines), if set."""
    before = _COUNTER.snapshot()
    yield
    path = os.environ.get("PROBGRASP_COMPILE_LOG")
    if path:
        n, hits, secs, k = _COUNTER.snapshot()
        rec = {"test": item.nodeid, "compiles": n - before[0], "hits": hits - before[1],
               "seconds": round(secs - before[2], 3), "names": _COUNTER.names[before[3]:k]}
        with open(path, "a") as fh:
            fh.write(json.dumps(rec) + "\n")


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
        and (getattr(config.option, "numprocesses", None) or 0) <= _MAX_WORKERS
    )
    return COMPILE_BUDGET if whole_fast_suite else None


def pytest_sessionfinish(session, exitstatus):
    config = session.config
    if hasattr(config, "workerinput"):  # an xdist worker: report to the controller
        config.workeroutput["xla_executables"] = _COUNTER.executables
        return
    total = sum(_WORKER_TOTALS) if _WORKER_TOTALS else _COUNTER.executables
    budget = _budget(config)
    config._xla_compiles = (total, budget)
    if budget is not None and total > budget and exitstatus == pytest.ExitCode.OK:
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    total, budget = getattr(config, "_xla_compiles", (None, None))
    if total is None:
        return
    line = f"XLA executables compiled by the test processes: {total}"
    if budget is None:
        terminalreporter.write_line(line)
    elif total > budget:
        terminalreporter.write_sep(
            "=", f"FAILED compile budget: {total} XLA executables > budget {budget} "
            "(share compiled configurations across tests, or raise COMPILE_BUDGET in "
            "tests/conftest.py saying why)", red=True)
    else:
        terminalreporter.write_line(f"{line} (budget {budget})")
