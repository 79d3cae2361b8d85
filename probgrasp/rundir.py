"""Run directories: created whole or not at all, never overwritten by accident.

A run is built in a staging directory beside its destination (``OUT.partial-<pid>``) and
moved into place only when complete, so an interrupted run never leaves a half-written run
directory, and an existing one is only replaced with ``--force``.  Resumable commands
(``compare --resume``) write each finished unit of work as its own file under
``OUT/partial/`` instead, and skip units already there.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

__all__ = ["RunDirError", "staged_run_dir", "check_destination", "write_json", "read_json"]


class RunDirError(RuntimeError):
    """A run directory cannot be created, read or replaced; the message says why."""


def check_destination(out: Path, *, force: bool, resume: bool = False) -> None:
    """Refuse to clobber: an existing non-empty ``out`` needs ``force`` (or ``resume``)."""
    if out.exists() and not out.is_dir():
        raise RunDirError(f"--out: {out} exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not (force or resume):
        raise RunDirError(f"--out: {out} already exists; pass --force to replace it")


@contextlib.contextmanager
def staged_run_dir(out: Path, *, force: bool):
    """Yield a staging directory; on success it atomically becomes ``out``.

    On an exception the staging directory is removed and ``out`` is untouched.
    """
    out = Path(out)
    check_destination(out, force=force)
    out.parent.mkdir(parents=True, exist_ok=True)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir()
    try:
        yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    old = None
    if out.exists():
        old = out.parent / f".{out.name}.old-{os.getpid()}"
        os.replace(out, old)
    os.replace(stage, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def write_json(path: Path, data) -> None:
    """Write JSON atomically (temporary file, then rename); NaN/inf are refused, not written."""
    from probgrasp.reports.io import atomic_write_text

    atomic_write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n")


def read_json(path: Path):
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise RunDirError(f"{path}: missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise RunDirError(f"{path}: unreadable or corrupt ({e})") from None
