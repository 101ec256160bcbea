"""Folds, branch points, branch switching, discovery, and differentiable B_sn / B_bif.

References are independent of granjax: mpmath solves of the reduced two-level fold
equations, brute-force multi-start Newton on a grid of B, hand-written Jacobians, and
closed forms (B_bif = alpha N^(beta-2) / beta).
"""

import itertools

import jax
import jax.numpy as jnp
import mpmath as mp
import numpy as np
import pytest

import granjax as gj


mp.mp.dps = 50


def mp_fold(N, alpha, beta, high=1, guess=None):
    """Fold of the two-level family with `high` boxes at y and N-high at x, in mpmath.

    With h = log F = alpha log t - N^2 B t^beta: F(x) = F(y) <=> h(x) = h(y), and the
    reduced equation g(x) = F(x) - F(y(x)), y = (1 - (N-high) x)/high, has g'(x) = 0
    <=> high h'(x) + (N-high) h'(y) = 0 (using F(x) = F(y)).
    """
    alpha, beta = mp.mpf(alpha), mp.mpf(beta)
    low = N - high

    def eqs(x, B):
        y = (1 - low * x) / high
        h = lambda t: alpha * mp.log(t) - N**2 * B * t**beta
        dh = lambda t: alpha / t - N**2 * B * beta * t ** (beta - 1)
        return [h(x) - h(y), high * dh(x) + low * dh(y)]

    # `guess` only picks the root; the root itself satisfies these equations to 50 digits.
    x0, B0 = guess if guess is not None else (0.12, 0.73 * alpha / 2)
    x, B = mp.findroot(eqs, (mp.mpf(x0), mp.mpf(B0)))
    return B, x


def test_mp_fold_reference_reproduces_the_seed():
    B, x = mp_fold(3, 2, 2)
    assert abs(B - mp.mpf("0.728078156873723")) < 1e-14
    assert abs(x - mp.mpf("0.125501102661738")) < 1e-14


@pytest.fixture(scope="module")
def diagram3():
    return gj.bifurcation_diagram(gj.GranularModel(gj.Topology.cyclic(3)), 0.05, 2.0)


@pytest.fixture(scope="module")
def diagram2():  # (slow: one more compilation)
    return gj.bifurcation_diagram(gj.GranularModel(gj.Topology.pair()), 0.05, 2.0)


def test_n3_fold_and_branch_point(diagram3):
    B_ref, x_ref = mp_fold(3, 2, 2)
    assert diagram3.converged
    assert len(diagram3.folds) == 1
    fold = diagram3.folds[0]
    assert abs(fold["B"] - float(B_ref)) < 1e-10
    assert abs(min(fold["n"]) - float(x_ref)) < 1e-10
    assert fold["multiplicity"] == 3
    assert len(diagram3.branch_points) == 1
    bp = diagram3.branch_points[0]
    assert abs(bp["B"] - 1.0) < 1e-10
    np.testing.assert_allclose(bp["n"], 1 / 3, atol=1e-10)
    # No fold is reported at the branch point.
    assert all(abs(f["B"] - 1.0) > 1e-3 for f in diagram3.folds)


def test_n3_families(diagram3):
    # Uniform branch + one family (one box high / two boxes high halves), three copies.
    labels = [(f.origin, f.multiplicity) for f in diagram3.families]
    assert labels == [("uniform", 1), ("switch", 3)]
    fam = diagram3.families[1]
    # Seed Fig. 2: the clustered state is stable for B > B_sn, everything else on the family
    # is unstable; the uniform state is stable below B = 1, with 2 unstable directions above.
    stable = (fam.unstable == 0) & (np.abs(fam.B - 1.0) > 1e-6)  # B = 1: the marginal junction
    assert np.all(fam.n[stable].max(axis=1) > 0.74)
    assert np.all(fam.B[stable] > 0.728078156873723 - 1e-12)
    uni = diagram3.families[0]
    assert np.all(uni.unstable[uni.B < 1 - 1e-6] == 0) and np.all(uni.unstable[uni.B > 1 + 1e-6] == 2)


@pytest.mark.slow
def test_n2_pitchfork_not_a_fold(diagram2):
    assert diagram2.folds == []
    assert len(diagram2.branch_points) == 1
    assert abs(diagram2.branch_points[0]["B"] - 1.0) < 1e-10
    fam = diagram2.families[1]
    w = fam.n[:, 0] - fam.n[:, 1]
    off = np.abs(w) > 1e-3
    np.testing.assert_allclose(fam.B[off], np.arctanh(w[off]) / w[off], rtol=1e-12)


