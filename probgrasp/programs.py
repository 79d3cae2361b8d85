"""Traced programs kept on disk, so that a warm command skips tracing and lowering them.

JAX's persistent compilation cache (:mod:`probgrasp.jaxconfig`) saves XLA's compile, but its key
is the lowered program: every process still traces and lowers each jitted function before it
can look the executable up (for the paper's demo: 1.5 s of the episode's 1.9 s, against 0.03 s
running it).  :func:`stored` keeps such a function's program, exported with :mod:`jax.export`,
under ``<compilation cache>/programs/``, keyed by what fully determines it:

- the caller's ``identity`` (the function and the configuration it closes over, as text);
- the source of this package (every ``.py`` file it is made of), the versions of the libraries
  that trace it, the JAX settings and XLA flags, the backend and its devices;
- the structure, shapes and dtypes of the arguments.

A later process loads the program (milliseconds) and calls it; its executable comes from the
persistent cache.  The exported program is the one ``jax.jit`` would compile, so the numbers
are the same bit for bit (``tests/test_programs.py`` checks them, the whole episode too).

The store is used only where it is safe and asked for:

- after :func:`activate` (the command line calls it; a library user or test does not get it
  unasked), with the persistent cache on, and not with ``PROBGRASP_PROGRAMS=off``;
- while nothing from outside the package is registered (a plugin's or an entry point's model or
  engine: its code is not in the key; :func:`suspend` is called by the registries);
- for an ``identity`` the caller can state (else ``None``: plain ``jax.jit``).

Anything that goes wrong with a stored program (unreadable, another version, an export that JAX
refuses) falls back to the plain jitted call: the store can make a command faster, never wrong.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import sys
import threading
from pathlib import Path

__all__ = ["STORE_ENV", "activate", "suspend", "stored", "store_dir", "code_fingerprint"]

STORE_ENV = "PROBGRASP_PROGRAMS"
_OFF = {"off", "none", "0", "false", "no"}
_FORMAT = "probgrasp-program-1"
# the libraries whose code runs while a program is traced
_TRACERS = ("jax", "jaxlib", "numpyro", "blackjax", "numpy")
# JAX settings that change what a traced program computes
_SETTINGS = ("jax_enable_x64", "jax_default_prng_impl", "jax_threefry_partitionable",
             "jax_default_matmul_precision", "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion",
             "jax_enable_checks", "jax_debug_nans", "jax_disable_jit", "jax_random_seed_offset",
             "jax_threefry_gpu_kernel_lowering", "jax_use_shardy_partitioner")

_state = {"active": False, "suspended": None}
_lock = threading.Lock()
_memo: dict[str, object] = {}  # key -> the loaded program's call (this process)
_UNEXPORTABLE = object()  # in _memo: JAX could not export it; plain jit from then on
_fingerprint: list[str | None] = []


def activate(flag: bool = True) -> None:
    """Use the store from now on in this process (the command line's entry point calls it).
    The package's source is read now, before the command runs (:func:`code_fingerprint`)."""
    _state["active"] = bool(flag)
    if flag:
        code_fingerprint()


def suspend(reason: str) -> None:
    """Stop using the store in this process: ``reason`` (e.g. a plugin registered a model)."""
    _state["suspended"] = reason


def store_dir() -> Path | None:
    """``<persistent compilation cache>/programs``, or None where the store is not in use."""
    if not _state["active"] or _state["suspended"] is not None:
        return None
    if os.environ.get(STORE_ENV, "").strip().lower() in _OFF or code_fingerprint() is None:
        return None
    cache = _compilation_cache()
    return Path(cache) / "programs" if cache else None


def _compilation_cache() -> str | None:
    """The persistent compilation cache's directory (:func:`probgrasp.jaxconfig.configure`)."""
    jax = sys.modules.get("jax")
    return jax.config.jax_compilation_cache_dir if jax is not None else None


def code_fingerprint() -> str | None:
    """sha256 of this package's version and source: every ``.py`` file of its (sub)package
    directories (separate folders in an editable install, one in a wheel), read once per
    process; None (no store) where they cannot all be read or none are found."""
    if not _fingerprint:
        _fingerprint.append(_read_fingerprint())
    return _fingerprint[0]


def _read_fingerprint() -> str | None:
    import importlib.metadata
    import importlib.util

    import probgrasp

    try:
        roots = {Path(p).resolve() for p in probgrasp.__path__}
        for sub in ("models", "inference", "sim", "reports", "cli"):
            spec = importlib.util.find_spec(f"probgrasp.{sub}")  # not executed
            roots.update(Path(p).resolve() for p in (spec.submodule_search_locations or ()) if spec)
        # an editor's lock or backup files (".#x.py", broken links) are not the package's source
        files = sorted({f for root in roots for f in root.rglob("*.py")
                        if not f.name.startswith(".") and f.is_file()})
        if not files:
            return None
        h = hashlib.sha256(importlib.metadata.version("probgrasp").encode())
        for f in files:
            h.update(f"{f.parent.name}/{f.name}".encode())
            h.update(f.read_bytes())
    except (OSError, ImportError, ValueError):
        return None
    return h.hexdigest()


def _environment() -> list:
    import jax

    versions = []
    for name in _TRACERS:
        mod = sys.modules.get(name)
        versions.append((name, getattr(mod, "__version__", None) if mod else None))
    devices = jax.devices()
    return [code_fingerprint(), versions,
            [(s, repr(getattr(jax.config, s, None))) for s in _SETTINGS],
            os.environ.get("XLA_FLAGS", ""), jax.default_backend(),
            [(d.platform, d.device_kind, d.id) for d in devices]]


def _signature(leaves) -> list:
    import jax

    out = []
    for x in leaves:
        if not hasattr(x, "shape") or not hasattr(x, "dtype"):
            x = jax.numpy.asarray(x)
        out.append((tuple(x.shape), str(x.dtype), bool(getattr(x, "weak_type", False))))
    return out


def _encode_tree(td) -> object:
    """A JSON form of a PyTreeDef made of dicts (str keys), tuples, lists, None and NamedTuples
    of this package; ``ValueError`` for anything else."""
    if td.num_nodes == 1 and td.num_leaves == 1:
        return "*"
    typ, aux = td.node_data()
    kids = [_encode_tree(c) for c in td.children()]
    if typ is type(None):
        return None
    if typ is dict:
        if not all(isinstance(k, str) for k in aux):
            raise ValueError("a dict key that is not a string")
        return {"dict": list(aux), "c": kids}
    if typ is tuple:
        return {"tuple": kids}
    if typ is list:
        return {"list": kids}
    if issubclass(typ, tuple) and hasattr(typ, "_fields") and typ.__module__.startswith("probgrasp."):
        return {"nt": [typ.__module__, typ.__qualname__], "c": kids}
    raise ValueError(f"a node of type {typ.__name__}")


def _decode(node):
    if node == "*":
        return 0
    if node is None:
        return None
    if "dict" in node:
        return dict(zip(node["dict"], map(_decode, node["c"]), strict=True))
    if "tuple" in node:
        return tuple(map(_decode, node["tuple"]))
    if "list" in node:
        return list(map(_decode, node["list"]))
    module, qualname = node["nt"]
    if not module.startswith("probgrasp."):
        raise ValueError(f"a node from {module}")
    cls = importlib.import_module(module)
    for part in qualname.split("."):
        cls = getattr(cls, part)
    return cls(*map(_decode, node["c"]))


def _decode_tree(encoded):
    import jax

    return jax.tree.structure(_decode(encoded))


def stored(jitted, identity: tuple | None):
    """``jitted`` (a ``jax.jit`` function of arrays only), its program kept in the store under
    ``identity`` (a tuple of text and numbers naming the function and all it closes over;
    None: never stored).  Returns a function called like ``jitted``."""
    if identity is None:
        return jitted
    try:  # once: the identity holds a scenario's whole repr
        named = json.dumps([_FORMAT, list(identity)], default=repr)
    except (TypeError, ValueError):
        return jitted

    def call(*args):
        directory = store_dir()
        if directory is None:
            return jitted(*args)
        import jax

        leaves, in_tree = jax.tree.flatten(args)
        try:
            text = named + json.dumps([_environment(), str(in_tree), _signature(leaves)])
        except (TypeError, ValueError):
            return jitted(*args)
        key = hashlib.sha256(text.encode()).hexdigest()
        program = _memo.get(key)
        if program is _UNEXPORTABLE:
            return jitted(*args)
        if program is None:
            loaded = _load(directory, key)
            if loaded is not None:
                try:  # its first call: a program that loads but does not run is traced again
                    out = loaded[0](*leaves)
                    jax.block_until_ready(out)
                except Exception:  # noqa: BLE001 - whatever the loaded program raises
                    (directory / f"{key}.program").unlink(missing_ok=True)
                else:
                    with _lock:
                        _memo[key] = loaded
                    return jax.tree.unflatten(loaded[1], out)
            program = _export(directory, key, jitted, args)
            with _lock:
                _memo[key] = _UNEXPORTABLE if program is None else program
            if program is None:
                return jitted(*args)
        flat_call, out_tree = program
        return jax.tree.unflatten(out_tree, flat_call(*leaves))

    call.__wrapped__ = jitted
    return call


def _load(directory: Path, key: str):
    import jax
    from jax import export

    path = directory / f"{key}.program"
    try:
        blob = path.read_bytes()
    except OSError:
        return None
    try:
        head, _, body = blob.partition(b"\n")
        meta = json.loads(head)
        if meta.get("format") != _FORMAT:
            return None
        exported = export.deserialize(bytearray(body))
        return jax.jit(exported.call), _decode_tree(meta["out_tree"])
    except Exception:  # noqa: BLE001 - a broken or foreign file: trace again and replace it
        return None


def _export(directory: Path, key: str, jitted, args):
    """Trace and export ``jitted`` for ``args`` (flat arguments in, flat results out), write it
    atomically, and return its call; None where JAX cannot export it."""
    import jax
    from jax import export

    leaves, in_tree = jax.tree.flatten(args)
    box = {}

    def flat(*flat_args):
        out = jitted(*jax.tree.unflatten(in_tree, flat_args))
        out_leaves, box["out_tree"] = jax.tree.flatten(out)
        return out_leaves

    try:
        exported = export.export(jax.jit(flat))(*leaves)
        encoded = _encode_tree(box["out_tree"])
        body = exported.serialize()
    except Exception:  # noqa: BLE001 - not exportable (a custom call, a tree node): plain jit
        return None
    head = json.dumps({"format": _FORMAT, "out_tree": encoded}).encode()
    try:
        directory.mkdir(parents=True, exist_ok=True)
        tmp = directory / f".{key}.{os.getpid()}.{threading.get_ident()}.tmp"
        tmp.write_bytes(head + b"\n" + bytes(body))
        os.replace(tmp, directory / f"{key}.program")
    except OSError:
        pass  # a read-only cache: this process still uses the program it traced
    return jax.jit(exported.call), box["out_tree"]
