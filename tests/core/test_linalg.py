"""`granjax._core`'s small dense solve against LAPACK (numpy)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax._core import solve_small


@pytest.mark.parametrize("N", [2, 3, 8])
def test_small_solve_matches_numpy(N):
    rng = np.random.default_rng(N)
    A = rng.normal(size=(N, N))
    A[0, 0] = 0.0  # needs a row swap
    b = rng.normal(size=N)
    solve = jax.jit(solve_small)
    np.testing.assert_allclose(np.asarray(solve(jnp.asarray(A), jnp.asarray(b))), np.linalg.solve(A, b),
                               rtol=1e-10, atol=1e-12)
    singular = np.ones((N, N))
    assert not np.all(np.isfinite(np.asarray(solve(jnp.asarray(singular), jnp.asarray(b)))))
