"""`granjax._core`'s scalar roots and batch padding against closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax._core import (bisect, bisect_sign_change, golden_best, golden_minimum, golden_start, golden_steps,
                           newton_polish, pad_rows, round_up)


def test_bisection_reaches_the_closed_form_root_under_vmap_and_jit():
    # Roots of x^2 - a on [0, 2]: sqrt(a). Either sign order, and batched brackets.
    a = jnp.array([0.5, 1.0, 2.0, 3.9])
    roots = jax.jit(jax.vmap(lambda c: bisect_sign_change(lambda x: x**2 - c, 0.0, 2.0, 60)))(a)
    np.testing.assert_allclose(roots, np.sqrt(np.asarray(a)), rtol=0, atol=4e-16)
    flipped = bisect_sign_change(lambda x: 2.0 - x**2, jnp.asarray(0.0), jnp.asarray(2.0), 60)
    assert abs(float(flipped) - np.sqrt(2.0)) < 4e-16
    # A predicate that must count NaN as "past the root" (as the flux's B_bif does).
    f = lambda x: jnp.where(x > 1.5, jnp.nan, 1.0 - x)  # noqa: E731
    assert abs(float(bisect(lambda m: f(m) > 0, 0.0, 2.0, 60)) - 1.0) < 1e-15


def test_newton_polish_has_the_implicit_function_derivative():
    # x*(a) = sqrt(a) from a bisection (no gradient), polished: dx*/da = 1 / (2 sqrt a).
    def root(a):
        h = lambda x: x**2 - a  # noqa: E731
        return newton_polish(h, bisect_sign_change(h, 0.0, 2.0, 60))

    for a in (0.3, 1.7):
        assert abs(float(root(a)) - np.sqrt(a)) < 1e-15
        assert abs(float(jax.grad(root)(a)) - 0.5 / np.sqrt(a)) < 1e-12
        assert abs(float(jax.jacfwd(root)(a)) - 0.5 / np.sqrt(a)) < 1e-12


def test_golden_section_finds_the_minimum_and_carries_its_solution():
    # min of (x - 0.3)^2 + 1 on [0, 1] at 0.3 (quadratic: position to ~sqrt(eps)).
    x = golden_minimum(lambda s: (s - 0.3) ** 2 + 1.0, jnp.asarray(0.0), jnp.asarray(1.0), 60)
    assert abs(float(x) - 0.3) < 1e-7
    # The resumable form keeps an aux per interior point: here cos on [2, 4], min at pi,
    # with the aux the point's sine (zero at the minimum), in two resumed halves.
    point = lambda s, _: (jnp.cos(s), jnp.sin(s))  # noqa: E731
    state = golden_start(point, jnp.asarray(2.0), jnp.asarray(4.0), lambda s: jnp.zeros_like(s))
    state = golden_steps(point, golden_steps(point, state, 30), 30)
    s, value, aux = golden_best(state)
    assert abs(float(s) - np.pi) < 1e-7 and abs(float(value) + 1.0) < 1e-14 and abs(float(aux)) < 1e-7
    # Not differentiable by design, and its gradient is a clean zero, not NaN.
    g = jax.grad(lambda c: golden_minimum(lambda s: (s - c) ** 2, jnp.asarray(0.0), jnp.asarray(1.0), 40))(0.3)
    assert float(g) == 0.0


def test_pad_rows_repeats_the_last_row_and_keeps_the_array_type():
    x = np.arange(6.0).reshape(3, 2)
    padded = pad_rows(x, round_up(3, 4))
    assert isinstance(padded, np.ndarray) and padded.shape == (4, 2)
    np.testing.assert_array_equal(padded[3], x[2])
    assert pad_rows(x, 3) is x
    assert isinstance(pad_rows(jnp.asarray(x), 5), jax.Array)
    assert [round_up(k, 4) for k in (1, 4, 5, 8)] == [4, 4, 8, 8]
    with pytest.raises(ValueError, match="3 rows do not fit in 2"):
        pad_rows(x, 2)
