"""Small dense linear algebra: solves and nonsymmetric eigen-decompositions that run on
every backend.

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


def solve_small(A, b):
    """x = A^{-1} b for a small square A: Gaussian elimination with partial pivoting,
    unrolled (N is static; above 12, `jnp.linalg.solve`). A singular A gives non-finite
    entries, as LAPACK's does. Unrolled, XLA fuses it into the caller's loop body (the
    rest test runs once per integration step of every lane), where LAPACK's solve is a
    separate custom call per step."""
    N = b.shape[0]
    if N > 12:
        return jnp.linalg.solve(A, b)
    M = jnp.concatenate([A, b[:, None]], axis=1)
    rows = jnp.arange(N)
    for k in range(N - 1):
        p = k + jnp.argmax(jnp.abs(M[k:, k]))
        rk, rp = M[k], M[p]
        M = M.at[k].set(rp)
        M = jnp.where((rows == p)[:, None] & (p != k), rk[None, :], M)
        factors = M[k + 1:, k] / M[k, k]
        M = M.at[k + 1:].add(-factors[:, None] * M[k][None, :])
    x = [None] * N
    for k in range(N - 1, -1, -1):
        s = M[k, N]
        for j in range(k + 1, N):
            s = s - M[k, j] * x[j]
        x[k] = s / M[k, k]
    return jnp.stack(x)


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


# Re(lambda) above this counts as an unstable direction. Absolute, not relative: at a
# located branch point or fold the critical eigenvalue is the location's error (about
# 1e-10 and below), which must not count, while a saddle's growth rate is far above it.
UNSTABLE_TOL = 1e-9


def classify_eigenvalues(eigenvalues, tol: float = UNSTABLE_TOL):
    r"""(n_unstable, stable) from a state's tangent-space eigenvalues λ (leading axes batched).

    $n_{unstable} = \#\{\mathrm{Re}\,λ > tol\}$; `stable` — every Re λ < 0. The two sides
    differ on purpose: a small negative eigenvalue of a deep cluster is real (it is
    proportional to the nearly empty box's fraction, ~exp(-N²B/2); at -1e-14 it agrees
    with 50-digit arithmetic to 3 digits), while 0 < Re λ <= tol is the noise of a state at a
    bifurcation, which is then neither stable nor counted as unstable. The one rule that
    `stability`, continuation's `Branch.n_unstable` and the diagram use.
    """
    # numpy in, numpy out: a host caller (the diagram's branch points) pays no eager program.
    xp = np if isinstance(eigenvalues, np.ndarray) else jnp
    re = xp.real(xp.asarray(eigenvalues))
    return xp.sum(re > tol, axis=-1), xp.all(re < 0, axis=-1)