def _hand_jacobian(topology, n, B):
    N = topology.n_boxes
    dF = 2 * n * np.exp(-(N**2) * B * n**2) * (1 - N**2 * B * n**2)
    return -topology.laplacian @ np.diag(dF)


def _unstable(topology, n, B):
    N = topology.n_boxes
    Q = np.linalg.qr((np.eye(N) - 1.0 / N)[:, : N - 1])[0]
    return int(np.sum(np.linalg.eigvals(Q.T @ _hand_jacobian(topology, n, B) @ Q).real > 1e-9))


@pytest.mark.parametrize("which", [pytest.param("diagram2", marks=pytest.mark.slow), "diagram3"])
def test_every_branch_point_is_an_equilibrium_with_direct_stability(which, request):
    diagram = request.getfixturevalue(which)
    model = gj.GranularModel(gj.Topology.from_name("cyclic", diagram.N))
    for fam in diagram.families:
        f = np.asarray(jax.vmap(model.vector_field)(jnp.asarray(fam.n), jnp.asarray(fam.B)))
        assert np.max(np.abs(f)) < 1e-12
        np.testing.assert_allclose(fam.n.sum(axis=1), 1.0, atol=1e-13)
        for B, n, u in zip(fam.B, fam.n, fam.unstable):
            if min(abs(B - 1.0), abs(B - 0.728078156873723)) > 1e-6:  # skip marginal points
                assert u == _unstable(model.topology, n, B)


def _brute_force(model, Bs, n_starts, key):
    """Multi-start Newton on a grid of B (the core `equilibrium`), unique converged roots."""
    N = model.n_boxes
    guesses = jax.random.dirichlet(key, jnp.ones(N), (n_starts,))
    solve = jax.jit(jax.vmap(jax.vmap(lambda B, g: gj.equilibrium(model, B, g), (None, 0)), (0, None)))
    eq = solve(jnp.asarray(Bs), guesses)
    found = []
    for i, B in enumerate(Bs):
        roots = np.asarray(eq.n[i])[np.asarray(eq.converged[i])]
        uniq = []
        for r in roots:
            if not any(np.max(np.abs(r - u)) < 1e-8 for u in uniq):
                uniq.append(r)
        found.append((B, uniq))
    return found


def _branch_states_at(diagram, B, group):
    """All states of every family at B (linear interpolation, then all symmetric copies)."""
    out = []
    for fam in diagram.families:
        for i in range(len(fam.B) - 1):
            lo, hi = sorted((fam.B[i], fam.B[i + 1]))
            if lo <= B <= hi and hi > lo:
                w = (B - fam.B[i]) / (fam.B[i + 1] - fam.B[i])
                guess = fam.n[i] + w * (fam.n[i + 1] - fam.n[i])
                out.extend(guess[..., np.argsort(p)] for p in group)
    return out


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
@pytest.mark.parametrize("N", [3, 4])
def test_brute_force_finds_nothing_the_branches_miss(N, diagram3):
    model = gj.GranularModel(gj.Topology.cyclic(N))
    diagram = diagram3 if N == 3 else gj.bifurcation_diagram(model, 0.05, 2.0)
    group = gj.model.automorphisms(model.topology)
    Bs = np.array([0.3, 0.75, 0.9, 1.2, 1.7])
    found = _brute_force(model, Bs, 300, jax.random.key(0))
    assert sum(len(u) for _, u in found) > len(Bs)  # the grid does find non-uniform states
    for B, roots in found:
        states = _branch_states_at(diagram, B, group)
        for r in roots:
            # Steps are <= 0.05, so linear interpolation is within ~1e-3 of the branch.
            assert min(np.max(np.abs(r - s)) for s in states) < 5e-3, (B, r)


UNEVEN_RING4 = gj.Topology.from_walls(4, [(0, 1), (1, 2), (2, 3), (3, 0)], [1.0, 1.3, 1.0, 0.8], name="uneven ring")


