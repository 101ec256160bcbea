"""The posterior's sampler and its checks on targets with known answers: a correlated
Gaussian (exact mean and covariance), chains that disagree by construction, and a step
size far too large (divergences)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax.inference import (MAX_R_HAT, Prior, check_diagnostics, effective_sample_size, run_nuts,
                               split_r_hat)

MEAN = np.array([1.0, -2.0, 0.5])
COV = np.array([[1.0, 0.6, 0.0], [0.6, 2.0, -0.3], [0.0, -0.3, 0.5]])


def _gaussian(z):
    d = z - jnp.asarray(MEAN)
    return -0.5 * d @ jnp.linalg.solve(jnp.asarray(COV), d)


@pytest.fixture(scope="module")
def gaussian_draws():
    z, info = run_nuts(_gaussian, 3, chains=4, draws=600, warmup=300, seed=1)
    return z, info


@pytest.mark.slow  # 12 s of compiling and sampling: keeps the default suite under 5 minutes
def test_nuts_recovers_a_known_gaussian(gaussian_draws):
    z, info = gaussian_draws
    assert z.shape == (4, 600, 3)
    flat = z.reshape(-1, 3)
    ess = effective_sample_size(z)
    # Monte Carlo error of a mean: sd / sqrt(ESS); allow 4 of them.
    se = np.sqrt(np.diag(COV) / ess)
    assert np.all(np.abs(flat.mean(axis=0) - MEAN) < 4 * se), (flat.mean(axis=0), se)
    np.testing.assert_allclose(np.cov(flat, rowvar=False), COV, atol=0.25)
    assert info["divergences"] == 0
    r_hat = split_r_hat(z)
    assert np.all(r_hat < MAX_R_HAT), r_hat
    assert check_diagnostics(r_hat, ess, info["divergences"], 4, ("a", "b", "c")) == ()


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_step_size_warmup_reaches_its_acceptance_and_recovers_a_whitened_gaussian():
    # The warm-up `sample_posterior` uses in its whitened coordinates: a unit mass matrix
    # and the step size tuned by dual averaging. On a Gaussian of unit-order scales (a
    # whitened posterior) the draws must have its mean and covariance, and each chain's
    # mean acceptance over the draws must be the one the step size was tuned for.
    mean, cov = np.array([0.3, -0.2, 0.1]), np.array([[1.0, 0.3, 0.0], [0.3, 0.8, 0.1], [0.0, 0.1, 1.2]])

    def whitened(z):
        d = z - jnp.asarray(mean)
        return -0.5 * d @ jnp.linalg.solve(jnp.asarray(cov), d)

    z, info = run_nuts(whitened, 3, chains=2, draws=600, warmup=150, seed=5, mass_matrix="identity")
    flat = z.reshape(-1, 3)
    se = np.sqrt(np.diag(cov) / effective_sample_size(z))
    assert np.all(np.abs(flat.mean(axis=0) - mean) < 4 * se), (flat.mean(axis=0), se)
    np.testing.assert_allclose(np.cov(flat, rowvar=False), cov, atol=0.2)
    assert info["divergences"] == 0 and info["mass_matrix"] == "identity"
    # Dual averaging's target is the mean acceptance: 0.9 by default.
    assert all(abs(a - 0.9) < 0.06 for a in info["mean_acceptance"]), info["mean_acceptance"]
    # A unit-scale 3-d Gaussian at acceptance 0.9 takes steps of order one (not the
    # tenth that a badly tuned warm-up left), so trajectories are a few steps long.
    assert all(0.3 < s < 1.5 for s in info["step_size"]), info["step_size"]
    with pytest.raises(ValueError, match="mass_matrix='dense'"):
        run_nuts(whitened, 3, chains=1, draws=10, warmup=0, mass_matrix="dense")

def test_split_r_hat_sees_chains_that_disagree():
    # Independent normal chains, one shifted by 1 sd: R-hat must exceed the threshold; the
    # same draws without the shift must not (a check that cannot be passed by accident).
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 500, 1))
    assert split_r_hat(x)[0] < MAX_R_HAT
    x[0] += 1.0
    r = split_r_hat(x)[0]
    assert r > 1.05, r
    # Classical R-hat by hand: sqrt(((n-1)/n W + B/n) / W) over the 8 half-chains.
    halves = np.concatenate([x[:, :250], x[:, 250:]], axis=0)[..., 0]
    n = halves.shape[1]
    W = halves.var(axis=1, ddof=1).mean()
    B = n * halves.mean(axis=1).var(ddof=1)
    assert abs(r - np.sqrt(((n - 1) / n * W + B / n) / W)) < 1e-6


def test_effective_sample_size_of_an_ar1_chain():
    # AR(1) with coefficient phi: ESS / draws -> (1 - phi) / (1 + phi).
    # (x_t = phi x_{t-1} + e_t from x_0 = 0, as a recursive filter: the Python loop took 9 s.)
    from scipy.signal import lfilter

    rng = np.random.default_rng(1)
    phi, n = 0.8, 20_000
    e = rng.normal(size=(2, n))
    e[:, 0] = 0.0
    x = lfilter([1.0], [1.0, -phi], e, axis=1)[..., None]
    ratio = effective_sample_size(x)[0] / (2 * n)
    assert abs(ratio / ((1 - phi) / (1 + phi)) - 1) < 0.15, ratio


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_a_step_size_far_too_large_is_caught():
    z, info = run_nuts(_gaussian, 3, chains=2, draws=40, warmup=0, step_size=50.0, seed=2)
    assert info["divergences"] > 0 and info["mass_matrix"] == "identity"  # (no warm-up adapted one)
    problems = check_diagnostics(split_r_hat(z), effective_sample_size(z), info["divergences"], 2, ("a", "b", "c"))
    assert problems and "divergent transition" in problems[0]


def test_prior_log_density_is_a_normal():
    prior = Prior(jnp.asarray([0.0, 2.0]), jnp.asarray([1.0, 0.5]), ("kappa", "beta"))
    theta = jnp.asarray([0.3, 1.4])
    from scipy.stats import norm

    expected = norm.logpdf(0.3, 0, 1) + norm.logpdf(1.4, 2.0, 0.5)
    assert abs(float(prior.log_density(theta)) - expected) < 1e-12
    g = jax.grad(prior.log_density)(theta)
    np.testing.assert_allclose(np.asarray(g), [-0.3, (2.0 - 1.4) / 0.25], rtol=1e-12)


def test_sampler_coordinates_carry_a_square_root_coordinate_to_its_logarithm():
    # u = sqrt(t_off) with u ~ N(0, 1) (either sign) is t = u^2 ~ chi-squared(1); in
    # phi = ln t the density is then chi2_1(e^phi) e^phi (the change of variables done by
    # hand). The sampler's density, log N(u(phi)) + log_jacobian(phi), must differ from
    # it by a constant.
    from scipy.stats import chi2, norm

    from granjax._inference._posterior import SamplerCoordinates

    coords = SamplerCoordinates(("kappa", "spin_down"), np.array([6.0, 0.7]), np.diag([0.1, 0.1]))
    assert list(coords.logged) == [False, True]
    phi = np.stack([np.full(9, 6.0), np.linspace(-3.0, 2.0, 9)], axis=1)
    theta, dtheta = coords.theta(phi)
    np.testing.assert_allclose(theta[:, 0], 6.0)
    np.testing.assert_allclose(theta[:, 1] ** 2, np.exp(phi[:, 1]), rtol=1e-14)
    ours = norm.logpdf(theta[:, 1]) + coords.log_jacobian(phi)
    exact = chi2.logpdf(np.exp(phi[:, 1]), 1) + phi[:, 1]
    assert np.ptp(ours - exact) < 1e-12
    # dtheta/dphi and the Jacobian's gradient against central differences.
    h = 1e-6
    up, down = phi.copy(), phi.copy()
    up[:, 1] += h
    down[:, 1] -= h
    np.testing.assert_allclose(dtheta[:, 1], (coords.theta(up)[0][:, 1] - coords.theta(down)[0][:, 1]) / (2 * h),
                               rtol=1e-8)
    np.testing.assert_allclose(coords.log_jacobian_gradient[1],
                               (coords.log_jacobian(up) - coords.log_jacobian(down)) / (2 * h), rtol=1e-8)
    # The whitening carried to phi: the centre is the fit's t_off in logs, the factor the
    # first-order image of L (dphi/du = 2/u), for either sign of the fit's u.
    for u_hat in (0.7, -0.7):
        c = SamplerCoordinates(("kappa", "spin_down"), np.array([6.0, u_hat]), np.array([[0.1, 0.0], [0.02, 0.1]]))
        np.testing.assert_allclose(c.centre, [6.0, np.log(0.49)])
        np.testing.assert_allclose(c.factor, np.array([[0.1, 0.0], [0.02, 0.1]]) * np.array([[1.0], [2 / u_hat]]))
    # A fit whose t_off is within LOG_SPIN_DOWN_SDS sd of 0 keeps the square root.
    near = SamplerCoordinates(("kappa", "spin_down"), np.array([6.0, 0.2]), np.diag([0.1, 0.1]))
    assert not near.logged.any()
    np.testing.assert_array_equal(near.theta(phi)[0], phi)


@pytest.mark.slow  # compile-bound (6 s): keeps the default suite under 5 minutes
def test_sequential_and_vectorized_chains_are_the_same_chains():
    # Each chain's random streams are split from the seed by chain in both methods, so
    # chain after chain (unbatched programs) and side by side (vmapped programs) must give
    # the same warm-up, step sizes and draws, to rounding.
    runs = {m: run_nuts(_gaussian, 3, chains=3, draws=40, warmup=40, seed=4, chain_method=m, chunk=20)
            for m in ("sequential", "vectorized")}
    (z_s, info_s), (z_v, info_v) = runs["sequential"], runs["vectorized"]
    assert z_s.shape == z_v.shape == (3, 40, 3)
    np.testing.assert_allclose(info_s["step_size"], info_v["step_size"], rtol=1e-9)
    np.testing.assert_allclose(z_s, z_v, rtol=1e-8, atol=1e-10)
    assert info_s["mean_leapfrog_steps"] == info_v["mean_leapfrog_steps"]
    assert (info_s["chain_method"], info_v["chain_method"]) == ("sequential", "vectorized")
    with pytest.raises(ValueError, match="chain_method='parallel'"):
        run_nuts(_gaussian, 3, chains=2, draws=10, warmup=0, chain_method="parallel")


_ONE_CORE_RUN = """
import os, sys
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # before XLA sizes its thread pool
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
sys.path.insert(0, os.path.dirname(sys.argv[1]))
from test_posterior_sampler import _gaussian
from granjax.inference import run_nuts
from granjax._inference._posterior import callbacks_deadlock, run_nuts_on_host
assert callbacks_deadlock()
z, info = run_nuts(_gaussian, 3, chains=2, draws=40, warmup=40, seed=4, chunk=20)
try:
    run_nuts_on_host(lambda z: (np.zeros(len(z)), np.zeros_like(z)), 3, chains=1, draws=4, warmup=0)
    refused = ""
