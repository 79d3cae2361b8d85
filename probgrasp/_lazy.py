"""Lazy package attributes (PEP 562) for the layers' ``__init__`` modules: a name in
``__all__`` is imported from its submodule on first access, so importing a layer stays cheap."""

from __future__ import annotations

import importlib

__all__ = ["lazy_exports"]


def lazy_exports(package: str, where: dict[str, str], globals_: dict):
    """``(__getattr__, __dir__)`` for ``package`` exporting ``name -> submodule`` lazily."""

    def __getattr__(name):
        if name in where:
            return getattr(importlib.import_module(f"{package}.{where[name]}"), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__():
        return sorted(set(globals_) | set(where))

    return __getattr__, __dir__
