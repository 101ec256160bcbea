r"""The whole bifurcation diagram of a model in a B range: every branch, fold and branch point.

Strategy (host-side orchestration of a few jit-compiled, vmapped calls):

1. the uniform branch $n = 1/N$ (an equilibrium for every B on any wall graph with one
   flux law, so known without continuation): its stability on a grid of B, vectorised
   (`_uniform_branch`), and its branch points refined;
2. **branch switching** at each of them onto every emanating branch: a simple branch
   point has one kernel direction v of the tangent Jacobian; a multiple one (with equal
   walls $J = -F'(1/N)\,L$ vanishes entirely at $B_{bif}$) has the two-level directions
   $v_S = \mathbf 1_S/|S| - \mathbf 1_{S^c}/|S^c|$ that lie in its kernel — with equal walls
   these are exactly the solutions of the algebraic bifurcation equations, since
   $a\,\delta n + b\,\delta n^2 \in \operatorname{span}(\mathbf 1)$ forces $\delta n$ to take
   two values. From each, continuation runs away from the point on both sides;
2b. switching at the **branch points off the uniform state** (refined on the extended
   system of `_bifurcations._branch_point_residual`): the two tangents there are the roots
   of the algebraic bifurcation equation on the 2-d kernel of $H_z$; the one along the
   known branch is dropped and the other is followed both ways; repeated on the branch
   points of the new branches;
3. **seeds** (`_diagram_seeds`): Newton at fixed B from two-level guesses, one per orbit of
   box subsets, at $B_{\max}$ (equal walls) or at six B values (unequal walls, whose
   pitchforks unfold into branches that no branch point connects to); a seed already on
   a computed branch (up to symmetry) is dropped; then 2b on the new branches.

Families related by a wall-graph symmetry are computed once; `multiplicity` counts copies.
"""

from __future__ import annotations

import dataclasses
import jax
import jax.numpy as jnp
import numpy as np

from ._detection import detect_special_points
from .._core import classify_eigenvalues, compiled, pad_rows, require_x64
from ._continuation import _H, Branch, ContinuationSettings, _continuation, _point_data, correct
from .._model import (
    automorphisms,
    equal_walls,
    GranularModel,
    orbit_states,
    subset_orbits,
    tangent_basis,
    tangent_jacobian,
)
from ._diagram_seeds import seed_equilibria
from ._diagram_points import _dedupe, _numpy_branch, _on_family, _specials, _two_level_direction


@dataclasses.dataclass
class Family:
    """One branch of equilibria (host-side numpy), reported once per symmetry orbit.

    `B` [P], `n` [P, N], `unstable` [P] along the branch; `high` — the boxes high in the
    representative's first half (empty for the uniform branch); `multiplicity` — the
    number of symmetric copies; `origin` — 'uniform', 'switch' or 'seed'.
    """

    label: str
    high: tuple[int, ...]
    multiplicity: int
    origin: str
    B: np.ndarray
    n: np.ndarray
    unstable: np.ndarray
    folds: list[dict]


@dataclasses.dataclass
class Diagram:
    """All families, the folds (B, n, family, multiplicity) and the distinct branch points."""

    N: int
    topology: str
    families: list[Family]
    folds: list[dict]
    branch_points: list[dict]
    converged: bool


@compiled
def _run_padded(model, n0, B0, tangents, settings):
    return jax.vmap(lambda n, B, t: _continuation(model, n, B, settings, t))(n0, B0, tangents)


# Detection runs on batches of this many branches, padded to one length, so that the uniform
# branch and every continuation batch share one compiled detection program: detection is
# most of the compile time of a diagram, and inlined in each program it compiled once per
# program (3.3 s in the uniform branch's, most of 5.2 s in the continuation's, ring of 3).
DETECTION_BATCH = 8


@compiled
def _detect_padded(model, branches):
    # Branch by branch (lax.map), so that its conds really skip unused slots.
    return jax.lax.map(lambda b: detect_special_points(model, b), branches)


