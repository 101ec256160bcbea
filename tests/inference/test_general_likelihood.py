"""The general likelihood on the full N-box model, against independent references: the
frozen line-model likelihood where the two models coincide, the full ODE against the 1-D
fast path, the model's own equilibrium and stability analysis for the states on the
reaction lines, symmetry identities, and finite differences for gradients."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
import line_reference as R  # noqa: E402  (tests/inference is on sys.path)
from granjax._inference import _likelihood as L
from granjax.inference import Channels, line_equilibria, line_of
from granjax.model import tangent_jacobian


SHIPPED = {"N3": (621.7067458236265, 2.0727650337027352, 0.94476, 2.0092), "N2": (None, 2.0, 1.0, 0.5)}


def _shipped(name):
    ds = gj.load_counts(f"data/seed_{name}_simulated.csv")
    kappa, beta, rate, t_off = SHIPPED[name]
    if kappa is None:
        kappa = float(np.median(np.asarray(ds.frequency_hz))) ** 2
    B = kappa / np.asarray(ds.frequency_hz) ** 2
    T = np.where(np.isnan(np.asarray(ds.shake_time_s)), 60.0, np.asarray(ds.shake_time_s))
    args = (jnp.asarray(ds.counts), jnp.asarray(B), jnp.asarray(ds.start_clustered), jnp.asarray(rate * T))
    return ds, beta, rate * t_off, args


@pytest.mark.slow  # compile-bound (21 s): keeps the default suite under 5 minutes
@pytest.mark.parametrize("name, spin", [("N3", True), ("N3", False), ("N2", True), ("N2", False)])
def test_general_path_equals_the_line_model_where_they_coincide(name, spin):
    # The pair and the ring of 3 keep the one-high line invariant: there the general
    # likelihood with Langer's prefactor switched off (the line model's rates), and with
    # what the line model leaves out (the lattice cell, the filling's widths, escaped
    # clustered starts read on their way back, the continuous escape point, a uniform
    # start's exit past the noise's layer and its runs on the barrier) also off, must be
    # the line model's, run by run, on the shipped data at its fitted parameters.
    ds, beta, A_t_off, args = _shipped(name)
    N = ds.n_boxes
    law = gj.PowerFlux(A=1.0, alpha=2.0, beta=beta)
    topology = gj.Topology.pair() if N == 2 else gj.Topology.cyclic(3)
    model = gj.GranularModel(topology, law)
    channels = Channels.of(topology)
    ref = R.LineModel(N=N, flux=law)
    old = jax.jit(jax.vmap(lambda c, b, cl, t: R.run_log_likelihood(ref, c, b, cl, t, A_t_off, 2.0,
                                                                    use_spin_down=spin)))(*args)
    new = jax.jit(jax.vmap(lambda c, b, cl, t: L.run_log_likelihood(model, channels, c, b, cl, -1, t, A_t_off, 2.0,
                                                                    use_spin_down=spin, langer=False, lattice=False,
                                                                    linear_noise=False, escape_drain=False,
                                                                    kept_lag=False, ghost_phase=False,
                                                                    exit_drop=None, barrier_nodes=False,
                                                                    passage_blend=False)))(*args)
    np.testing.assert_allclose(np.asarray(new), np.asarray(old), rtol=1e-6)


@pytest.mark.slow  # 17 s: the default suite keeps the full ODE path through test_unknown_start_box_...
def test_full_ode_path_matches_the_line_fast_path_on_the_ring_of_3():
    # The general path (full-ODE drains and spin-down, nodes along the stored path,
    # constrained drift) run on the ring of 3, where the 1-D fast path is exact: equal up
    # to the two discretisations.
    ds, beta, A_t_off, args = _shipped("N3")
    model = gj.GranularModel(gj.Topology.cyclic(3), gj.PowerFlux(A=1.0, alpha=2.0, beta=beta))
    fast = Channels.of(model.topology)
    general = dataclasses.replace(fast, invariant=(False,))

    def total(ch):
        return jax.jit(jax.vmap(lambda c, b, cl, t: L.run_log_likelihood(model, ch, c, b, cl, -1, t, A_t_off, 2.0)))(*args)

    a, b = np.asarray(total(fast)), np.asarray(total(general))
    assert np.max(np.abs(a - b)) < 0.03
    assert abs(a.sum() - b.sum()) < 0.02


@pytest.mark.parametrize("topology, reps, invariant", [
    # (Each case compiles its own likelihood, 5-7 s: the pair and the row of 3 run in the
    # slow suite, the ring of 3 and the unequal-walls row, which has every kind of channel,
    # in the default one.)
    pytest.param(gj.Topology.pair(), (0,), (True,), marks=pytest.mark.slow),
    (gj.Topology.cyclic(3), (0,), (True,)),
    pytest.param(gj.Topology.row(3), (0, 1), (False, True), marks=pytest.mark.slow),
    pytest.param(gj.Topology.cyclic(4), (0,), (False,), marks=pytest.mark.slow),
    pytest.param(gj.Topology.row(4), (0, 1), (False, False), marks=pytest.mark.slow),
    (gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.2], name="row"), (0, 1, 2), (False, False, False)),
])
def test_channels_group_boxes_by_symmetry(topology, reps, invariant):
    ch = Channels.of(topology)
    assert ch.reps == reps and ch.invariant == invariant
    # to_rep reads box j's state in its representative's frame: the drain from a full box j,
    # permuted, is the drain from the full representative box (an independent ODE solve).
    model = gj.GranularModel(topology, gj.EggersFlux())
    for j in range(topology.n_boxes):
        r = ch.reps[ch.orbit[j]]
        from_j = np.asarray(L.drain_path(model, model.clustered_state(j), 0.8, 30.0)[-1])
        from_r = np.asarray(L.drain_path(model, model.clustered_state(r), 0.8, 30.0)[-1])
        np.testing.assert_allclose(from_j[np.asarray(ch.to_rep[j])], from_r, atol=1e-13)
    # The uniform state's relaxation modes: the Laplacian's nonzero eigenvalues.
    lap = np.linalg.eigvalsh(topology.laplacian)[1:]
    np.testing.assert_allclose(sorted(ch.mode_rates), lap, atol=1e-12)


@pytest.mark.parametrize("topology, B", [
    (gj.Topology.row(3), 0.8), (gj.Topology.cyclic(4), 0.95),
    *(pytest.param(t, B, marks=pytest.mark.slow) for t, B in [
        (gj.Topology.row(6), 0.8), (gj.Topology.row(3), 0.95), (gj.Topology.cyclic(4), 0.8), (gj.Topology.row(4), 0.8),
        (gj.Topology.row(4), 0.95), (gj.Topology.cyclic(5), 0.8), (gj.Topology.cyclic(5), 0.95),
        (gj.Topology.row(6), 0.95)])])
def test_line_states_are_the_models_equilibria_with_their_stability(topology, B):
    # With equal walls the cluster and the saddle of each channel lie on its line: the
    # full vector field vanishes there, the cluster is stable and the saddle has exactly
    # one unstable direction (granjax.stability on the full model), for every box.
    model = gj.GranularModel(topology, gj.EggersFlux())
    ch = Channels.of(topology)
    for i in range(len(ch.reps)):
        line = ch.line(model, i)
        x_c, x_s, exists = (float(v) for v in line_equilibria(line, B))
        if not exists:
            continue
        for x, unstable in ((x_c, 0), (x_s, 1)):
            n = line.state(x)
            assert float(jnp.max(jnp.abs(model.vector_field(n, B)))) < 1e-12
            eig = np.asarray(gj.stability(model, B, n).eigenvalues).real
            assert int(np.sum(eig > 1e-9)) == unstable


@pytest.mark.slow  # compile-bound (8 s): keeps the default suite under 5 minutes
def test_growth_rate_ratio_is_langers_eigenvalue():
    # R = lambda_+ / (D Phi''): lambda_+ from the full Jacobian's eigenvalues at the saddle
    # (numpy), D Phi'' from the line's drift slope (forward differences of h).
    topology = gj.Topology.row(4)
    model = gj.GranularModel(topology, gj.EggersFlux())
    B = 0.85
    for box in (0, 1):
        line = line_of(model, box)
        _, x_s, exists = line_equilibria(line, B)
        assert bool(exists)
        n = line.state(x_s)
        lam = np.max(np.linalg.eigvals(np.asarray(tangent_jacobian(model, B, n))).real)
        eps = 1e-6
        slope = (float(line.h(x_s + eps, B)) - float(line.h(x_s - eps, B))) / (2 * eps)
        R = float(L.growth_rate_ratio(line, n, B))
        assert R == pytest.approx(lam / slope, rel=1e-5)
        assert R > 1.0  # the row's lines are not the unstable direction
    ring3 = line_of(gj.GranularModel(gj.Topology.cyclic(3), gj.EggersFlux()))
    _, x_s, _ = line_equilibria(ring3, B)
    assert float(L.growth_rate_ratio(ring3, ring3.state(x_s), B)) == pytest.approx(1.0, abs=1e-9)


def _row_runs():
    counts = jnp.asarray([[560, 25, 15], [20, 565, 15], [15, 25, 560], [210, 195, 195], [400, 190, 10]])
    return counts


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_unknown_start_box_is_the_average_over_boxes():
    # With the start box unknown the likelihood is the mean of the known-box likelihoods
    # (each box a start with probability 1/N): an exact identity of the mixture.
    model = gj.GranularModel(gj.Topology.row(3), gj.PowerFlux(A=1.0, alpha=2.0, beta=2.0))
    ch = Channels.of(model.topology)
    f = jax.jit(lambda c, k: L.run_log_likelihood(model, ch, c, 0.85, True, k, 100.0, 0.5, 2.0))
    for c in _row_runs():
        known = np.array([float(f(c, k)) for k in range(3)])
        assert float(f(c, -1)) == pytest.approx(np.log(np.mean(np.exp(known))), rel=1e-12)
    # The end box and the middle box are different states (different drains, rates): a
    # cluster found in box 1 is far likelier from a start in box 1 than from box 2.
    c = _row_runs()[0]
    assert float(f(c, 0)) > float(f(c, 1)) + 5
    # Mirror symmetry of the row: box 1 and box 3 are the same channel.
    assert float(f(c, 0)) == pytest.approx(float(f(c[::-1], 2)), rel=1e-12)


@pytest.mark.slow(seconds=130)
def test_run_likelihood_gradients_match_finite_differences_on_a_row():
    # jit + grad through the general path (full-ODE drains, the channels' passages,
    # Langer's prefactor) against central differences, in B, beta and the time scales.
    topology = gj.Topology.row(3)
    ch = Channels.of(topology)
    c = _row_runs()[4]

    def ll(theta, clustered):
        B, beta, A_T, A_t_off = theta
        model = gj.GranularModel(topology, gj.PowerFlux(A=1.0, alpha=2.0, beta=beta))
        return L.run_log_likelihood(model, ch, c, B, clustered, -1, A_T, A_t_off, 2.0)

    theta = jnp.asarray([0.88, 2.05, 90.0, 0.7])
    # (Forward mode, as the fit differentiates: the 1-D drains have dynamic trip counts.
    # The start is an argument, as in the fit, so both starts share one program each.)
    gradient, f = jax.jit(jax.jacfwd(ll)), jax.jit(ll)
    for clustered in (jnp.asarray(False), jnp.asarray(True)):
        grad = np.asarray(gradient(theta, clustered))
        for i, h in enumerate((1e-5, 1e-5, 1e-3, 1e-5)):
            e = jnp.zeros(4).at[i].set(h)
            fd = (float(f(theta + e, clustered)) - float(f(theta - e, clustered))) / (2 * h)
            assert grad[i] == pytest.approx(fd, rel=2e-4, abs=1e-6)


@pytest.mark.slow
def test_vmap_over_runs_equals_a_loop_and_everything_is_finite():
    topology = gj.Topology.cyclic(4)
    model = gj.GranularModel(topology, gj.EggersFlux(A=1.0))
    ch = Channels.of(topology)
    counts = jnp.asarray([[540, 20, 20, 20], [150, 150, 150, 150], [300, 10, 280, 10], [20, 540, 20, 20]])
    B = jnp.asarray([0.7, 0.9, 1.1, 1.4])
    clustered = jnp.asarray([True, False, False, True])
    f = lambda c, b, cl: L.run_log_likelihood(model, ch, c, b, cl, -1, 120.0, 0.5, 2.0)  # noqa: E731
    batched = np.asarray(jax.jit(jax.vmap(f))(counts, B, clustered))
    looped = np.array([float(jax.jit(f)(counts[i], B[i], clustered[i])) for i in range(4)])
    np.testing.assert_allclose(batched, looped, rtol=1e-12)
    assert np.all(np.isfinite(batched))


@pytest.mark.slow
@pytest.mark.parametrize("topology", [gj.Topology.row(3), gj.Topology.cyclic(3)])
def test_escape_probability_matches_the_jump_process(topology):
    # Over a barrier (B = 0.86, below B_bif): the probability that a uniform start has
    # clustered by T = 120 (model time) from the channels' competing Langer rates, against
    # 300 runs of the exact jump process (P = 600, counted clustered once one box holds
    # more than half the beads; no spin-down).
    from granjax.stochastic import experiment

    B, runs = 0.86, 300
    model = gj.GranularModel(topology, gj.EggersFlux(A=1.0))
    c = np.asarray(experiment(model, 600, start="uniform", time=120.0, key=jax.random.key(1), runs=runs,
                              B=jnp.asarray([B]), spin_down=None))[0]
    p_mc = float(np.mean(c.max(axis=1) > 300))
    ch = Channels.of(topology)
    log_H = [L._channel_law(ch.line(model, i), 600.0, B, False, True) for i in range(len(ch.reps))]
    H = sum(m * np.exp(float(law.shape * (np.log(120.0) - law.log_scale))) for m, law in zip(ch.orbit_sizes(), log_H))
    p_model = 1 - np.exp(-H)
    assert abs(p_model - p_mc) < 3 * np.sqrt(p_mc * (1 - p_mc) / runs)


@pytest.mark.slow  # two programs of the likelihood (~20 s); line_roots' own test stays in the default suite
def test_clustered_start_far_below_the_fold_has_a_finite_smooth_likelihood():
    # A clustered start at B well below B_sn dissolves with no bottleneck. Its likelihood
    # was NaN a small step in alpha away from 2 (the ghost's Newton step left the line):
    # now finite over alpha, and its alpha-derivative matches a central difference.
    topology = gj.Topology.cyclic(3)
    ch = Channels.of(topology)
    counts = jnp.asarray([185.0, 205.0, 210.0])

    def ll(alpha, B):
        model = gj.GranularModel(topology, gj.PowerFlux(A=1.0, alpha=alpha, beta=2.07))
        return L.run_log_likelihood(model, ch, counts, B, True, 0, 120.0, 0.5, 2.0)

    f, slope = jax.jit(ll), jax.jit(jax.jacfwd(ll))  # (made once: each jit object compiles anew)
    for B in (0.45, 0.58, 0.66):
        values = np.array([float(f(a, B)) for a in (1.98, 1.999, 2.0, 2.001, 2.02)])
        assert np.all(np.isfinite(values)), (B, values)
        h = 1e-5
        fd = (float(f(2.0 + h, B)) - float(f(2.0 - h, B))) / (2 * h)
        assert float(slope(2.0, B)) == pytest.approx(fd, rel=1e-4, abs=1e-6)


@pytest.mark.slow(seconds=110)  # the default suite keeps line_roots' two rounding-noise tests
def test_unequal_walls_every_channel_has_its_cluster_and_a_finite_run_law():
    # A row of 3 whose right wall is 20% higher has three different channels; the one of
    # the box behind the high wall has a projected rate that is rounding noise near x = 0.
    # Over the hysteresis band and beyond, each channel's cluster must be the sign change
    # of its rate from + to - that a brute-force grid finds, and the run law of both
    # starts finite (the likelihood was NaN there, stalling every fit on these walls; the
    # box behind the high wall's cluster was at x ~ 7e7).
    topology = gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.2], name="row")
    model = gj.GranularModel(topology, gj.EggersFlux(A=1.0))
    ch = Channels.of(topology)
    grid = jnp.geomspace(1e-6, 1 / 3 * (1 - 1e-9), 20001)

    # One program per channel, B an argument (run op by op, the nine cases took 28 s).
    @functools.partial(jax.jit, static_argnums=0)
    def cluster_and_rate(i, B):
        line = ch.line(model, i)
        x_c, _, exists = line_equilibria(line, B)
        return x_c, exists, jax.vmap(lambda x: line.root_function(x, B))(grid)

    for B in (0.85, 0.95, 1.05):
        for i in range(len(ch.reps)):
            x_c, exists, rate = cluster_and_rate(i, B)
            rate = np.asarray(rate)
            falls = np.flatnonzero((rate[:-1] > 0) & (rate[1:] <= 0))
            assert bool(exists) and falls.size, (B, i)
            lo, hi = float(grid[falls[0]]), float(grid[falls[0] + 1])
            assert lo <= float(x_c) <= hi, (B, i, float(x_c), lo, hi)
    # Below the fold a projected rate is least at x -> 0, where it is rounding noise: at
    # random B of 0.55-0.75 a "cluster" and a "saddle" at x ~ 1e-10 made the uniform
    # start's exit negative and its law NaN (92 of 401 B values). A fine scan of B, both
    # starts, under vmap as the fit runs it.
    law = jax.jit(jax.vmap(lambda b, cl: L.run_law(model, ch, 600.0, b, cl, 120.0, 0.5, 2.0)))
    B = np.linspace(0.5, 1.3, 81)
    out = law(jnp.asarray(np.concatenate([B, B])), jnp.asarray(np.repeat([False, True], B.size)))
    for name in ("log_p_uniform", "log_p_box", "log_p_escaped", "log_p_kept"):
        assert np.all(np.isfinite(np.asarray(getattr(out, name)))), name
    for log_w in out.log_w:
        assert not np.any(np.isnan(np.asarray(log_w)))


@pytest.mark.slow(seconds=60)  # a row of 4's run law (~40 s to compile)
def test_a_long_run_counts_states_on_the_simplex_and_has_a_finite_likelihood():
    # A fast flux (40 events a second) over a 120 s run is S = 4800 model time units: the
    # drain's 128 stored steps are 37.5 units each. Before the drain took substeps, a row
    # of 4's clustered start at B = 0.356 (below the fold: it dissolves) was counted at
    # states such as [0.15, 1, 0, 1] (three boxes' worth of beads) and its likelihood was
    # NaN. Every counted state of every node must be on the simplex, the end of the kept
    # node at the uniform state (the only stable state there), the log-likelihood finite.
    model = gj.GranularModel(gj.Topology.row(4), gj.EggersFlux(A=1.0))
    ch = Channels.of(model.topology)
    counts = jnp.asarray([516.0, 31.0, 30.0, 23.0])
    law = jax.jit(lambda B, S: L.run_law(model, ch, 600.0, B, True, S, 0.0061, 2.0))(0.356, 4800.0)
    for counted, log_w in zip(law.counted, law.log_w):
        counted = np.asarray(counted)
        np.testing.assert_allclose(counted.sum(axis=-1), 1.0, atol=1e-9)
        assert counted.min() >= 0.0 and counted.max() <= 1.0
        np.testing.assert_allclose(counted[-1], 0.25, atol=1e-6)
        assert not np.any(np.isnan(np.asarray(log_w)))
    value = L.log_counts_under(law, model, ch, counts, jnp.asarray(0))
    assert np.isfinite(float(value))


@pytest.mark.parametrize("topology", [gj.Topology.cyclic(3), gj.Topology.cyclic(4), gj.Topology.row(4),
                                      gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.2], name="row")],
                         ids=["ring3", "ring4", "row4", "row3_high"])
def test_line_wall_fluxes_are_the_models_at_the_line_state(topology):
    # The line evaluates the law at its two fractions only; the wall fluxes (and the
    # flow built from them) must be the model's at n(x), to the last bit.
    model = gj.GranularModel(topology, gj.PowerFlux(alpha=2.0, beta=2.1))
    ch = Channels.of(topology)
    for i in range(len(ch.reps)):
        line = ch.line(model, i)
        for x in (1e-9, 0.05, 1 / topology.n_boxes, 0.4):
            for u, v in zip(line.wall_fluxes(x, 0.8), model.wall_fluxes(line.state(x), 0.8)):
                np.testing.assert_array_equal(np.asarray(u), np.asarray(v))


@pytest.mark.parametrize("topology", [gj.Topology.cyclic(4), gj.Topology.row(3),
                                      pytest.param(gj.Topology.row(4), marks=pytest.mark.slow),
                                      pytest.param(gj.Topology.cyclic(6), marks=pytest.mark.slow)],
                         ids=["ring4", "row3", "row4", "ring6"])
def test_line_drift_and_mobility_are_exact_for_a_nearly_empty_box(topology):
    # h = v^T M^-1 n_dot / v^T M^-1 v and D = 1/(v^T M^-1 v) against the same algebra in
    # 80-digit arithmetic (mpmath) from the model's wall fluxes at n(x). Where the low
    # boxes are nearly empty, M mixes the box's walls' weights (~1e-2) with the low-low
    # walls' F(x) (~1e-24 at x = 1e-12): a Cholesky solve of it in double was off by up to
    # 1e4 relative; the pencil sums (`box_wall_pencil`) must be exact to rounding.
    import mpmath

    from granjax._inference._reaction import logarithmic_mean

    mpmath.mp.dps = 80
    N = topology.n_boxes
    model = gj.GranularModel(topology, gj.PowerFlux(alpha=2.0, beta=2.1))
    ch = Channels.of(topology)
    D = np.asarray(topology.incidence)
    xs = jnp.asarray([1e-12, 1e-9, 1e-6, 0.01, 0.1, 1 / N - 1e-3, 1 / N + 0.01])
    for i in range(len(ch.reps)):
        line, box = ch.line(model, i), ch.reps[i]
        for B in (0.5, 0.9):
            h = np.asarray(jax.vmap(lambda x: line.h(x, B))(xs))
            diff = np.asarray(jax.vmap(lambda x: line.diffusivity(x, B))(xs))
            for k, x in enumerate(np.asarray(xs)):
                out_i, out_j = model.wall_fluxes(line.state(x), B)
                weights = np.asarray(logarithmic_mean(out_i, out_j))
                net = [mpmath.mpf(float(a)) - mpmath.mpf(float(b)) for a, b in zip(np.asarray(out_i), np.asarray(out_j))]
                M = mpmath.matrix(N, N)
                for w in range(D.shape[1]):
                    for r in range(N):
                        for c in range(N):
                            M[r, c] += int(D[r, w]) * mpmath.mpf(float(weights[w])) * int(D[c, w])
                flow = mpmath.matrix([-sum(int(D[r, w]) * net[w] for w in range(D.shape[1])) for r in range(N)])
                v = mpmath.matrix([1] * N)
                v[box] = -(N - 1)
                # M is singular along (1, ..., 1); v and the flow sum to 0: solve on sum = 0
                # by bordering M with the constraint.
                A = mpmath.matrix(N + 1, N + 1)
                for r in range(N):
                    for c in range(N):
                        A[r, c] = M[r, c]
                    A[r, N] = A[N, r] = 1
                rhs = mpmath.matrix(list(v) + [0])
                w_ = mpmath.lu_solve(A, rhs)
                along = sum(w_[r] * v[r] for r in range(N))
                driven = sum(w_[r] * flow[r] for r in range(N))
                assert h[k] == pytest.approx(float(driven / along), rel=1e-13, abs=0.0), (i, B, x)
                assert diff[k] == pytest.approx(float(1 / along), rel=1e-13, abs=0.0), (i, B, x)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_force_along_a_line_is_minus_the_potentials_slope_and_has_the_rates_sign():
    # With equal walls the force h/D along the line is -dPhi/dx of the product form,
    # (N-1)(ln F(high) - ln F(x)) (Eggers: ln F = 2 ln n - N^2 B n^2). With unequal walls
    # (no potential) it must keep h's sign, so that its roots are the line's equilibria.
    row = gj.GranularModel(gj.Topology.row(4), gj.EggersFlux(A=1.0))
    x = jnp.linspace(0.01, 0.24, 24)
    for box in (0, 1):
        line = line_of(row, box)
        for B in (0.8, 1.2):
            lnF = lambda n: 2 * jnp.log(n) - 16 * B * n**2  # noqa: E731
            exact = 3 * (lnF(1 - 3 * x) - lnF(x))
            np.testing.assert_allclose(np.asarray(jax.vmap(lambda v: line.force(v, B))(x)), np.asarray(exact),
                                       rtol=1e-9, atol=1e-9)
    high = gj.GranularModel(gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.2], name="row"), gj.EggersFlux(A=1.0))
    x = jnp.linspace(0.002, 0.33, 300)
    for box in (0, 1, 2):
        line = line_of(high, box)
        for B in (0.6, 0.9):
            h = np.asarray(jax.vmap(lambda v: line.h(v, B))(x))
            f = np.asarray(jax.vmap(lambda v: line.root_function(v, B))(x))
            clear = np.abs(h) > 1e-12
            assert np.all(np.sign(h[clear]) == np.sign(f[clear])), (box, B)


@pytest.mark.slow(seconds=85)
def test_unequal_walls_likelihood_is_smooth_in_the_flux_shape():
    # Below the fold of the box behind the low wall, the projected rate was least both at
    # the ghost and (at the rounding level) at x -> 0: the bottleneck jumped between them
    # with beta, and a clustered run's log-likelihood by ~0.47 (seen as a fit with a
    # negative-curvature difference Hessian). Over a fine grid of beta it must now be
    # smooth: second differences at the size of the grid's curvature, not jumps.
    topology = gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.2], name="row")
    ch = Channels.of(topology)
    counts = jnp.asarray([490.0, 51.0, 59.0])

    def ll(beta):
        model = gj.GranularModel(topology, gj.PowerFlux(A=1.0, alpha=2.0, beta=beta))
        return L.run_log_likelihood(model, ch, counts, 0.6946, True, 0, 115.0, 1.95, 2.0)

    betas = 2.03 + np.linspace(-0.02, 0.02, 41)
    values = np.asarray(jax.jit(jax.vmap(ll))(jnp.asarray(betas)))
    assert np.all(np.isfinite(values))
    assert np.max(np.abs(np.diff(values, 2))) < 1e-3, np.diff(values, 2)