@pytest.mark.slow
@pytest.mark.parametrize("topology", [
    gj.Topology.row(4),
    gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.6], name="uneven row"),
    # Two symmetry-breaking branch points 3.7e-3 apart in B on one branch near B = 1.
    UNEVEN_RING4,
    gj.Topology.from_walls(4, [(0, 1), (1, 2), (2, 3)], [1.0, 1.4, 0.85], name="uneven row"),
    # No symmetry: the pitchforks unfold and most branches end in folds on both sides.
    gj.Topology.from_walls(5, [(0, 1), (1, 2), (2, 3), (3, 4), (4, 0)], [1.0, 1.2, 0.9, 1.1, 0.8],
                           name="uneven ring"),
], ids=["row4", "uneven-row3", "uneven-ring4", "uneven-row4", "uneven-ring5"])
def test_brute_force_other_topologies(topology):
    model = gj.GranularModel(topology)
    diagram = gj.bifurcation_diagram(model, 0.05, 2.0)
    assert diagram.converged
    group = gj.model.automorphisms(topology)
    Bs = np.array([0.3, 0.5, 0.65, 0.8, 0.95, 1.05, 1.1, 1.3, 1.6, 1.95])
    found = _brute_force(model, Bs, 400, jax.random.key(2))
    assert sum(len(u) for _, u in found) > 2 * len(Bs)
    for B, roots in found:
        states = _branch_states_at(diagram, B, group)
        for r in roots:
            assert min(np.max(np.abs(r - s)) for s in states) < 5e-3, (B, r)
    for fam in diagram.families:
        f = np.asarray(jax.vmap(model.vector_field)(jnp.asarray(fam.n), jnp.asarray(fam.B)))
        assert np.max(np.abs(f)) < 1e-12


def mp_symmetry_breaking_points(guesses):
    """Branch points on the mirror-symmetric branch n = (x, y, y, x), x + y = 1/2, of
    `UNEVEN_RING4` (walls (1,2), (3,4) at factor 1; the mirror swaps 1<->4, 2<->3), in mpmath:
    F(x; B) = F(y; B) and the Jacobian restricted to the antisymmetric vectors (a, b, -b, -a)
    singular. The Jacobian is written out by hand from the wall list."""
    walls, factors = [(0, 1), (1, 2), (2, 3), (3, 0)], [1, mp.mpf("1.3"), 1, mp.mpf("0.8")]
    dF = lambda t, B: 2 * t * mp.exp(-16 * B * t**2) * (1 - 16 * B * t**2)

    def eqs(x, B):
        y = mp.mpf(1) / 2 - x
        n = [x, y, y, x]
        J = mp.zeros(4, 4)
        for (i, j), c in zip(walls, factors):
            J[i, i] -= dF(n[i], c * B)
            J[i, j] += dF(n[j], c * B)
            J[j, i] += dF(n[i], c * B)
            J[j, j] -= dF(n[j], c * B)
        Q = mp.matrix([[1, 0], [0, 1], [0, -1], [-1, 0]])
        h = lambda t: 2 * mp.log(t) - 16 * B * t**2
        return [h(x) - h(y), mp.det(Q.T * J * Q)]

    return [mp.findroot(eqs, (mp.mpf(x), mp.mpf(B))) for x, B in guesses]


@pytest.mark.slow
def test_branch_points_off_the_uniform_state_to_1e12():
    # One continuation run down the mirror-symmetric branch from B = 1.03 (it passes both
    # points and the uniform state at B = 1) and detection on it. Steps are kept below the
    # 3.7e-3 between the two points: two crossings of one eigenvalue within one step leave
    # no trace at its ends (the diagram reaches them with the small first steps of a run
    # switched at B = 1).
    model = gj.GranularModel(UNEVEN_RING4)
    settings = gj.ContinuationSettings(max_points=80, B_min=0.5, B_max=1.04, ds_max=2e-3)
    run = jax.jit(lambda: gj.bifurcation.detect_special_points(
        model, gj.continuation(model, 1.03, jnp.array([0.32, 0.18, 0.18, 0.32]), settings, direction=-1.0)))
    sp = run()
    found = []  # overlapping brackets may refine one point twice
    for k in np.argsort(np.asarray(sp.B)):
        if int(sp.kind[k]) == 2 and bool(sp.converged[k]) and float(sp.B[k]) > 1.0 + 1e-6:
            if not found or abs(float(sp.B[k]) - found[-1][0]) > 1e-9:
                found.append((float(sp.B[k]), np.asarray(sp.n[k])))
    refs = mp_symmetry_breaking_points([(0.265, 1.0012), (0.28, 1.0049)])
    assert len(found) == 2
    for (B, n), (x_ref, B_ref) in zip(found, refs):
        assert abs(B - float(B_ref)) < 1e-12, (B, B_ref)
        np.testing.assert_allclose(n, [float(x_ref), 0.5 - float(x_ref), 0.5 - float(x_ref), float(x_ref)],
                                   atol=1e-12, rtol=0)


