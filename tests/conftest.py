import os
from types import SimpleNamespace

import pytest

# NUTS runs chains in parallel on host devices; the count must be set before JAX starts.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
os.environ.setdefault("MPLBACKEND", "Agg")
# the demo draws its figures in this process: a spawned figure process per demo test would add
# its imports (~2.5 s of a CPU) to each (tests/test_reports.py runs the pool once)
os.environ.setdefault("PROBGRASP_FIGURE_WORKERS", "0")

from probgrasp.jaxconfig import configure  # noqa: E402

# The persistent compilation cache from the first compilation on (the CLI commands that tests
# run in-process would turn it on later anyway): the two xdist workers and the CLI
# subprocesses then load what another process already compiled instead of compiling it again,
# which on an empty cache (a fresh clone) is most of the fast suite's time.  Same directory as
# the CLI's ($PROBGRASP_CACHE_DIR, else the user cache dir; PROBGRASP_CACHE_DIR=off disables).
configure()

from probgrasp.programs import suspend  # noqa: E402

# No stored programs in the test processes: a test that patches the code a program traces must
# see it traced (the store's key is the source on disk).  The CLI runs that tests start as
# subprocesses use the store, like a user's commands; tests/test_programs.py checks it.
suspend("in-process tests")

# the compile counter, its per-test log and the fast suite's compile budget
pytest_plugins = ["compile_budget", "pytester"]


@pytest.fixture
def cli(capsys):
    """``cli(*args)``: run ``probgrasp *args`` in-process; ``(returncode, stdout, stderr)``."""
    from probgrasp.cli import main

    def run(*args):
        capsys.readouterr()
        rc = main([str(a) for a in args])
        out = capsys.readouterr()
        return SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)

    return run
