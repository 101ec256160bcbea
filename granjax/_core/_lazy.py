"""PEP 562 lazy exports for a package's front door.

A front door lists `{module: names}`; a name's module is imported on first use, so that
importing a package (and each command-line action) loads only the solver libraries it
uses (the solver libraries are the larger part of an import's cost).
Every front door mirrors its table in an `if TYPE_CHECKING:` block of explicit imports,
so type checkers and IDEs see the same names (tests/test_api.py checks the two agree).
"""

from __future__ import annotations

import importlib


def lazy_exports(name: str, anchor: str, exports: dict[str, tuple[str, ...]]):
    """`(__getattr__, __dir__, __all__)` for the module `name` exporting `exports`.

    `exports` maps a module, relative to the package `anchor` (`"._flux"`), to its names;
    call as `lazy_exports(__name__, __package__, _EXPORTS)`.
    """
    module_of = {n: module for module, names in exports.items() for n in names}
    namespace = importlib.import_module(name).__dict__

    def __getattr__(attribute: str):
        module = module_of.get(attribute)
        if module is None:
            raise AttributeError(f"module {name!r} has no attribute {attribute!r}")
        value = importlib.import_module(module, anchor)
        if attribute != module.lstrip("."):  # a name in a module, not a module itself
            value = getattr(value, attribute)
        namespace[attribute] = value  # later lookups skip this function
        return value

    def __dir__():
        # What the front door exports, plus the module's dunders: not the names it
        # imports for itself (TYPE_CHECKING, lazy_exports, ...), which tab completion
        # would otherwise offer as API.
        return sorted(set(module_of) | {k for k in namespace if k.startswith("__")})

    return __getattr__, __dir__, sorted(module_of)