@pytest.mark.slow
def test_row_and_cyclic_share_equilibria_unequal_walls_do_not():
    # N = 3: the row and the ring have different Laplacians (and stability), not roots.
    Bs = [0.8, 1.5]
    ring = gj.GranularModel(gj.Topology.cyclic(3))
    row = gj.GranularModel(gj.Topology.row(3))
    uneven = gj.GranularModel(gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.6]))
    sets = [_brute_force(m, Bs, 200, jax.random.key(1)) for m in (ring, row, uneven)]
    for (B, a), (_, b), (_, c) in zip(*sets):
        same = lambda u, v: len(u) == len(v) and all(min(np.max(np.abs(x - y)) for y in v) < 1e-9 for x in u)
        assert same(a, b), B
        assert not same(a, c), B


def _power_fold(alpha, beta, guess, N=3):
    model = gj.GranularModel(gj.Topology.cyclic(N), gj.PowerFlux(alpha=alpha, beta=beta))
    return gj.locate_fold(model, guess.B, guess.n, guess.v)


@pytest.fixture(scope="module")
def fold0(diagram3):
    # A guess from the Eggers diagram, polished on the power family at alpha = beta = 2.
    f = diagram3.folds[0]
    model = gj.GranularModel(gj.Topology.cyclic(3), gj.PowerFlux(alpha=2.0, beta=2.0))
    return gj.locate_fold(model, f["B"], jnp.asarray(f["n"]), jnp.asarray(f["v"]))


def _mp_derivatives(N, alpha, beta, guess=None, h=mp.mpf("1e-15")):
    B = lambda a, b: mp_fold(N, a, b, guess=guess)[0]
    dB_da = (B(alpha + h, beta) - B(alpha - h, beta)) / (2 * h)
    dB_db = (B(alpha, beta + h) - B(alpha, beta - h)) / (2 * h)
    return float(dB_da), float(dB_db)


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
def test_fold_gradient_against_mpmath_finite_differences(fold0):
    f = lambda p: _power_fold(p[0], p[1], fold0).B
    p = jnp.array([2.0, 2.0])
    assert bool(fold0.converged)
    B_ref, x_ref = mp_fold(3, 2.0, 2.0)
    assert abs(float(fold0.B) - float(B_ref)) < 1e-12 and abs(float(fold0.n.min()) - float(x_ref)) < 1e-12
    rev = np.asarray(jax.jit(jax.grad(f))(p))
    fwd = np.asarray(jax.jit(jax.jacfwd(f))(p))
    ref = _mp_derivatives(3, 2.0, 2.0)
    np.testing.assert_allclose(rev, ref, rtol=1e-8)
    np.testing.assert_allclose(fwd, rev, rtol=1e-13)
    # B_sn is proportional to alpha: dB/dalpha = B/alpha exactly.
    assert abs(rev[0] - float(B_ref) / 2.0) < 1e-12


@pytest.mark.slow
def test_fold_gradient_elsewhere_against_mpmath(fold0):
    alpha, beta = 1.7, 2.6
    top = gj.Topology.cyclic(3)
    # Walk there along beta (a parameter step beyond Newton's basin is not what is tested).
    start = gj.bifurcation.fold_curve(lambda b: gj.GranularModel(top, gj.PowerFlux(alpha=alpha, beta=b)),
                          jnp.array([beta]), _power_fold(alpha, 2.0, fold0), 2.0)
    start = jax.tree_util.tree_map(lambda x: x[0], start)
    assert bool(start.converged)
    guess = (float(start.n.min()), float(start.B))
    B_ref, _ = mp_fold(3, alpha, beta, guess=guess)
    assert abs(float(start.B) - float(B_ref)) < 1e-12
    g = np.asarray(jax.grad(lambda p: _power_fold(p[0], p[1], start).B)(jnp.array([alpha, beta])))
    np.testing.assert_allclose(g, _mp_derivatives(3, alpha, beta, guess=guess), rtol=1e-8)
    assert abs(g[0] - float(B_ref) / alpha) < 1e-12


