"""Lazy package attributes (PEP 562) for the layers' ``__init__`` modules: a name in
``__all__`` is imported from its submodule on first access, so importing a layer stays cheap."""

from __future__ import annotations

import importlib
import sys
import types

__all__ = ["lazy_exports", "keep_exports_over_submodules"]


def lazy_exports(package: str, where: dict[str, str], globals_: dict):
    """``(__getattr__, __dir__)`` for ``package`` exporting ``name -> submodule`` lazily."""

    def __getattr__(name):
        if name in where:
            return getattr(importlib.import_module(f"{package}.{where[name]}"), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted(set(globals_) | set(where))

    return __getattr__, __dir__


class _Package(types.ModuleType):
    """A package whose lazily exported ``name`` lives in a submodule of the same name: importing
    that submodule binds the package attribute to the object, not to the module (as an eager
    ``from .name import name`` in ``__init__`` would)."""

    def __setattr__(self, name, value):
        if (isinstance(value, types.ModuleType) and value.__name__ == f"{self.__name__}.{name}"
                and self.__dict__.get("_LAZY_SAME_NAME", {}).get(name) == name):
            value = getattr(value, name)
        super().__setattr__(name, value)


def keep_exports_over_submodules(package: str, where: dict[str, str]) -> None:
    """Make ``package`` (exporting ``name -> submodule`` lazily) keep each name that is also its
    submodule's name (``probgrasp.sim.contact``, the function) bound to the object."""
    module = sys.modules[package]
    module._LAZY_SAME_NAME = {n: m for n, m in where.items() if n == m}
    module.__class__ = _Package
