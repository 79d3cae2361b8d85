"""Atomic writes (temporary file in the same directory, then ``os.replace``) and DataTree I/O.

A reader never sees a half-written file: a crash leaves the old file (or none) in place.
"""

from __future__ import annotations

import contextlib
import os
import signal
import tempfile
import threading
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np
import xarray as xr

__all__ = ["atomic_write_text", "atomic_write_bytes", "save_datatree", "save_datatrees", "load_datatree",
           "read_back", "atomic_path"]

# netCDF4-python (libnetcdf): writes and reads a belief ~7x faster than h5netcdf here
NETCDF_ENGINE = "netcdf4"


@contextlib.contextmanager
def atomic_path(path, suffix: str | None = None):
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or ".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp makes 0600 files; give the result the permissions a plain open() would
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; returns the path."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def atomic_write_text(path, text: str) -> Path:
    """Write UTF-8 ``text`` to ``path`` atomically; returns the path."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def save_datatree(dt: xr.DataTree, path) -> Path:
    """Write a DataTree to netCDF-4 (``NETCDF_ENGINE``) atomically; returns the path.

    The tree is remembered as :func:`load_datatree` would read it back (when every attribute is
    of a kind whose netCDF round trip is known), so that a run's figures and report do not read
    again what it has just written (a netCDF read costs as much as the write).
    """
    path = Path(path)
    _write_netcdf(dt, path)
    _remember_written(dt, path)
    return path


@contextlib.contextmanager
def _interrupt_after():
    """Hold Ctrl-C (SIGINT) until the block ends, then raise ``KeyboardInterrupt``: one raised
    inside a netCDF4 read or write leaves xarray's netCDF lock held, and the clean-up that
    follows waits for it forever (the command hangs).  The main thread only (signal handlers
    live there), and only where SIGINT has Python's default handler."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    caught = []
    previous = signal.signal(signal.SIGINT, lambda signum, frame: caught.append(signum))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if caught:
        raise KeyboardInterrupt


def _write_netcdf(dt: xr.DataTree, path: Path) -> None:
    with atomic_path(path, suffix=".nc") as tmp, _interrupt_after():
        dt.to_netcdf(tmp, engine=NETCDF_ENGINE)


def _write_all(items) -> None:
    """``(tree, path)`` pairs written and remembered (in a pool's process too: the run's report
    may be built there, :func:`probgrasp.report.build_report_beside`)."""
    for dt, path in items:
        _write_netcdf(dt, path)
        _remember_written(dt, path)


def _remember_written(dt: xr.DataTree, path: Path) -> None:
    tree = read_back(dt)
    if tree is not None:
        _remember(_file_key(path), tree)


def save_datatrees(items, *, pool=None):
    """Write each ``(tree, path)`` of ``items`` as :func:`save_datatree` does; with a ``pool``
    (a ``concurrent.futures`` process pool: ``probgrasp.reports.figure_pool``) in its process,
    while this one goes on.

    Returns ``(wait, trees)``: ``trees`` are the trees as a read of the files gives them back
    (:func:`read_back`; None for one whose round trip is not known), made once here; ``wait()``
    returns once every file is written, and from then on this process's reads of them are
    served from those trees as after :func:`save_datatree`; it raises what the writing raised,
    and a second call does nothing.  Without a pool (or with a broken one) the files are
    written before this returns; a pool's process that dies before it has written them leaves
    them to ``wait()``, which writes them here.
    """
    items = [(dt, Path(path)) for dt, path in items]
    trees = [read_back(dt) for dt, _ in items]

    def remember():
        for (_, path), tree in zip(items, trees, strict=True):
            if tree is not None:
                _remember(_file_key(path), tree)

    def here():
        _write_all(items)
        remember()

    future = None
    if pool is not None:
        try:
            future = pool.submit(_write_all, items)
        except BrokenProcessPool:
            future = None
    if future is None:
        here()
        return (lambda: None), trees

    done = []

    def wait():
        if done:
            return
        try:
            future.result()
        except BrokenProcessPool:
            here()
        else:
            remember()
        done.append(True)

    return wait, trees


_LOADED: dict[tuple, xr.DataTree] = {}
_LOADED_MAX = 64

# attribute types -> the type a netCDF-4 read gives them back
_ATTR_READ_BACK = {str: str, int: np.int64, float: np.float64, np.int64: np.int64,
                   np.float64: np.float64}


def read_back(dt: xr.DataTree) -> xr.DataTree | None:
    """A deep copy of ``dt`` as :func:`load_datatree` gives it back once saved (its attributes
    typed as a netCDF read returns them), or None when an attribute is of a kind whose round
    trip is not known (then the file must be read)."""
    out = dt.copy(deep=True)
    for node in out.subtree:
        for holder in (node, *node.variables.values()):
            for k, v in holder.attrs.items():
                if isinstance(v, list) and v and all(type(x) is str for x in v):
                    continue  # a list of strings reads back as one
                kind = _ATTR_READ_BACK.get(type(v))
                if kind is None:
                    return None
                holder.attrs[k] = kind(v)
    return out


def _file_key(path: Path) -> tuple:
    st = path.stat()
    return (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)


def _remember(key: tuple, dt: xr.DataTree) -> None:
    if len(_LOADED) >= _LOADED_MAX:
        _LOADED.pop(next(iter(_LOADED)))
    _LOADED[key] = dt


def load_datatree(path) -> xr.DataTree:
    """Read a DataTree written by :func:`save_datatree`, fully into memory (file closed).

    Raises ``FileNotFoundError`` / ``ValueError`` naming the file when it is missing or corrupt.
    Reads are memoised per process on the file's identity (path, inode, size, mtime): the
    report reads each belief three times (figures twice, diagnostics once), and opening a
    netCDF DataTree costs ~0.3 s; :func:`save_datatree` seeds the memo.  A rewritten file is
    read again; callers get a deep copy.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such DataTree file")
    key = _file_key(path)
    if key not in _LOADED:
        try:
            with _interrupt_after(), xr.open_datatree(path, engine=NETCDF_ENGINE) as dt:
                loaded = dt.load()
        except (OSError, ValueError, KeyError) as e:
            raise ValueError(f"{path}: not a readable netCDF DataTree ({type(e).__name__}: {e})") from e
        _remember(key, loaded)
    return _LOADED[key].copy(deep=True)
