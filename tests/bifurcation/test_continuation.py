"""Pseudo-arclength continuation: exact N = 2 branch, residuals, stability, jit/vmap, errors."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj


SETTINGS = gj.ContinuationSettings(max_points=200, B_min=0.05, B_max=2.0)


def eggers_jacobian(topology, n, B):
    """Independent Jacobian -L diag(F'(n)) with F' of Eggers' flux written out by hand."""
    N = topology.n_boxes
    dF = 2 * n * np.exp(-(N**2) * B * n**2) * (1 - N**2 * B * n**2)
    return -topology.laplacian @ np.diag(dF)


def direct_unstable_count(topology, n, B, tol=1e-9):
    """Eigenvalues of the Jacobian on sum(dn) = 0, with numpy: drop the structural zero."""
    N = topology.n_boxes
    Q = np.linalg.qr((np.eye(N) - 1.0 / N)[:, : N - 1])[0]
    eig = np.linalg.eigvals(Q.T @ eggers_jacobian(topology, n, B) @ Q).real
    return int(np.sum(eig > tol))


@pytest.fixture(scope="module")
def pair_branch():
    model = gj.GranularModel(gj.Topology.pair())
    run = jax.jit(lambda n0: gj.continuation(model, 2.0, n0, SETTINGS, direction=-1.0))
    return model, run, run(jnp.array([0.95, 0.05]))


def test_pair_branch_is_exact_and_passes_the_pitchfork(pair_branch):
    # N = 2 with w = n1 - n2: F(n1) = F(n2) <=> 4 artanh(w) = 8 B w (log form of seed eq. 3),
    # so the asymmetric branch is exactly B = artanh(w) / w.
    _, _, br = pair_branch
    k = int(br.n_valid)
    assert bool(br.converged) and k > 20
    B, n = np.asarray(br.B[:k]), np.asarray(br.n[:k])
    w = n[:, 0] - n[:, 1]
    off = np.abs(w) > 1e-3
    np.testing.assert_allclose(B[off], np.arctanh(w[off]) / w[off], rtol=1e-12)
    # The run goes down to the pitchfork at B = 1 and back up on the mirrored half.
    assert w.min() < -0.5 and w.max() > 0.5
    assert abs(B.min() - 1.0) < 0.05


def test_pair_branch_leading_order_expansion(pair_branch):
    # artanh(w)/w = 1 + w^2/3 + w^4/5 + ...  =>  w^2 = 3 (B - 1) - (27/5) (B - 1)^2 + O((B-1)^3).
    _, _, br = pair_branch
    k = int(br.n_valid)
    B, n = np.asarray(br.B[:k]), np.asarray(br.n[:k])
    w2 = (n[:, 0] - n[:, 1]) ** 2
    near = (B - 1 < 0.05) & (B - 1 > 1e-4)
    assert near.sum() >= 2
    eps = B[near] - 1
    assert np.all(np.abs(w2[near] - 3 * eps) <= 6.0 * eps**2)
    assert np.all(np.abs(w2[near] - (3 * eps - 27 / 5 * eps**2)) <= 40.0 * eps**3)


def test_residuals_and_stability_against_direct_eigenvalues(pair_branch):
    model, _, br = pair_branch
    k = int(br.n_valid)
    assert float(jnp.max(br.residual[:k])) < 1e-12
    for B, n, u in zip(np.asarray(br.B[:k]), np.asarray(br.n[:k]), np.asarray(br.n_unstable[:k])):
        assert u == direct_unstable_count(model.topology, n, B)
    # The asymmetric branch of the supercritical pitchfork is stable (seed Fig. 1).
    assert np.all(np.asarray(br.n_unstable[:k])[np.abs(np.asarray(br.B[:k]) - 1) > 1e-3] == 0)


def test_fixed_buffers_valid_mask_and_jit(pair_branch):
    model, run, br = pair_branch
    S = SETTINGS.max_points
    assert br.B.shape == (S,) and br.n.shape == (S, 2) and br.tangent.shape == (S, 3)
    k = int(br.n_valid)
    assert np.all(np.asarray(br.valid[:k])) and not np.any(np.asarray(br.valid[k:]))
    assert np.all(np.isnan(np.asarray(br.B[k:])))
    # Unit tangents; the last point is the first one past the range.
    np.testing.assert_allclose(np.linalg.norm(np.asarray(br.tangent[:k]), axis=1), 1.0, rtol=1e-12)
    assert br.B[k - 1] > SETTINGS.B_max and np.all(np.asarray(br.B[: k - 1]) <= SETTINGS.B_max)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_vmap_equals_loop(pair_branch):
    model, run, _ = pair_branch
    starts = jnp.array([[0.95, 0.05], [0.05, 0.95]])
    batched = jax.jit(jax.vmap(lambda n0: gj.continuation(model, 2.0, n0, SETTINGS, direction=-1.0)))(starts)
    for i in range(2):
        single = run(starts[i])
        assert int(batched.n_valid[i]) == int(single.n_valid)
        k = int(single.n_valid)
        np.testing.assert_allclose(np.asarray(batched.n[i, :k]), np.asarray(single.n[:k]), atol=1e-13)
        np.testing.assert_allclose(np.asarray(batched.B[i, :k]), np.asarray(single.B[:k]), atol=1e-13)


def test_bad_input_names_the_value():
    model = gj.GranularModel(gj.Topology.pair())
    with pytest.raises(ValueError, match=r"needs B > 0, got B=-1.0"):
        gj.continuation(model, -1.0, jnp.array([0.5, 0.5]), SETTINGS)
    with pytest.raises(ValueError, match=r"must have shape \(2,\), got \(3,\)"):
        gj.continuation(model, 1.0, jnp.ones(3) / 3, SETTINGS)
    with pytest.raises(ValueError, match=r"0 < B_min < B_max, got B_min=2.0, B_max=1.0"):
        gj.ContinuationSettings(B_min=2.0, B_max=1.0)
    with pytest.raises(ValueError, match=r"ds_max=...\)` must be > 0, got ds_max=0.0"):
        gj.ContinuationSettings(ds_max=0.0)
    with pytest.raises(TypeError, match="float64"):
        gj.continuation(model, 1.0, jnp.array([0.5, 0.5], dtype=jnp.float32), SETTINGS)


def test_repeated_eager_continuation_compiles_nothing_new(count_compiles):
    # Eager, continuation's loops were traced and compiled again on every call (1.6 s).
    # A second call from another start must reuse the program; every point it records is
    # an equilibrium of the model.
    model = gj.GranularModel(gj.Topology.cyclic(3))
    gj.continuation(model, 0.8, jnp.array([0.35, 0.33, 1 - 0.68])).B.block_until_ready()
    out = []
    assert count_compiles(lambda: out.append(
        gj.continuation(model, 0.9, jnp.array([0.36, 0.32, 0.32])))) == 0
    branch = out[0]
    ok = np.asarray(branch.valid)
    n, B = np.asarray(branch.n)[ok], np.asarray(branch.B)[ok]
    assert len(B) > 10
    residual = jax.vmap(model.vector_field)(jnp.asarray(n), jnp.asarray(B))
    assert float(jnp.max(jnp.abs(residual))) < 1e-10
