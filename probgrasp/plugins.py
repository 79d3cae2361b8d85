"""Plugins from outside the repository: a user's models and engines, by file or module name.

A plugin is ordinary Python that registers things when imported::

    # my_plugin.py
    import dataclasses
    from probgrasp.models import PAPER_MODEL, register
    from probgrasp.inference.engines import register_engine

    register(dataclasses.replace(PAPER_MODEL, name="mine", ...))
    register_engine("my-engine", MyEngine)

and is loaded with ``--plugin my_plugin.py`` (a file) or ``--plugin package.module`` (an
importable module) on any command, before the scenario is read, so a scenario may name the
plugin's model.  Installed packages can instead declare entry points in the groups
``probgrasp.models`` and ``probgrasp.engines`` (loaded the first time a registry is read).

A file is imported under a module name derived from its resolved path
(``probgrasp_plugin_<stem>_<hash>``), so loading the same file twice -- ``demo`` then
``report`` in one process, or the same file by two spellings of its path -- imports it once.

Every command that writes a run directory records what it loaded in ``OUT/plugins.json``
(:func:`write_plugins_json`): a JSON list of ``{"spec", "path", "module", "sha256"}`` records
(``path`` and ``sha256`` are ``None`` for a module).  A plugin is code, so a directory's
records are loaded again (:func:`load_recorded_plugins`) only on the user's explicit word:
``probgrasp report --trust-plugins``, or ``session plan`` / ``observe`` on the user's own
session.  The recorded ``path`` is the absolute path of the user's own file (it is not read
from inside the directory); a file whose sha256 differs from the recorded one, or a record
without one, is always refused.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import re
import sys
from pathlib import Path

from probgrasp.rundir import RunDir, RunDirError

__all__ = ["PluginError", "load_plugin", "load_plugins", "load_entry_points", "write_plugins_json",
           "read_plugins_json", "load_recorded_plugins"]

_MODULE_PREFIX = "probgrasp_plugin_"


class PluginError(RuntimeError):
    """A plugin cannot be found or imported; the one-line message names it."""


def _is_file_spec(spec: str) -> bool:
    return spec.endswith(".py") or "/" in spec or "\\" in spec or Path(spec).is_file()


def _module_name(path: Path) -> str:
    stem = re.sub(r"\W", "_", path.stem) or "plugin"
    digest = hashlib.sha1(str(path).encode()).hexdigest()[:12]
    return f"{_MODULE_PREFIX}{stem}_{digest}"


def _reason(e: BaseException) -> str:
    text = str(e).splitlines()[0] if str(e) else ""
    if isinstance(e, ModuleNotFoundError):
        return text or type(e).__name__
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def load_plugin(spec) -> dict:
    """Import the plugin ``spec`` (a ``.py`` file path or a dotted module name) once.

    Returns its record ``{"spec", "path", "module", "sha256"}``; raises :class:`PluginError`
    ("--plugin: cannot import 'x.py': <reason>") when it is missing or its import fails.
    """
    spec = str(spec)
    if not spec.strip():
        raise PluginError("--plugin: give a .py file or a module name, got ''")
    from probgrasp.programs import suspend

    suspend(f"plugin {spec!r} loaded")  # a plugin's code is not in a stored program's key
    if _is_file_spec(spec):
        path = Path(spec).expanduser()
        if not path.is_file():
            raise PluginError(f"--plugin: cannot import {spec!r}: no such file")
        path = path.resolve()
        name = _module_name(path)
        if name not in sys.modules:
            loader_spec = importlib.util.spec_from_file_location(name, path)
            if loader_spec is None or loader_spec.loader is None:
                raise PluginError(f"--plugin: cannot import {spec!r}: not a Python source file")
            module = importlib.util.module_from_spec(loader_spec)
            sys.modules[name] = module
            try:
                loader_spec.loader.exec_module(module)
            except BaseException as e:
                sys.modules.pop(name, None)
                if isinstance(e, KeyboardInterrupt):
                    raise
                raise PluginError(f"--plugin: cannot import {spec!r}: {_reason(e)}") from e
        return {"spec": spec, "path": str(path), "module": name, "sha256": _sha256(path)}
    if not all(part.isidentifier() for part in spec.split(".")):
        raise PluginError(f"--plugin: cannot import {spec!r}: neither a .py file nor a module name")
    try:
        importlib.import_module(spec)
    except BaseException as e:
        if isinstance(e, KeyboardInterrupt):
            raise
        raise PluginError(f"--plugin: cannot import {spec!r}: {_reason(e)}") from e
    return {"spec": spec, "path": None, "module": spec, "sha256": None}


def load_entry_points() -> None:
    """Load the installed ``probgrasp.models`` / ``probgrasp.engines`` entry points now.

    The registries load them lazily anyway; calling this first turns a broken installed plugin
    into one :class:`PluginError` line instead of an error deep inside a command.
    """
    from probgrasp.inference.engines import available_engines
    from probgrasp.models.registry import available_models

    for read in (available_models, available_engines):
        try:
            read()
        except ImportError as e:
            raise PluginError(str(e).splitlines()[0]) from e


def load_plugins(specs) -> list[dict]:
    """Load every plugin of ``specs`` in order (duplicates once); returns their records."""
    records: list[dict] = []
    seen: set[str] = set()
    for spec in specs or ():
        record = load_plugin(spec)
        if record["module"] not in seen:
            seen.add(record["module"])
            records.append(record)
    load_entry_points()
    return records


def write_plugins_json(run_dir, records) -> Path:
    """Record the plugins a run used in ``run_dir/plugins.json`` (a JSON list, maybe empty)."""
    run = RunDir(run_dir)
    return run.write_json(run.plugins_file, list(records))


def read_plugins_json(run_dir) -> list[dict]:
    """The records of ``run_dir/plugins.json``; ``[]`` for a run directory without one."""
    run = RunDir(run_dir)
    path = run.plugins_file
    if not path.is_file():
        return []
    try:
        run.inside(path)
    except RunDirError as e:
        raise PluginError(str(e)) from None
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise PluginError(f"{path}: corrupt JSON ({e})") from None
    if not isinstance(data, list) or not all(
        isinstance(r, dict) and isinstance(r.get("spec"), str) and isinstance(r.get("module"), str)
        and (r.get("path") is None or isinstance(r.get("path"), str)) for r in data
    ):
        raise PluginError(f"{path}: expected a list of {{\"spec\", \"path\", \"module\"}} records")
    return data


def load_recorded_plugins(run_dir, *, replacements: bool = False) -> list[dict]:
    """Load the plugins recorded in ``run_dir/plugins.json`` again -- only on the user's explicit
    word (``report --trust-plugins``, a session's ``plan`` / ``observe``): they are code.

    A recorded file is loaded from its resolved ``path`` (under the same module name as when
    the run was made) only when its sha256 is the recorded one; a changed file, or a record
    without a sha256, raises :class:`PluginError` naming it before anything is imported.  A
    module is imported by its name.  A file or module that is gone raises :class:`PluginError`
    naming it -- unless ``replacements`` (the caller loaded ``--plugin`` options first, which
    may define the same models under a new path): then it is skipped.
    """
    loaded = []
    where = RunDir(run_dir).plugins_file
    for r in read_plugins_json(run_dir):
        if r.get("path") is not None:
            path = Path(r["path"])
            if not path.is_file():
                if replacements:
                    continue
                raise PluginError(
                    f"{where}: the run's plugin file {str(path)!r} "
                    f"(--plugin {r['spec']}) no longer exists; restore it or pass --plugin NEW_PATH"
                )
            if not path.is_absolute():
                raise PluginError(f"{where}: plugin file {str(path)!r}: not an absolute path (not "
                                  "written by probgrasp); refused")
            sha = _sha256(path.resolve())
            if not isinstance(r.get("sha256"), str) or sha != r["sha256"]:
                raise PluginError(f"{where}: plugin file {path}: its sha256 is not the recorded one "
                                  "(changed since the run was made, or none recorded); refused, not "
                                  "loaded")
            record = load_plugin(str(path))
            loaded.append({**record, "spec": r["spec"]})
            continue
        if not _module_exists(r["module"]):
            if replacements:
                continue
            raise PluginError(
                f"{where}: the run's plugin module {r['module']!r} cannot be "
                "found (not installed?); install it or pass --plugin NAME"
            )
        loaded.append(load_plugin(r["module"]))
    load_entry_points()
    return loaded


def _module_exists(name: str) -> bool:
    try:
        return importlib.util.find_spec(name) is not None
    except (ImportError, ValueError):
        return False
