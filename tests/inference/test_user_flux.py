"""A user's flux law in the calibration: the generic derived quantities (F'/F, G = ∫ ln F,
the uniform state's instability point) against closed forms and mpmath quadrature, the
likelihood through the generic path against the power family's closed forms, the fit's
parameter handling, and (slow) recovery and non-identifiability with known truth."""

import json
import os
import pathlib
import subprocess
import sys

import jax
import jax.numpy as jnp
import mpmath as mp
import numpy as np
import pytest

import granjax as gj
from lines import make_line, run_ll  # noqa: F401  (tests/inference is on sys.path)
from granjax.inference import build_problem, default_free, flux_parameter_names, parameter_names

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "experiments"))
from user_flux_law import ScaledEggers, SoftWall  # noqa: E402


def _positive_part_power(n, p):
    # n**p for n > 0, 0 for n <= 0, finite gradients at 0 (double where), as a user writes it.
    positive = n > 0
    return jnp.where(positive, jnp.exp(p * jnp.log(jnp.where(positive, n, 1.0))), 0.0)


class GenericPower(gj.AbstractFlux):
    """The power family written as a user would: only __call__, no closed forms, so every
    derived quantity goes through the generic autodiff and quadrature path."""

    alpha: jax.Array
    beta: jax.Array

    def __call__(self, n, B, N):
        return _positive_part_power(n, self.alpha) * jnp.exp(-(N**2) * B * _positive_part_power(n, self.beta))


SHAPES = [(2.0, 2.0), (1.8, 2.3), (2.2, 1.7)]


