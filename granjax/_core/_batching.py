"""Padding a batch to a fixed number of rows, so that batches of different sizes share
one compiled program (the extra rows repeat the last one and are dropped by the caller)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def round_up(count: int, multiple: int) -> int:
    """The smallest multiple of `multiple` that is >= `count`."""
    return -(-int(count) // int(multiple)) * int(multiple)


def pad_rows(x, rows: int):
    """`x` with its last row (leading axis) repeated up to `rows` rows.

    numpy in, numpy out (no device dispatch per call); a JAX array stays on its device.
    Repeating a real row, not zeros, keeps the padded lanes' work physical: zeros would
    be an empty box, where Newton's start is singular.
    """
    xp = np if isinstance(x, np.ndarray) else jnp
    extra = int(rows) - x.shape[0]
    if extra < 0:
        raise ValueError(f"pad_rows: {x.shape[0]} rows do not fit in {rows}.")
    return x if extra == 0 else xp.concatenate([x, xp.repeat(x[-1:], extra, axis=0)])