def _pad_branches(branches, length: int, batch: int):
    """Host-numpy `Branch` batch padded to `length` points and `batch` runs with invalid
    entries (valid=False), which detection never flags, so the padding changes no result."""

    def pad(name, x):
        x = np.asarray(x)
        extra = [(0, batch - x.shape[0])] + [(0, 0)] * (x.ndim - 1)
        if x.ndim >= 2:  # point buffers [k, S, ...]
            extra[1] = (0, length - x.shape[1])
        fill = False if name == "valid" else (0 if name == "n_valid" else None)
        if fill is None:
            # Repeat the last entry along each padded axis (finite, physical numbers).
            return np.pad(x, extra, mode="edge")
        return np.pad(x, extra, mode="constant", constant_values=fill)

    return type(branches)(**{f.name: pad(f.name, getattr(branches, f.name)) for f in dataclasses.fields(branches)})


def _detect(model, branches, length: int):
    """`detect_special_points` on each run of a host-numpy `Branch` batch, in padded chunks."""
    k = branches.B.shape[0]
    chunks = []
    for a in range(0, k, DETECTION_BATCH):
        part = jax.tree_util.tree_map(lambda x: x[a:a + DETECTION_BATCH], branches)
        sp = _detect_padded(model, _pad_branches(part, length, DETECTION_BATCH))
        chunks.append(sp)
    chunks = jax.device_get(chunks)
    return jax.tree_util.tree_map(lambda *xs: np.concatenate(xs)[:k], *chunks)


def _run(model, n0, B0, tangents, settings, length):
    # Pad the batch to a power of two (at least 2), so that the uniform run, the switching
    # runs and the seed runs mostly share one compiled program.
    # Host numpy in, strong float64 out: weak-typed inputs would compile a second program.
    k = n0.shape[0]
    size = max(2, 1 << (k - 1).bit_length())
    # Numpy, not eager jnp (each eager op is a dispatch of its own).
    pad = lambda x: pad_rows(np.asarray(x, np.float64), size)  # noqa: E731
    # One transfer to host numpy: indexing device arrays element by element is slow.
    branches = jax.device_get(_run_padded(model, pad(n0), pad(B0), pad(tangents), _traced_floats(settings)))
    return branches, _detect(model, branches, length)


# Fewest points of the uniform branch's grid (spacing 0.016 on the default range, finer
# than the continuation's largest step); more where the range needs them (`_uniform_grid_size`).
UNIFORM_GRID = 128


def _uniform_grid_size(settings) -> int:
    """Grid points for the uniform branch: spacing at most `ds_max` over [B_min, B_max]
    plus one point past B_max, rounded up to a power of two (few compiled shapes)."""
    needed = int(np.ceil((settings.B_max - settings.B_min) / settings.ds_max)) + 2
    return max(UNIFORM_GRID, 1 << (needed - 1).bit_length())


@compiled
def _uniform_branch(model, settings, size):
    """The uniform branch n = 1/N, as a batch of one run (detection: `_detect`).

    n = 1/N is an equilibrium at every B on any wall graph (every wall carries F(1/N) both
    ways), so its branch is known and needs no continuation: its point data (stability,
    sigma_min, residual) are computed at `size` values of B at once, vectorised, instead of
    step by step in a while loop (4x cheaper here). Like a continuation run, the grid
    covers [B_min, B_max] and keeps one point past B_max, so that a branch point at B_max
    is still bracketed. Its tangent is e_B."""
    N = model.n_boxes
    h = (settings.B_max - settings.B_min) / (size - 2)
    B = settings.B_min + h * jnp.arange(size)
    n = jnp.full((size, N), 1.0 / N)
    z = jnp.concatenate([n, B[:, None]], axis=1)
    n_unstable, near_zero, sigma, residual = jax.vmap(lambda zi: _point_data(model, zi))(z)
    valid = jnp.ones(size, dtype=bool)
    branch = Branch(B=B, n=n, tangent=jnp.zeros((size, N + 1)).at[:, -1].set(1.0),
                    n_unstable=n_unstable, eigenvalue_near_zero=near_zero, sigma_min=sigma,
                    residual=residual, valid=valid, n_valid=jnp.sum(valid),
                    converged=jnp.all(residual < 10 * settings.newton_tol))
    return jax.tree_util.tree_map(lambda x: x[None], branch)