@pytest.mark.slow
def test_fold_curve_vmap_matches_reference(fold0):
    top = gj.Topology.cyclic(3)
    build = lambda b: gj.GranularModel(top, gj.PowerFlux(alpha=2.0, beta=b))
    betas = jnp.linspace(1.2, 3.5, 64)
    folds = jax.jit(lambda v: gj.bifurcation.fold_curve(build, v, fold0, 2.0))(betas)
    assert bool(jnp.all(folds.converged))
    for i in (0, 17, 63):
        B_ref, _ = mp_fold(3, 2.0, float(betas[i]), guess=(float(folds.n[i].min()), float(folds.B[i])))
        assert abs(float(folds.B[i]) - float(B_ref)) < 1e-11
    # And its derivative along beta, element by element, against mpmath.
    dB = jax.jit(jax.vmap(jax.grad(lambda b: gj.bifurcation.fold_curve(build, b[None], fold0, 2.0).B[0])))(betas[:3])
    for i in range(3):
        _, ref = _mp_derivatives(3, 2.0, float(betas[i]), guess=(float(folds.n[i].min()), float(folds.B[i])))
        assert abs(float(dB[i]) - ref) < 1e-8 * abs(ref)


@pytest.mark.parametrize("N,alpha,beta", [(3, 2.0, 2.0), (4, 1.5, 2.7), (5, 3.0, 1.4)])
def test_bifurcation_B_closed_form_and_gradient(N, alpha, beta):
    def B_bif(p):
        return gj.bifurcation_B(gj.GranularModel(gj.Topology.cyclic(N), gj.PowerFlux(alpha=p[0], beta=p[1])))[0]

    p = jnp.array([alpha, beta])
    exact = alpha * N ** (beta - 2) / beta
    assert abs(float(B_bif(p)) - exact) < 1e-13 * exact
    g = jax.grad(B_bif)(p)
    np.testing.assert_allclose(g, [exact / alpha, exact * (np.log(N) - 1 / beta)], rtol=1e-12)


def test_fold_classification_uses_rank(diagram3):
    # At the fold [H_n | H_B] keeps full rank; at the branch point it loses rank.
    model = gj.GranularModel(gj.Topology.cyclic(3))
    fold, bp = diagram3.folds[0], diagram3.branch_points[0]
    assert float(gj.bifurcation.sigma_min(model, fold["B"], jnp.asarray(fold["n"]))) > 1e-2
    assert float(gj.bifurcation.sigma_min(model, bp["B"], jnp.asarray(bp["n"]))) < 1e-12


def test_branch_switching_from_the_uniform_branch_point(diagram3):
    # The switching runs start eps from (1/3, 1/3, 1/3; B = 1) along v_S and must land on the
    # two-level family: check the exact two-level relation F(x) = F(y) on every point.
    fam = diagram3.families[1]
    F = lambda t, B: t**2 * np.exp(-9 * B * t**2)
    lo, hi = np.sort(fam.n, axis=1)[:, 0], np.sort(fam.n, axis=1)[:, 2]
    np.testing.assert_allclose(F(lo, fam.B), F(hi, fam.B), atol=1e-13)
    assert fam.origin == "switch"


@pytest.mark.slow  # compile-bound: keeps the default suite under 5 minutes
@pytest.mark.parametrize("topology", [gj.Topology.cyclic(3), gj.Topology.cyclic(4), gj.Topology.row(4)],
                         ids=["ring3", "ring4", "row4"])
def test_no_spurious_branch_points_deep_in_the_clustered_regime(topology):
    # With equal walls and a one-humped F, F(n_i) = F(n_j) across every wall allows two
    # levels only, and two-level states of different arrangements meet only where the
    # levels do, at the uniform state: the only branch point at any B is B_bif = 1. Deep
    # in the clustered regime (B up to 20, low fractions ~ exp(-N^2 B / 2) ~ 1e-70) the
    # rates and sigma_min fall to rounding noise, whose dips must not be reported.
    wide = gj.bifurcation_diagram(gj.GranularModel(topology), 0.05, 20.0)
    assert [round(b["B"], 10) for b in wide.branch_points] == [1.0]
    narrow = gj.bifurcation_diagram(gj.GranularModel(topology), 0.05, 2.0)
    np.testing.assert_allclose([f["B"] for f in wide.folds], [f["B"] for f in narrow.folds], rtol=1e-10)