@pytest.mark.parametrize("alpha,beta", SHAPES)
@pytest.mark.parametrize("N,B", [(3, 0.8), (2, 1.2)])
def test_generic_derived_quantities_match_power_closed_forms(alpha, beta, N, B):
    generic = GenericPower(jnp.asarray(alpha), jnp.asarray(beta))
    closed = gj.PowerFlux(alpha=alpha, beta=beta)
    n = jnp.asarray([1e-9, 1e-4, 0.01, 0.1, 0.3, 0.5, 0.9])
    np.testing.assert_allclose(generic.log_integral(n, B, N), closed.log_integral(n, B, N), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(generic.log_derivative(n, B, N), closed.log_derivative(n, B, N), rtol=1e-13)
    # B_bif = alpha N^(beta-2) / beta, and its derivative in beta through the bisection's
    # Newton polish: d/dbeta = B_bif (ln N - 1/beta).
    bif = float(alpha * N ** (beta - 2) / beta)
    assert float(generic.uniform_instability_B(N)) == pytest.approx(bif, rel=1e-13)
    d_beta = jax.grad(lambda b: GenericPower(jnp.asarray(alpha), b).uniform_instability_B(N))(jnp.asarray(beta))
    assert float(d_beta) == pytest.approx(bif * (np.log(N) - 1 / beta), rel=1e-10)


def test_generic_log_integral_against_mpmath_quadrature():
    # A law with no closed form for G: SoftWall, G(n) = ∫_0^n ln F by mpmath's tanh-sinh.
    law = SoftWall(c=0.45)
    B, N = 0.9, 3
    mp.mp.dps = 30

    def G_ref(n):
        lnF = lambda x: 2 * mp.log(x) - N**2 * B * x**2 / (1 + mp.mpf("0.45") * x)  # noqa: E731
        return float(mp.quad(lnF, [0, n]))

    for n in (1e-6, 0.02, 0.2, 1 / 3, 0.8):
        assert float(law.log_integral(jnp.asarray(n), B, N)) == pytest.approx(G_ref(n), rel=1e-12, abs=1e-15)


def test_law_without_transition_gives_nan_instability_point():
    class Rising(gj.AbstractFlux):  # F = n^2 (1 + B n): never one-humped, no clustering
        def __call__(self, n, B, N):
            return n**2 * (1 + B * n)

    assert np.isnan(float(Rising().uniform_instability_B(3)))
    ds = gj.CountsDataset.from_arrays(frequency_hz=np.array([20.0, 30.0]), start=["uniform"] * 2,
                                      counts=np.array([[200, 200, 200], [190, 210, 200]]))
    with pytest.raises(ValueError, match="F'\\(1/N\\) does not change sign.*no clustering"):
        build_problem(ds, flux=Rising())


def test_law_with_negative_flux_is_refused():
    class Leaky(gj.AbstractFlux):  # negative at small n
        def __call__(self, n, B, N):
            return n**2 * jnp.exp(-(N**2) * B * n**2) - 1e-4

    ds = gj.CountsDataset.from_arrays(frequency_hz=np.array([20.0, 30.0]), start=["uniform"] * 2,
                                      counts=np.array([[200, 200, 200], [190, 210, 200]]))
    with pytest.raises(ValueError, match="F\\(n=0.001, B=0.5, N=3\\) = .*must be finite and positive"):
        build_problem(ds, flux=Leaky())


@pytest.mark.slow  # 15 s each; the default suite keeps the generic path's pieces against closed forms (above)
@pytest.mark.parametrize("N,counts,clustered", [
    (3, [12, 580, 8], False), (3, [12, 580, 8], True), (2, [250, 350], False)])
def test_likelihood_through_the_generic_path_equals_the_closed_forms(N, counts, clustered):
    generic = make_line(N, flux=GenericPower(jnp.asarray(2.0), jnp.asarray(2.1)))
    closed = make_line(N, 2.0, 2.1)
    counts = jnp.asarray(counts)

    @jax.jit
    def both(B):
        f = lambda line: run_ll(line, counts, B, clustered, 60.0, 1.5, 2.0)  # noqa: E731
        return f(generic), f(closed)

    for B in (0.8, 0.97, 1.1):
        g, c = both(jnp.asarray(B))
        assert np.isfinite(float(c))
        assert float(g) == pytest.approx(float(c), rel=1e-11, abs=1e-9)


def test_parameters_of_a_user_law():
    assert flux_parameter_names(gj.PowerFlux()) == ("alpha", "beta")  # A is the fit's `rate`
    assert flux_parameter_names(gj.EggersFlux()) == ()
    assert parameter_names(SoftWall()) == ("kappa", "gamma", "c", "rate", "spin_down")
    assert default_free(SoftWall()) == ("kappa", "c", "rate", "spin_down")
    assert default_free() == ("kappa", "beta", "rate", "spin_down")

    class Clash(gj.AbstractFlux):
        kappa: jax.Array = 1.0

        def __call__(self, n, B, N):
            return n**2 * jnp.exp(-(N**2) * B * n**2)

    with pytest.raises(ValueError, match="field 'kappa' clashes"):
        parameter_names(Clash())
    with pytest.raises(TypeError, match="needs a granjax.AbstractFlux"):
        parameter_names(lambda n, B, N: n)
    ds = gj.CountsDataset.from_arrays(frequency_hz=np.array([20.0, 30.0]), start=["uniform"] * 2,
                                      counts=np.array([[10, 580, 10], [190, 210, 200]]))
    with pytest.raises(ValueError, match="unknown parameter.*'beta'.*choose from kappa, gamma, c, rate"):
        build_problem(ds, flux=SoftWall(), free=("kappa", "beta"))
    # The start value comes from the law; kappa is guessed at B_bif of that law.
    problem = build_problem(ds, flux=SoftWall(c=0.6))
    p = problem.parameters(np.asarray(problem.fixed)[[problem.names.index(f) for f in problem.free]])
    assert float(p["c"]) == 0.6
    assert float(p["kappa"]) == pytest.approx(float(SoftWall(c=0.6).uniform_instability_B(3)) * 25.0**2)
    model = problem.model(p)
    assert isinstance(model.flux, SoftWall) and float(model.flux.c) == 0.6


@pytest.mark.slow(seconds=60)
def test_user_law_gradient_matches_finite_differences():
    # d(-log L)/dc through the generic path against central differences.
    ds = gj.CountsDataset.from_arrays(
        frequency_hz=np.array([22.0, 26.0, 30.0, 24.0, 28.0]), start=["uniform"] * 3 + ["clustered"] * 2,
        counts=np.array([[8, 584, 8], [205, 190, 205], [199, 201, 200], [590, 5, 5], [560, 20, 20]]),
        shake_time_s=np.full(5, 120.0))
    problem = build_problem(ds, flux=SoftWall(c=0.3), free=("c",), fixed={"kappa": 720.0})
    # One compiled program for the value and the gradient (compiling two doubles the cost).
    value_and_grad = jax.jit(jax.value_and_grad(gj.inference.negative_log_likelihood))
    g = float(value_and_grad(jnp.asarray([0.3]), problem)[1][0])
    h = 1e-5
    nll = lambda c: float(value_and_grad(jnp.asarray([c]), problem)[0])  # noqa: E731
    fd = (nll(0.3 + h) - nll(0.3 - h)) / (2 * h)
    assert np.isfinite(g) and g == pytest.approx(fd, rel=1e-5, abs=1e-6)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_cli_flux_errors_are_named(tmp_path):
    def run(*extra):
        return subprocess.run([sys.executable, "-m", "granjax", "fit", "data/seed_N3_simulated.csv", "--json", *extra],
                              capture_output=True, text=True, timeout=120)

    done = run("--flux", "experiments/user_flux_law.py:Nope")
    assert done.returncode == 2 and "has no attribute 'Nope'" in done.stderr
    done = run("--flux", "nosuchmodule_xyz:Law")
    assert done.returncode == 2 and "importing 'nosuchmodule_xyz' failed" in done.stderr
    done = run("--flux", "experiments/user_flux_law.py:SoftWall", "--free", "kappa,beta")
    assert done.returncode == 2 and "unknown parameter(s) ['beta']" in done.stderr and "c, rate" in done.stderr
    done = run("--flux", "experiments/user_flux_law.py:SoftWall", "--flux-param", "c")
    assert done.returncode == 2 and "--flux-param expects NAME=VALUE, got 'c'" in done.stderr
    done = run("--flux", "experiments/user_flux_law.py:SoftWall", "--flux-param", "width=2")
    assert done.returncode == 2 and "unexpected keyword argument 'width'" in done.stderr
    done = run("--flux", "experiments/user_flux_law.py:SoftWall", "--flux-param", "A=2")
    assert done.returncode == 2 and "--flux-param A: the law's overall rate is the fit's `rate`" in done.stderr


LAW_FILE = """
from __future__ import annotations

import jax
import jax.numpy as jnp

import granjax as gj


class Soft(gj.AbstractFlux):
    c: float = 0            # an int default, annotated float: a parameter
    order: int = 2          # an integer: not a parameter

    def __call__(self, n, B, N):
        n = jnp.where(n > 0, n, 0.0)
        return n**self.order * jnp.exp(-(N**2) * B * n**2 / (1 + self.c * n))


SOFT = Soft(c=0.25)
"""


def test_cli_loads_a_law_file_by_class_and_by_instance(tmp_path):
    from granjax._cli._common import CLIError
    from granjax._cli.fit import load_flux_law

    path = tmp_path / "laws.py"
    path.write_text(LAW_FILE)
    law = load_flux_law(f"{path}:Soft", ["c=0.4"])  # a file with string annotations
    assert type(law).__name__ == "Soft" and float(law.c) == 0.4
    assert flux_parameter_names(law) == ("c",)
    # The same law as SoftWall (c = 0.4), through the generic path.
    np.testing.assert_allclose(float(law.uniform_instability_B(3)), float(SoftWall(c=0.4).uniform_instability_B(3)),
                               rtol=1e-13)
    instance = load_flux_law(f"{path}:SOFT", ["c=0.1"])
    assert float(instance.c) == 0.1 and instance.order == 2
    with pytest.raises(CLIError, match="Soft has fields \\['c', 'order'\\]"):
        load_flux_law(f"{path}:SOFT", ["width=1"])
    with pytest.raises(CLIError, match="is a int, not a granjax.AbstractFlux"):
        (tmp_path / "other.py").write_text("VALUE = 3\n")
        load_flux_law(f"{tmp_path / 'other.py'}:VALUE", [])
    ds = gj.CountsDataset.from_arrays(frequency_hz=np.array([20.0, 30.0]), start=["uniform"] * 2,
                                      counts=np.array([[10, 580, 10], [190, 210, 200]]))
    with pytest.raises(ValueError, match="order \\(integer\\) are not fittable"):
        build_problem(ds, flux=law, free=("kappa", "order"))


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_subclass_that_changes_the_law_gets_the_generic_forms():
    class SoftEggers(gj.EggersFlux):  # inherits EggersFlux's closed forms, which no longer hold
        c: float = 0.5

        def __call__(self, n, B, N):
            return SoftWall(c=self.c)(n, B, N)

    law, ref = SoftEggers(), SoftWall(c=0.5)
    assert float(law.uniform_instability_B(3)) == pytest.approx(float(ref.uniform_instability_B(3)), rel=1e-13)
    assert float(law.uniform_instability_B(3)) == pytest.approx(1.2566, abs=1e-3)
    n = jnp.asarray([1e-3, 0.1, 0.5])
    np.testing.assert_allclose(law.log_integral(n, 0.9, 3), ref.log_integral(n, 0.9, 3), rtol=1e-13)
    np.testing.assert_allclose(law.log_derivative(n, 0.9, 3), ref.log_derivative(n, 0.9, 3), rtol=1e-13)
    assert default_free(law) == ("kappa", "c", "rate", "spin_down")


def test_steep_law_gives_finite_gradients_at_an_empty_box():
    # F ~ n^alpha with alpha = 5: F^2 underflows near 0, where the quadrature of G samples.
    for alpha in (4.0, 5.0, 7.0):
        g = jax.grad(lambda a: GenericPower(a, jnp.asarray(2.0)).log_integral(jnp.asarray(0.0), 0.9, 3))(alpha)
        assert np.isfinite(float(g))
        g = jax.grad(lambda a: GenericPower(a, jnp.asarray(2.0)).log_integral(jnp.asarray(1e-6), 0.9, 3))(alpha)
        ref = gj.PowerFlux(alpha=alpha, beta=2.0)
        g_ref = jax.grad(lambda a: gj.PowerFlux(alpha=a, beta=2.0).log_integral(jnp.asarray(1e-6), 0.9, 3))(alpha)
        assert float(g) == pytest.approx(float(g_ref), rel=1e-8), ref


@pytest.mark.slow(seconds=150)
def test_user_law_recovered_and_redundant_parameter_detected():
    # Known truth: exact jump-process data with SoftWall(c = 0.6) (experiments/fit_user_flux.py).
    import fit_user_flux as exp

    data = exp.simulate(7)
    # (Only c's profile interval is checked: kappa's is not computed. Three starts, not the
    # default six: half the cost of each evaluation.)
    r = gj.fit(data, flux=SoftWall(c=0.0), starts=3, seed=7, profile=("c",), progress=False)
    assert r.converged and not r.non_identifiable
    assert abs(r.parameters["kappa"] / exp.TRUTH["kappa"] - 1) < 0.05
    lo, hi = r.profile_intervals["c"]
    assert abs(r.parameters["c"] - exp.C_TRUE) < 0.2 and lo < exp.C_TRUE < hi
    assert isinstance(r.flux, SoftWall) and float(r.flux.c) == r.parameters["c"]
    # s only rescales B: s and kappa together are not identifiable, and are reported so.
    r = gj.fit(data, flux=ScaledEggers(s=1.0), starts=2, adam_steps=10, profile=(), seed=7, progress=False)
    assert set(r.non_identifiable) == {"kappa", "s"}
    assert np.isnan(r.stderr["kappa"]) and np.isnan(r.stderr["s"])


@pytest.mark.slow(seconds=120)
def test_cli_fit_with_a_user_law(tmp_path):
    done = subprocess.run([sys.executable, "-m", "granjax", "fit", "data/seed_N3_simulated.csv", "--json", "--quiet",
                           "--flux", "experiments/user_flux_law.py:SoftWall", "--flux-param", "c=0.1",
                           "--starts", "2", "--plot", str(tmp_path / "fit.png")],
                          capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert set(out["parameters"]) == {"kappa", "c", "rate", "spin_down"}
    assert out["flux"]["class"] == "SoftWall" and out["flux"]["parameters"] == ["c"]
    # The shipped data come from Eggers' law (c = 0): c's interval contains 0.
    lo, hi = out["profile_intervals_95"]["c"]
    assert lo < 0.0 < hi
    # B_bif at the fitted c, from the full model's bifurcation analysis.
    law = SoftWall(c=out["parameters"]["c"]["value"])
    assert out["B_bif"] == pytest.approx(float(law.uniform_instability_B(3)), rel=1e-9)
    assert (tmp_path / "fit.png").stat().st_size > 10_000


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_a_users_flux_law_keeps_no_exported_programs(tmp_path):
    # A user's law is code the exported programs' keys do not hash: a command that runs one
    # (`fit --flux FILE.py:NAME`, `posterior --compare ...`) enables only the XLA cache
    # (keyed on the compiled program itself), even after an earlier command in the same
    # process enabled both; with granjax's own laws, fit and the other actions use both.
    # A fit that fails on its data (after the cache is set up) shows which it enabled.
    bad = tmp_path / "one.csv"
    bad.write_text("frequency_hz,start,count_1,count_2,count_3\n25,uniform,200,200,200\n")
    user = ["--flux", "experiments/user_flux_law.py:SoftWall", "--flux-param", "c=0.1"]
    code = ("import os, sys, jax\n"
            "from granjax._cli import main, _program_cache as e\n"
            f"assert main(['fit', {str(bad)!r}, '--quiet']) == 2\n"
            "assert e._DIR is not None\n"
            f"assert main(['fit', {str(bad)!r}, '--quiet', *{user!r}]) == 2\n"
            "assert e._DIR is None, e._DIR\n"
            "assert jax.config.jax_compilation_cache_dir == os.environ['GRANJAX_CACHE_DIR']\n"
            "main(['bifurcation', '--B-range', '0:1'])\n"  # refused, after the cache is set up
            "assert e._DIR is not None\n"
            f"assert main(['posterior', {str(bad)!r}, '--quiet', '--compare', {user[1]!r}]) == 2\n"
            "assert e._DIR is None, e._DIR\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "GRANJAX_CACHE_DIR": str(tmp_path)})
    assert done.returncode == 0, done.stderr