def _traced_floats(settings):
    # Float fields as arrays: traced, not static, so another B range or step size reuses
    # the compiled program instead of compiling a new one.
    return jax.tree_util.tree_map(lambda x: np.asarray(x, np.float64) if isinstance(x, float) else x, settings)


@compiled
def _jacobian_at(model, n, B):
    # Jitted: an eager jacfwd dispatches dozens of tiny programs per call.
    return tangent_jacobian(model, B, n)


@compiled
def _branch_point_starts(model, z_bp, t_known, eps):
    """Starts on the branches through a simple branch point off the uniform state.

    H_z has a 2-d kernel {q1, q2} there and the branch tangents are the roots ξ of the
    algebraic bifurcation equation ξᵀ A ξ = 0, A_ij = φᵀ H_zz[q_i, q_j] (φ: left null
    vector). A is indefinite at a simple point: in its eigenbasis λ₁u² + λ₂w² = 0 gives the
    two tangents. The one closer to `t_known` (the branch the point was found on) is
    dropped; from the other, ±, Newton on the hyperplane t·(z - z_bp) = eps. Should the
    form be degenerate (|λ₂/λ₁| tiny: a multiple point), the kernel direction orthogonal to
    `t_known` is used instead.
    """
    Hz = jax.jacfwd(_H)(z_bp, model)
    U, _, Vt = jnp.linalg.svd(Hz)
    phi, Q = U[:, -1], Vt[-2:]

    def second(a, b):
        inner = lambda x: jax.jvp(lambda y: _H(y, model), (x,), (b,))[1]
        return jnp.dot(phi, jax.jvp(inner, (z_bp,), (a,))[1])

    A = jnp.array([[second(Q[0], Q[0]), second(Q[0], Q[1])], [second(Q[1], Q[0]), second(Q[1], Q[1])]])
    lam, E = jnp.linalg.eigh(0.5 * (A + A.T))  # ascending: lam[0] <= lam[1]
    roots = jnp.stack([jnp.sqrt(jnp.abs(lam[0])) * E[:, 1] + s * jnp.sqrt(jnp.abs(lam[1])) * E[:, 0]
                       for s in (1.0, -1.0)])
    roots = roots / jnp.linalg.norm(roots, axis=1, keepdims=True)
    tangents = roots @ Q
    k = jnp.argmin(jnp.abs(tangents @ t_known))
    simple = (lam[0] < 0) & (lam[1] > 0) & (jnp.minimum(-lam[0], lam[1]) > 1e-6 * jnp.max(jnp.abs(lam)))
    c = Q @ t_known
    ortho = jnp.array([-c[1], c[0]]) @ Q
    t = jnp.where(simple, tangents[k], ortho / jnp.linalg.norm(ortho))
    # Deep in the clustered regime a step of eps could leave the simplex.
    eps = jnp.minimum(eps, 0.2 * jnp.min(z_bp[:-1]))

    def one(w):
        z, ok, _ = correct(model, z_bp + eps * w, w, tol=1e-13, max_steps=30)
        return z, ok & (jnp.min(z[:-1]) >= 0), w

    return jax.vmap(one)(jnp.stack([t, -t]))


@compiled
def _switch_starts(model, z_bp, directions, eps):
    """Points on the emanating branches at distance eps from the branch point along v."""

    def one(v):
        normal = jnp.concatenate([v, jnp.zeros(1)])
        z, ok, _ = correct(model, z_bp + eps * normal, normal, tol=1e-13, max_steps=30)
        return z, ok

    return jax.vmap(one)(directions)


def _unstable_count(model, z):
    J = np.asarray(_jacobian_at(model, np.asarray(z[:-1], np.float64), np.asarray(z[-1], np.float64)))
    return int(classify_eigenvalues(np.linalg.eigvals(J))[0])


