"""`granjax._core`'s roots (scalar, Newton on a system, level crossings) and batch padding
against closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax._core import (bisect, bisect_sign_change, first_crossing, golden_best, golden_minimum, golden_start,
                           golden_steps, implicit_root, newton_polish, newton_system, pad_rows, round_up)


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


def _circle_line(y, a):
    # x^2 + y^2 = a and x = 2 y: the root (2, 1) sqrt(a / 5) in the positive quadrant.
    return jnp.stack([y[0] ** 2 + y[1] ** 2 - a, y[0] - 2.0 * y[1]])


def test_newton_system_and_implicit_root_give_the_root_and_the_implicit_derivative():
    def root(a):
        y = newton_system(_circle_line, jnp.array([1.0, 1.0]), a, max_steps=50, rtol=1e-14, atol=1e-15)
        return implicit_root(_circle_line, y, a)

    for a in (0.5, 3.0):
        exact = np.array([2.0, 1.0]) * np.sqrt(a / 5)
        np.testing.assert_allclose(root(a), exact, rtol=1e-15)
        d_exact = np.array([2.0, 1.0]) / (2 * np.sqrt(5 * a))
        np.testing.assert_allclose(jax.jacfwd(root)(a), d_exact, rtol=1e-12)  # forward mode
        np.testing.assert_allclose(jax.grad(lambda b: root(b)[0])(a), d_exact[0], rtol=1e-12)  # reverse
        # Undifferentiated, the value is the Newton iterate itself (no extra solve).
        y = newton_system(_circle_line, jnp.array([1.0, 1.0]), a, max_steps=50, rtol=1e-14, atol=1e-15)
        np.testing.assert_array_equal(root(a), y)
    # Batched and compiled: each lane reaches its own root.
    a = jnp.array([0.2, 1.0, 7.0])
    np.testing.assert_allclose(jax.jit(jax.vmap(root))(a)[:, 1], np.sqrt(np.asarray(a) / 5), rtol=1e-15)


def test_newton_system_stops_at_a_singular_jacobian_instead_of_returning_nan():
    # At y = 0 the Jacobian of x^2 + y^2 - a is singular in its first row: the step is not
    # finite, so Newton stays at the start, and the residual tells the caller.
    y = newton_system(_circle_line, jnp.zeros(2), 1.0, max_steps=20, rtol=1e-14, atol=1e-15)
    np.testing.assert_array_equal(y, [0.0, 0.0])
    assert float(jnp.max(jnp.abs(_circle_line(y, 1.0)))) == 1.0


def test_first_crossing_interpolates_the_first_rise_and_says_nan_otherwise():
    x = jnp.linspace(0.0, 1.0, 11)
    # y = 2x crosses 0.73 at 0.365 (between samples 3 and 4).
    np.testing.assert_allclose(first_crossing(x, 2 * x, 0.73), 0.365, rtol=1e-14)
    # The first of two rises counts; a falling crossing through -y, -level.
    bump = jnp.sin(2 * jnp.pi * x)  # rises through 0.5 near x = 1/12 and again never
    assert 0.0 < float(first_crossing(x, bump, 0.5)) < 0.1
    np.testing.assert_allclose(first_crossing(x, -(1 - x), -0.25), 0.75, rtol=1e-14)
    # Starting at or above the level is no crossing; nor is never reaching it, nor one sample.
    assert np.isnan(float(first_crossing(x, x + 1.0, 0.5)))
    assert np.isnan(float(first_crossing(x, x, 2.0)))
    assert np.isnan(float(first_crossing(x[:1], x[:1], 0.0)))
    # jit and vmap over levels, NumPy inputs.
    levels = jnp.array([0.1, 0.55, 3.0])
    out = jax.jit(jax.vmap(lambda c: first_crossing(np.asarray(x), np.asarray(x), c)))(levels)
    np.testing.assert_allclose(out[:2], [0.1, 0.55], rtol=1e-14)
    assert np.isnan(float(out[2]))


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


def test_fresh_golden_steps_keep_the_bracket_exactly_golden():
    # With fresh evaluations the interior points are recomputed from the bracket, so each
    # step leaves exactly [a, d] or [c, b] and the width after k steps is GOLDEN^k of the
    # start to rounding. Both schemes keep the minimum of |s - 0.3| on [0, 1] (a kink:
    # comparisons stay exact down to the last steps, unlike a flat quadratic minimum).
    point = lambda s, _: (jnp.abs(s - 0.3), ())  # noqa: E731
    for fresh in (True, False):
        state = golden_start(point, jnp.asarray(0.0), jnp.asarray(1.0), lambda s: ())
        a, b, *_ = golden_steps(point, state, 40, fresh=fresh)
        assert float(a) <= 0.3 <= float(b)
        np.testing.assert_allclose(float(b - a), (0.5 * (np.sqrt(5) - 1)) ** 40, rtol=1e-6)
    x = golden_minimum(lambda s: jnp.abs(s - 0.3), jnp.asarray(0.0), jnp.asarray(1.0), 40)
    assert abs(float(x) - 0.3) < 0.6 * (0.5 * (np.sqrt(5) - 1)) ** 40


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
