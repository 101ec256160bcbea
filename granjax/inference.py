"""granjax.inference: bead-count CSVs, the likelihood of end counts, calibration.

A public namespace: every name here is part of granjax's API. Imported lazily."""

from typing import TYPE_CHECKING

from ._core import lazy_exports
from ._inference import EXPORTS as _LAYER


_EXPORTS = {"._inference": tuple(name for names in _LAYER.values() for name in names)}

if TYPE_CHECKING:
    from ._inference import *  # noqa: F403 - the layer's front door lists every name explicitly
else:  # a module __getattr__ seen by a type checker would accept any name
    __getattr__, __dir__, __all__ = lazy_exports(__name__, __package__, _EXPORTS)