except RuntimeError as err:
    refused = str(err)
np.savez(sys.argv[2], z=z, step_size=info["step_size"], mode=info["log_density"], refused=refused)
"""


@pytest.mark.slow  # two processes compiling the sampler (~20 s)
@pytest.mark.skipif(not hasattr(__import__("os"), "sched_setaffinity"), reason="needs os.sched_setaffinity")
def test_one_core_host_samples_through_the_traced_density(tmp_path):
    # On one usable core a sampler program that calls the likelihood back would deadlock
    # (XLA's CPU pool has one thread, the callback's). There the traced density is
    # compiled into the sampler instead: the same chains as the called-back density here,
    # to rounding; and a host density with no traced one is refused, not left to hang.
    import os
    import subprocess
    import sys

    script = tmp_path / "one_core.py"
    script.write_text(_ONE_CORE_RUN)
    out = tmp_path / "one_core.npz"
    subprocess.run([sys.executable, str(script), os.path.abspath(__file__), str(out)], check=True, timeout=600)
    got = np.load(out)
    assert str(got["mode"]) == "traced"
    assert "at least 2 usable CPU cores" in str(got["refused"])
    if len(os.sched_getaffinity(0)) >= 2:
        z, info = run_nuts(_gaussian, 3, chains=2, draws=40, warmup=40, seed=4, chunk=20)
        assert info["log_density"] == "called back"
        np.testing.assert_allclose(got["step_size"], info["step_size"], rtol=1e-9)
        np.testing.assert_allclose(got["z"], z, rtol=1e-8, atol=1e-10)