def test_subset_orbits_counts():
    # Ring of 4: unordered two-level partitions {1|3}: 4 copies, {2|2} adjacent: 2, opposite: 1.
    orbits = gj.model.subset_orbits(gj.Topology.cyclic(4), unordered=True)
    assert sorted(m for _, m in orbits) == [1, 2, 4]
    total = sum(m for _, m in orbits)
    assert total == sum(len(list(itertools.combinations(range(4), k))) for k in (1, 2)) - 3
    assert len(gj.model.automorphisms(gj.Topology.cyclic(6))) == 12
    assert len(gj.model.automorphisms(gj.Topology.row(5))) == 2
    uneven = gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 1.6])
    assert len(gj.model.automorphisms(uneven)) == 1


def test_locate_fold_errors():
    model = gj.GranularModel(gj.Topology.cyclic(3))
    with pytest.raises(ValueError, match=r"locate_fold\(v_guess=...\)` must have shape \(3,\), got \(2,\)"):
        gj.locate_fold(model, 0.7, jnp.ones(3) / 3, jnp.ones(2))
    with pytest.raises(ValueError, match="needs B > 0, got B=0.0"):
        gj.locate_fold(model, 0.0, jnp.ones(3) / 3, jnp.ones(3))
    with pytest.raises(ValueError, match=r"needs equal wall factors, got \[1.0, 2.0\]"):
        gj.bifurcation_B(gj.GranularModel(gj.Topology.from_walls(3, [(0, 1), (1, 2)], [1.0, 2.0])))


@pytest.mark.slow
@pytest.mark.parametrize("N", [5, 8])
def test_large_N_discovery(N):
    model = gj.GranularModel(gj.Topology.cyclic(N))
    diagram = gj.bifurcation_diagram(model, 0.05, 2.0)
    assert diagram.converged
    partitions = gj.model.subset_orbits(model.topology, unordered=True)
    assert len(diagram.families) == 1 + len(partitions)
    single = [f for f in diagram.folds if f["family"] == "high 1"]
    assert len(single) == 1
    f = single[0]
    B_ref, x_ref = mp_fold(N, 2, 2, guess=(min(f["n"]), f["B"]))
    assert abs(f["B"] - float(B_ref)) < 1e-10 and abs(min(f["n"]) - float(x_ref)) < 1e-10
    # Every family has a fold except those that are pitchforks (|S| = N/2).
    assert len(diagram.folds) >= len(partitions) - sum(2 * len(S) == N for S, _ in partitions)
    for fam in diagram.families:
        f = np.asarray(jax.vmap(model.vector_field)(jnp.asarray(fam.n), jnp.asarray(fam.B)))
        assert np.max(np.abs(f)) < 1e-12


def test_branch_and_stability_count_unstable_directions_alike(diagram3):
    # One rule (classify_eigenvalues): every 5th point of every family has the n_unstable
    # that stability() gives for that state, evaluated afresh.
    model = gj.GranularModel(gj.Topology.cyclic(3))
    B = np.concatenate([fam.B[::5] for fam in diagram3.families])
    n = np.concatenate([fam.n[::5] for fam in diagram3.families])
    u = np.concatenate([fam.unstable[::5] for fam in diagram3.families])
    direct = jax.jit(jax.vmap(lambda b, y: gj.stability(model, b, y).n_unstable))(B, n)
    assert len(B) > 30 and set(u.tolist()) >= {0, 1}
    np.testing.assert_array_equal(np.asarray(direct), u)


def test_repeated_locate_fold_calls_compile_nothing_new(count_compiles):
    # Eager, Newton's loop was traced and compiled again on every call (~0.5 s each).
    # From the seed's rough fold (n ~ 0.1255 in two boxes, B ~ 0.73, v ~ (-2, 1, 1)) it
    # refines to the 50-digit mpmath fold, and a second call from another guess
    # compiles nothing.
    model = gj.GranularModel(gj.Topology.cyclic(3))
    n = jnp.array([1 - 2 * 0.125, 0.125, 0.125])
    v = jnp.array([-2.0, 1.0, 1.0])
    first = gj.locate_fold(model, 0.72, n, v)
    out = []
    assert count_compiles(lambda: out.append(gj.locate_fold(model, 0.74, n, v).B.block_until_ready())) == 0
    B_mp, _ = mp_fold(3, 2, 2)
    np.testing.assert_allclose([float(first.B), float(out[0])], float(B_mp), rtol=1e-12)
