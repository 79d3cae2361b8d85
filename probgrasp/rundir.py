"""Run directories: created whole or not at all, never overwritten by accident.

A run is built in a staging directory beside its destination (``OUT.partial-<pid>``) and
moved into place only when complete, so an interrupted run never leaves a half-written run
directory, and an existing one is only replaced with ``--force``.  Resumable commands
(``compare --resume``) write each finished unit of work as its own file under
``OUT/partial/`` instead, and skip units already there.

:func:`check_writable` tries the destination before any work (a run that cannot be saved is
refused up front, leaving nothing behind), and an ``OSError`` while writing a run (a full
disk, a vanished mount) becomes a :class:`RunDirError` naming ``--out`` and the OS reason.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path

__all__ = ["RunDirError", "staged_run_dir", "check_destination", "check_writable", "output_errors",
           "write_json", "read_json"]


class RunDirError(RuntimeError):
    """A run directory cannot be created, read or replaced; the message says why."""


def check_destination(out: Path, *, force: bool, resume: bool = False) -> None:
    """Refuse to clobber: an existing non-empty ``out`` needs ``force`` (or ``resume``)."""
    if out.exists() and not out.is_dir():
        raise RunDirError(f"--out: {out} exists and is not a directory")
    if out.exists() and any(out.iterdir()) and not (force or resume):
        raise RunDirError(f"--out: {out} already exists; pass --force to replace it")


def _reason(e: OSError) -> str:
    return e.strerror or str(e) or type(e).__name__


def check_writable(out: Path) -> None:
    """Refuse an ``out`` that cannot be written, before any work and leaving no trace.

    Creates the missing parents of ``out`` and a probe directory where the staging directory
    will go (and inside ``out`` when it already exists: ``compare`` writes into it), then
    removes what it created.  Raises :class:`RunDirError` naming ``--out`` and the OS reason.
    """
    out = Path(out)
    created = []
    try:
        missing = [p for p in (out.parent, *out.parent.parents) if not p.exists()]
        for p in reversed(missing):
            p.mkdir()
            created.append(p)
        for where in (out.parent, out) if out.is_dir() else (out.parent,):
            probe = where / f".{out.name}.probe-{os.getpid()}"
            probe.mkdir()
            created.append(probe)
    except OSError as e:
        raise RunDirError(f"--out: cannot write {out}: {_reason(e)}") from None
    finally:
        for p in reversed(created):
            with contextlib.suppress(OSError):
                p.rmdir()


@contextlib.contextmanager
def output_errors(out: Path):
    """Turn an ``OSError`` on a path inside ``out`` (or its staging directory) into a
    :class:`RunDirError` naming ``--out``; other errors pass unchanged."""
    out = Path(out)
    try:
        yield
    except OSError as e:
        names = [str(f) for f in (e.filename, e.filename2) if f]
        ours = (str(out.parent / f".{out.name}."), str(out) + os.sep)
        if any(n == str(out) or n.startswith(ours) for n in names):
            raise RunDirError(f"--out: cannot write {out}: {_reason(e)}") from e
        raise


@contextlib.contextmanager
def staged_run_dir(out: Path, *, force: bool):
    """Yield a staging directory; on success it atomically becomes ``out``.

    On an exception the staging directory is removed and ``out`` is untouched.
    """
    out = Path(out)
    check_destination(out, force=force)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    with output_errors(out):
        out.parent.mkdir(parents=True, exist_ok=True)
        if stage.exists():
            shutil.rmtree(stage)
        stage.mkdir()
    try:
        with output_errors(out):
            yield stage
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise
    old = None
    try:
        with output_errors(out):
            if out.exists():
                old = out.parent / f".{out.name}.old-{os.getpid()}"
                os.replace(out, old)
            os.replace(stage, out)
    except BaseException:
        if old is not None and not out.exists():
            os.replace(old, out)  # put the previous run back
        shutil.rmtree(stage, ignore_errors=True)
        raise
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
