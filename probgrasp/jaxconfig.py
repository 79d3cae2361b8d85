"""Process-wide JAX settings: host device count and the persistent compilation cache.

Call :func:`configure` once, at the top of an entry point, *before* ``jax`` is first imported:
XLA reads ``XLA_FLAGS`` when its CPU backend starts, so the host device count (NUTS runs its
chains in parallel on host devices) can only be set before then.  The compilation cache can be
enabled at any time before the first compilation.

The cache lives in a per-user directory (``$PROBGRASP_CACHE_DIR``, else
``$XDG_CACHE_HOME/probgrasp/jax``, else ``~/.cache/probgrasp/jax``), never in the git tree, so a
second run of the same program loads its compiled executables from disk instead of re-running
XLA (the dominant start-up cost on a 2-core machine).  ``PROBGRASP_CACHE_DIR=off`` disables it.
"""

from __future__ import annotations

import os
import sys
import warnings
from pathlib import Path
from typing import NamedTuple

__all__ = ["JaxSettings", "configure", "default_cache_dir", "DEVICE_FLAG"]

DEVICE_FLAG = "--xla_force_host_platform_device_count"
_OFF = {"off", "none", "0", "false", "no"}


class JaxSettings(NamedTuple):
    """What :func:`configure` did."""

    cache_dir: Path | None  # persistent compilation cache, None when disabled
    host_devices: int | None  # the device count XLA_FLAGS asks for (None: flag not ours/absent)
    device_flag_set: bool  # this call added the device-count flag to XLA_FLAGS
    jax_was_imported: bool  # jax was already imported, so a new device count could not apply


def default_cache_dir() -> Path | None:
    """``$PROBGRASP_CACHE_DIR`` (``off`` disables), else the user cache dir ``.../probgrasp/jax``."""
    env = os.environ.get("PROBGRASP_CACHE_DIR")
    if env is not None and env.strip():
        if env.strip().lower() in _OFF:
            return None
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "probgrasp" / "jax"


def _flag_count(flags: str) -> int | None:
    for tok in flags.split():
        if tok.startswith(DEVICE_FLAG + "="):
            try:
                return int(tok.split("=", 1)[1])
            except ValueError:
                return None
    return None


def configure(cache_dir: str | os.PathLike | None = None, host_devices: int | None = None, *,
              cache: bool = True) -> JaxSettings:
    """Set the host device count (if not already set) and enable the persistent cache.

    Parameters
    ----------
    cache_dir : path, optional
        Compilation cache directory; default :func:`default_cache_dir`.  Created if missing.
    host_devices : int, optional
        Number of XLA host (CPU) devices; default ``os.cpu_count()``.  Ignored when
        ``XLA_FLAGS`` already carries ``--xla_force_host_platform_device_count`` (the user's
        choice wins), and without effect once ``jax`` has been imported (a warning says so).
    cache : bool
        ``False`` leaves the persistent cache off (e.g. to measure cold compile times).

    Returns
    -------
    JaxSettings
    """
    if host_devices is not None and (not isinstance(host_devices, int) or host_devices < 1):
        raise ValueError(f"host_devices: must be an integer >= 1, got {host_devices!r}")
    jax_was_imported = "jax" in sys.modules
    flags = os.environ.get("XLA_FLAGS", "")
    existing = _flag_count(flags)
    flag_set = False
    if existing is None and DEVICE_FLAG not in flags:
        count = host_devices or os.cpu_count() or 1
        if jax_was_imported:
            warnings.warn(
                "probgrasp.jaxconfig.configure: jax is already imported, so the host device count "
                f"({count}) cannot take effect; call configure() before importing jax",
                RuntimeWarning, stacklevel=2,
            )
        else:
            os.environ["XLA_FLAGS"] = f"{flags} {DEVICE_FLAG}={count}".strip()
            flag_set = True
        existing = count if flag_set else None

    path = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    path = path if cache else None
    import jax

    if path is not None:
        path = path.resolve()
        path.mkdir(parents=True, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", str(path))
        # Cache every executable: on 2 cores even "small" compilations add up at start-up.
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return JaxSettings(path, existing, flag_set, jax_was_imported)
