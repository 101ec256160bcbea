"""granjax.dynamics: equilibria and stability, integration to the attractor, persistent-lane sweeps, ramps.

A public namespace: every name here is part of granjax's API. Imported lazily."""

from typing import TYPE_CHECKING

from ._core import lazy_exports
from ._dynamics import EXPORTS as _LAYER


_EXPORTS = {"._dynamics": tuple(name for names in _LAYER.values() for name in names)}

if TYPE_CHECKING:
    from ._dynamics import *  # noqa: F403 - the layer's front door lists every name explicitly
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, _EXPORTS)
