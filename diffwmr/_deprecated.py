"""Deprecated aliases: a name that moved stays importable from its old module for one
release, and warns (DeprecationWarning) where it went."""

from __future__ import annotations

import importlib
import warnings


def moved(old, names, rest=None):
    """The module-level ``__getattr__`` (PEP 562) of module ``old`` whose ``names`` moved:
    ``{name: "new.module"}`` or ``{name: "new.module:new_name"}``; every other name that
    module ``rest`` has moved there (a whole module moved). Each access warns and returns
    the object from its new home; any other name is an AttributeError."""

    def __getattr__(name):
        where = names.get(name)
        if where is None and rest is not None and not name.startswith("__"):
            where = rest if hasattr(importlib.import_module(rest), name) else None
        if where is None:
            raise AttributeError(f"module {old!r} has no attribute {name!r}")
        module, _, new = where.partition(":")
        new = new or name
        warnings.warn(
            f"{old}.{name} is deprecated: it moved to {module}.{new} (the old name goes in "
            "the next release)",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(importlib.import_module(module), new)

    return __getattr__
