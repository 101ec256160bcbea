"""Nonsymmetric eigen-decompositions that run on every backend.

XLA implements the general (nonsymmetric) eigenproblem on CPU only. The tangent
Jacobians granjax classifies are tiny ((N-1) x (N-1)), so on an accelerator they are sent
to numpy on the host with `jax.pure_callback` (vmap-able, not differentiable — stability
labels need no gradient). On CPU the native XLA routine is used.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def _on_host() -> bool:
    return jax.default_backend() != "cpu"


def eigvals(J, *, host: bool | None = None):
    """Eigenvalues (complex128) of the square matrix `J` (batched over leading axes)."""
    if not (_on_host() if host is None else host):
        return jnp.linalg.eigvals(J)
    out = jax.ShapeDtypeStruct(J.shape[:-1], jnp.complex128)
    return jax.pure_callback(lambda a: np.linalg.eigvals(np.asarray(a)).astype(np.complex128),
                             out, J, vmap_method="broadcast_all")


def eig(J, *, host: bool | None = None):
    """(eigenvalues, eigenvectors) of `J`, complex128, eigenvectors in the columns."""
    if not (_on_host() if host is None else host):
        return jnp.linalg.eig(J)
    out = (jax.ShapeDtypeStruct(J.shape[:-1], jnp.complex128), jax.ShapeDtypeStruct(J.shape, jnp.complex128))

    def host_eig(a):
        w, v = np.linalg.eig(np.asarray(a))
        return w.astype(np.complex128), v.astype(np.complex128)

    return jax.pure_callback(host_eig, out, J, vmap_method="broadcast_all")
