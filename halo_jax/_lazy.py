"""Lazy package exports: `__getattr__, __all__ = lazy_exports(__name__, {name: module})`.

A package that re-exports names this way imports a submodule only when one of its names is
first used, so importing one submodule (e.g. the bundle loader) does not import the others.
"""

from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, str]):
    """-> (module `__getattr__`, `__all__`) for `exports` {name: module that defines it}."""

    def __getattr__(name: str):
        if name in exports:
            return getattr(importlib.import_module(exports[name]), name)
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    return __getattr__, sorted(exports)
