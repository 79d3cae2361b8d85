"""The separate environment for the ``particles`` baseline and the shared observation.

``particles`` pins NumPy < 2, which the package's own environment (NumPy 2) cannot hold, so
:func:`ensure_env` builds ``benchmarks/.particles-env`` (gitignored) with ``python -m venv``
from a CPython 3.10-3.12 interpreter it locates, and installs the pinned
``particles-requirements.txt`` from PyPI.  A stamp file records the requirements it was built
from; a changed file rebuilds the environment.  No JAX import here.
"""

from __future__ import annotations

import glob
import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from benchmarks import numpy_baseline as nb

__all__ = ["ENV_DIR", "REQUIREMENTS", "find_interpreter", "ensure_env", "paper_observation"]

HERE = Path(__file__).resolve().parent
ENV_DIR = HERE / ".particles-env"
REQUIREMENTS = HERE / "particles-requirements.txt"
_SUPPORTED = ((3, 10), (3, 11), (3, 12))  # NumPy 1.26 wheels exist for these


def _version(python: str) -> tuple[int, int] | None:
    try:
        out = subprocess.run([python, "-c", "import sys, venv; print(*sys.version_info[:2])"],
                             capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return None
    if out.returncode != 0:
        return None
    major, minor = map(int, out.stdout.split())
    return major, minor


def find_interpreter() -> str:
    """A CPython 3.10-3.12 with ``venv``: ``$PROBGRASP_PARTICLES_PYTHON``, PATH, then pyenv."""
    candidates = []
    if os.environ.get("PROBGRASP_PARTICLES_PYTHON"):
        candidates.append(os.environ["PROBGRASP_PARTICLES_PYTHON"])
    for minor in (11, 12, 10):
        if (p := shutil.which(f"python3.{minor}")):
            candidates.append(p)
    home = os.environ.get("PYENV_ROOT", os.path.expanduser("~/.pyenv"))
    for minor in (11, 12, 10):
        candidates += sorted(glob.glob(f"{home}/versions/3.{minor}*/bin/python3.{minor}"), reverse=True)
    candidates += [p for p in (shutil.which("python3"), sys.executable) if p]
    for c in candidates:
        if _version(c) in _SUPPORTED:
            return c
    raise RuntimeError(
        "particles baseline: no CPython 3.10-3.12 found (tried "
        + ", ".join(candidates) + "); set PROBGRASP_PARTICLES_PYTHON=/path/to/python3.11"
    )


def env_python() -> Path:
    return ENV_DIR / "bin" / "python"


def ensure_env(quiet: bool = True) -> Path:
    """Build (once) the environment and return its interpreter."""
    stamp = ENV_DIR / ".requirements.sha256"
    want = hashlib.sha256(REQUIREMENTS.read_bytes()).hexdigest()
    if env_python().exists() and stamp.exists() and stamp.read_text().strip() == want:
        return env_python()
    if ENV_DIR.exists():
        shutil.rmtree(ENV_DIR)
    python = find_interpreter()
    subprocess.run([python, "-m", "venv", str(ENV_DIR)], check=True)
    cmd = [str(env_python()), "-m", "pip", "install", "--disable-pip-version-check",
           "--no-input", "-r", str(REQUIREMENTS)]
    subprocess.run(cmd + (["--quiet"] if quiet else []), check=True)
    stamp.write_text(want + "\n")
    return env_python()


PAPER_GRASPS = ((0.0, 0.0, 0.0), (0.07, -0.32, -14.3))  # the paper's first and second grasp


def paper_observation(scenario=None, n_attempts: int = 2, seed: int = 0) -> dict:
    """Readings of the paper's grasps at the true pose, with fixed Gaussian noise.

    Returns JSON-able ``{"grasps", "distances", "touched", "true_pose"}`` (``n_attempts``
    rows): the data every engine of the SMC/NUTS/particles comparison conditions on.
    """
    if scenario is None:
        from probgrasp.models import Scenario

        scenario = Scenario()
    p = nb.params_from_scenario(scenario)
    true_pose = np.asarray(scenario.object.true_pose, float)
    grasps = np.asarray(PAPER_GRASPS[:n_attempts], float)
    d, t, _ = nb.contact(p, grasps, true_pose[None], np.float64)
    noise = np.random.default_rng(seed).standard_normal(d.shape) * p.noise_sd
    d = np.where(t, np.maximum(d + noise, 0.0), 0.0)
    return {"grasps": grasps.tolist(), "distances": d.tolist(), "touched": t.tolist(),
            "true_pose": true_pose.tolist()}