def _multiplicity(fam, group) -> int:
    """|G| / |stabiliser of the family as a set| (probes at 1/4, 1/2, 3/4 of its points)."""
    probes = [len(fam.B) * q // 4 for q in (1, 2, 3)]
    one = np.arange(fam.n.shape[1])[None]
    stab = sum(all(_on_family(fam.n[i][np.argsort(p)], fam.B[i], fam, one, tol=1e-4) for i in probes)
               for p in group)
    return len(group) // max(stab, 1)


def bifurcation_diagram(model: GranularModel, B_min: float = 0.05, B_max: float = 2.0, *,
                        settings: ContinuationSettings | None = None, eps: float = 1e-3,
                        max_rounds: int = 3) -> Diagram:
    """Compute every equilibrium branch of `model` for B in [B_min, B_max]; see the module doc.

    **Returns:** a `Diagram` (host-side numpy; not traceable — the traced work is in
    `continuation` and `detect_special_points`). `converged` is False if any run failed.
    """
    require_x64("bifurcation_diagram")
    if not 0 < B_min < B_max:
        raise ValueError(f"`bifurcation_diagram` needs 0 < B_min < B_max, got B_min={B_min}, B_max={B_max}.")
    N = model.n_boxes
    if settings is None:
        settings = ContinuationSettings(B_min=B_min, B_max=B_max)
    else:
        settings = dataclasses.replace(settings, B_min=B_min, B_max=B_max)
    # Dispatched first (JAX runs them asynchronously): the uniform branch, and the seeds of
    # step 3, which depend on nothing computed here; the host prepares meanwhile.
    grid = _uniform_grid_size(settings)
    uniform_run = _uniform_branch(model, _traced_floats(settings), grid)
    # One length for every branch handed to detection (see `_detect`).
    length = max(grid, settings.max_points)
    # 3 (its Newton solves). Seeds: two-level guesses (`_diagram_seeds`), one per orbit of
    # (ordered) subsets. Equal walls, one-humped F: F(n_i) = F(n_j) across every wall allows
    # two levels only, and a two-level family is one curve in x (B = B(x) from F(x) = F(y))
    # through the uniform branch point, which switching covers; one seed B is a check.
    # Unequal walls unfold the pitchforks into branches that may live in a B window only:
    # six seed B.
    subsets = subset_orbits(model.topology, unordered=False)
    masks = np.zeros((len(subsets), N))
    for i, (S, _) in enumerate(subsets):
        masks[i, list(S)] = 1.0
    fractions = [1.0] if equal_walls(model.topology) else [1.0, 0.8, 0.6, 0.45, 0.3, 0.15]
    B_seeds = B_min + (B_max - B_min) * np.array(fractions)
    seed_run = seed_equilibria(model, masks, B_seeds)
    group = automorphisms(model.topology)
    e_B = np.zeros(N + 1)
    e_B[-1] = 1.0
    converged = True
    Q = tangent_basis(N)
    partitions = subset_orbits(model.topology, unordered=True)

    # 1. The uniform branch.
    br = jax.device_get(uniform_run)
    sp = _detect(model, br, length)
    converged &= bool(br.converged[0])
    B, n, u = _numpy_branch(br, sp, 0)
    families = [Family("uniform", (), 1, "uniform", B, n, u, [])]
    bps = _specials(br, sp, 0, (2,))
    folds: list[dict] = []

    # 2. Branch switching at each branch point of the uniform branch.
    starts, meta = [], []
    for bp in bps:
        z_bp = np.concatenate([bp["n"], [bp["B"]]])
        Jt = np.asarray(_jacobian_at(model, np.asarray(bp["n"], np.float64), np.asarray(bp["B"], np.float64)))
        bp["unstable"] = int(classify_eigenvalues(np.linalg.eigvals(Jt))[0])
        s = np.linalg.svd(Jt, compute_uv=False)
        _, _, Vt = np.linalg.svd(Jt)
        kernel = Q @ Vt[s < 1e-6 * max(1.0, s.max()) + 1e-9].T  # N x k, orthonormal columns
        if kernel.shape[1] == 0:
            continue
        candidates = []
        for S, mult in partitions:
            v = _two_level_direction(N, S)
            if np.linalg.norm(kernel.T @ v) > 0.999:
                candidates.append((S, mult, v))
        if kernel.shape[1] == 1 and not candidates:
            candidates.append(((), 1, kernel[:, 0]))
        for S, mult, v in candidates:
            for sign in (1.0, -1.0):
                starts.append((z_bp, sign * v))
                meta.append((S, mult, sign, bp["unstable"]))
    if starts:
        z_bps = np.array([z for z, _ in starts])
        dirs = np.array([d for _, d in starts])
        # One branch point per call keeps the compiled shape independent of how many exist.
        z1 = []
        for zb in np.unique(z_bps, axis=0):
            sel = np.all(z_bps == zb, axis=1)
            z, ok = jax.device_get(_switch_starts(model, zb, dirs[sel], eps))
            converged &= bool(np.all(ok))
            z1.append((sel, np.asarray(z)))
        z_start = np.empty_like(z_bps)
        for sel, z in z1:
            z_start[sel] = z
        tangents = np.concatenate([dirs, np.zeros((len(dirs), 1))], axis=1)
        br, sp = _run(model, z_start[:, :-1], z_start[:, -1], tangents, settings, length)
        converged &= bool(np.all(br.converged))
        for a in range(0, len(meta), 2):
            S, mult, _, u_bp = meta[a]
            Bp, npl, up = _numpy_branch(br, sp, a)
            Bm, nm, um = _numpy_branch(br, sp, a + 1)
            z_bp = z_bps[a]
            fam_folds = _dedupe(_specials(br, sp, a, (1,)) + _specials(br, sp, a + 1, (1,)), group)
            bps += _specials(br, sp, a, (2,)) + _specials(br, sp, a + 1, (2,))
            label = "high " + ",".join(str(k + 1) for k in S) if S else "kernel"
            families.append(Family(label, tuple(S), mult, "switch",
                                   np.concatenate([Bp[::-1], [z_bp[-1]], Bm]),
                                   np.concatenate([npl[::-1], [z_bp[:-1]], nm]),
                                   np.concatenate([up[::-1], [u_bp], um]), fam_folds))

    # 2b. Switching at the branch points found off the uniform state (with unequal walls,
    # e.g. where one wall's equation F(n_i) = F(n_j) has its n_i = n_j root, or where a
    # symmetric branch breaks its symmetry), repeated on the branch points of the new
    # branches, up to `max_rounds` rounds.
    done: list[dict] = []

    def switch_secondary():
        nonlocal converged
        for _ in range(max_rounds):
            secondary = [b for b in _dedupe(bps, group)
                         if np.max(np.abs(np.asarray(b["n"]) - 1.0 / N)) > 1e-6
                         and not any(abs(b["B"] - d["B"]) < 1e-6 and np.max(np.abs(np.subtract(b["n"], d["n"]))) < 1e-5
                                     for d in done)]
            done.extend(secondary)
            sec_starts, sec_meta = [], []
            for b in secondary:
                z_bp = np.concatenate([b["n"], [b["B"]]])
                zs, oks, ws = jax.device_get(_branch_point_starts(model, z_bp, np.asarray(b["t"], np.float64), eps))
                # The start is eps·|t| from the point along the new tangent: a tolerance well
                # below that tells the new branch from the known one (a false "new" only costs
                # a run; the duplicate is removed below).
                if not np.all(oks) or any(_on_family(zs[0][:-1], zs[0][-1], f, group, tol=0.1 * eps)
                                          for f in families):
                    continue
                sec_starts += [(zs[0], ws[0]), (zs[1], ws[1])]
                sec_meta.append((b, z_bp))
            if not sec_starts:
                return
            starts2 = np.array([z for z, _ in sec_starts])
            tang2 = np.array([w for _, w in sec_starts])
            br, sp = _run(model, starts2[:, :-1], starts2[:, -1], tang2, settings, length)
            converged &= bool(np.all(br.converged[: len(starts2)]))
            for a in range(0, len(starts2), 2):
                Bp, npl, up = _numpy_branch(br, sp, a)
                Bm, nm, um = _numpy_branch(br, sp, a + 1)
                b, z_bp = sec_meta[a // 2]
                fam_folds = _dedupe(_specials(br, sp, a, (1,)) + _specials(br, sp, a + 1, (1,)), group)
                bps.extend(_specials(br, sp, a, (2,)) + _specials(br, sp, a + 1, (2,)))
                fam = Family(f"secondary at B={b['B']:.6g}", (), 1, "switch",
                             np.concatenate([Bm[::-1], [z_bp[-1]], Bp]), np.concatenate([nm[::-1], [z_bp[:-1]], npl]),
                             np.concatenate([um[::-1], [_unstable_count(model, z_bp)], up]), fam_folds)
                fam.multiplicity = _multiplicity(fam, group)
                families.append(fam)

    switch_secondary()

    # 3. The seeds (dispatched at the start), continued both ways, for branches that no
    # branch point connects to (with unequal walls, e.g. ones that end in folds on both
    # sides); then switching at the branch points of the new branches.
    seed_n, seed_ok = jax.device_get(seed_run)
    for j, B_seed in enumerate(B_seeds):
        new = []
        for i in range(seed_n.shape[1]):
            if not bool(seed_ok[j, i]):
                continue
            ni = np.asarray(seed_n[j, i])
            if np.allclose(ni, 1.0 / N, atol=1e-8) or any(_on_family(ni, B_seed, f, group) for f in families):
                continue
            if any(np.min(np.max(np.abs(orbit_states(ni, group) - seed_n[j, i2]), axis=-1)) < 1e-6 for i2 in new):
                continue
            new.append(i)
        if not new:
            continue
        idx = [i for i in new for _ in (0, 1)]
        tang = np.array([sg * e_B for _ in new for sg in (-1.0, 1.0)])
        br, sp = _run(model, seed_n[j][idx], np.full(len(idx), B_seed), tang, settings, length)
        converged &= bool(np.all(br.converged[: len(idx)]))
        for a, i in enumerate(new):
            Bd, nd, ud = _numpy_branch(br, sp, 2 * a)
            Bu, nu, uu = _numpy_branch(br, sp, 2 * a + 1)
            high = tuple(int(k) for k in np.nonzero(seed_n[j, i] > 1.0 / N)[0])
            fam = Family("seed high " + ",".join(str(k + 1) for k in high), high, 1, "seed",
                         np.concatenate([Bd[::-1], Bu[1:]]), np.concatenate([nd[::-1], nu[1:]]),
                         np.concatenate([ud[::-1], uu[1:]]),
                         _dedupe(_specials(br, sp, 2 * a, (1,)) + _specials(br, sp, 2 * a + 1, (1,)), group))
            fam.multiplicity = _multiplicity(fam, group)
            bps.extend(_specials(br, sp, 2 * a, (2,)) + _specials(br, sp, 2 * a + 1, (2,)))
            families.append(fam)
    switch_secondary()

    # A branch reached from two branch points is computed twice: keep the first copy
    # (a family is a duplicate when points at 1/4, 1/2 and 3/4 of it lie on an earlier one).
    unique: list[Family] = []
    for fam in families:
        probes = [len(fam.B) * q // 4 for q in (1, 2, 3)]
        if fam.origin != "uniform" and any(
                all(_on_family(fam.n[i], fam.B[i], g, group, tol=2e-3) for i in probes) for g in unique):
            continue
        unique.append(fam)
    families = unique
    for fam in families:
        folds += [dict(f, family=fam.label, multiplicity=fam.multiplicity) for f in fam.folds]
    # Sorted by B; folds at the same B to 10 digits (one low-box root shared by families
    # that differ only in which box is high, as in a row) by family label, so that their
    # order does not hang on the last bit of B.
    folds = sorted(folds, key=lambda f: (float(f"{float(f['B']):.10g}"), f["family"]))
    return Diagram(N=N, topology=model.topology.name, families=families, folds=folds,
                   branch_points=_dedupe(bps, group), converged=converged)


