"""`power_fold_sensitivity` (the command line's fold Jacobian) against independent routes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax._cli import _program_cache as _exported
from granjax.bifurcation import power_fold_sensitivity


def _power_model(topology, alpha, beta):
    return gj.GranularModel(topology, gj.PowerFlux(alpha=alpha, beta=beta))


@pytest.mark.slow  # 18-20 s each (the fold's Jacobian compiles everything); the default suite
# keeps test_exported_call_inside_a_trace_runs_inline (B_bif and its jacfwd, closed form)
@pytest.mark.parametrize("topology, alpha, beta", [
    (gj.Topology.cyclic(3), 2.0, 2.0),
    (gj.Topology.cyclic(4), 1.7, 2.6),
])
def test_fold_jacobian_matches_central_differences_and_closed_forms(topology, alpha, beta):
    # The Jacobian comes from implicit differentiation of the Moore-Spence system; check
    # it against central differences of converged folds (values only, no derivatives)
    # and B_bif's against the power law's closed form alpha N^(beta-2) / beta.
    model = _power_model(topology, alpha, beta)
    fold = gj.single_peak_fold(model)
    values, jac, f, ok = power_fold_sensitivity(model, fold)
    assert bool(f.converged) and bool(ok)

    @jax.jit
    def refined(p):
        m = _power_model(topology, p[0], p[1])
        g = gj.locate_fold(m, fold.B, fold.n, fold.v)
        B_bif = gj.bifurcation_B(m)[0]
        return jnp.stack([g.B, B_bif, g.B / B_bif]), g.residual

    p = jnp.array([alpha, beta])
    v0, res0 = refined(p)
    assert float(res0) < 1e-12
    np.testing.assert_allclose(values, v0, rtol=1e-13)
    N = topology.n_boxes
    B_bif = alpha * N ** (beta - 2) / beta
    np.testing.assert_allclose(values[1], B_bif, rtol=1e-13)
    np.testing.assert_allclose(jac[1], [B_bif / alpha, B_bif * (np.log(N) - 1 / beta)], rtol=1e-12)
    h = 1e-5  # steps where the central difference's error is ~1e-9
    for j in range(2):
        e = jnp.zeros(2).at[j].set(h)
        (up, r_up), (down, r_down) = refined(p + e), refined(p - e)
        assert max(float(r_up), float(r_down)) < 1e-12
        np.testing.assert_allclose(jac[:, j], (up - down) / (2 * h), rtol=1e-7, atol=1e-9)
    # Reverse mode through the same fold agrees with the forward-mode Jacobian.
    grad_B_sn = jax.grad(lambda q: refined(q)[0][0])(p)
    np.testing.assert_allclose(grad_B_sn, jac[0], rtol=1e-10)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_closed_forms_at_eggers():
    # B_sn and B_bif are proportional to alpha; B_bif = alpha N^(beta-2) / beta, so at
    # alpha = beta = 2, N = 3: dB_bif/dalpha = 1/2, dB_bif/dbeta = ln 3 - 1/2.
    model = _power_model(gj.Topology.cyclic(3), 2.0, 2.0)
    values, jac, _, _ = power_fold_sensitivity(model, gj.single_peak_fold(model))
    np.testing.assert_allclose(jac[0, 0], values[0] / 2, rtol=1e-12)
    np.testing.assert_allclose(jac[1], [0.5, np.log(3) - 0.5], rtol=1e-12)
    assert abs(float(jac[2, 0])) < 1e-12


def test_exported_call_inside_a_trace_runs_inline(tmp_path, monkeypatch):
    # An exported program has only a reverse-mode rule; one exported_jit function called
    # from inside another's trace (here under jacfwd) must be traced inline instead.
    from granjax._bifurcation._sensitivity import _bifurcation_B

    model = _power_model(gj.Topology.cyclic(3), 2.0, 2.5)
    g = lambda b: _bifurcation_B(_power_model(gj.Topology.cyclic(3), 2.0, b))[0]
    reference = jax.jacfwd(g)(jnp.asarray(2.5))
    monkeypatch.setattr(_exported, "_MEMORY", {})
    _exported.enable(str(tmp_path))
    try:
        exported = _bifurcation_B(model)[0]
        inline = jax.jacfwd(g)(jnp.asarray(2.5))
    finally:
        _exported.disable()
    # B_bif = alpha N^(beta-2) / beta and its beta-derivative B_bif (ln N - 1/beta).
    B = 2.0 * 3**0.5 / 2.5
    np.testing.assert_allclose(exported, B, rtol=1e-13)
    np.testing.assert_allclose(inline, reference, rtol=1e-13)
    np.testing.assert_allclose(inline, B * (np.log(3) - 1 / 2.5), rtol=1e-12)
    assert list((tmp_path / "exported").glob("*.bin"))


@pytest.mark.slow  # 8 s of compilation: keeps the default suite under 5 minutes
def test_single_peak_fold_for_another_law_compiles_nothing_new(count_compiles):
    # Its default continuation settings are derived from B_bif; as Python floats they were
    # static to the compiled program, so every flux law compiled it again (~7 s a call).
    # B_sn is proportional to alpha for F = A n^alpha exp(-N^2 B n^beta) (n^alpha
    # factors out of the fold conditions up to the scale of B): 2.2/2.0 = 1.1.
    first = gj.single_peak_fold(_power_model(gj.Topology.cyclic(3), 2.0, 2.0))
    out = []
    assert count_compiles(lambda: out.append(gj.single_peak_fold(_power_model(gj.Topology.cyclic(3), 2.2, 2.0)))) == 0
    np.testing.assert_allclose(float(out[0].B) / float(first.B), 1.1, rtol=1e-10)
