"""Host-side bookkeeping for `bifurcation_diagram`: trimming buffers, collecting and
merging special points, and testing whether a state lies on a computed family."""

from __future__ import annotations

import numpy as np

from .._model import orbit_states


def _numpy_branch(branch, sp, k: int):
    """Run k trimmed to its valid points, with its refined folds inserted in place (so that
    the polyline reaches the extreme B of the branch, not just the last step before it).
    At a fold one eigenvalue is zero: it takes the smaller count of its two neighbours."""
    m = np.asarray(branch.valid[k])
    B, n, u = np.asarray(branch.B[k])[m], np.asarray(branch.n[k])[m], np.asarray(branch.n_unstable[k])[m]
    tB = np.asarray(branch.tangent[k])[m, -1]
    folds = [j for j in range(sp.kind.shape[1]) if int(sp.kind[k, j]) == 1 and bool(sp.converged[k, j])]
    for j in sorted(folds, key=lambda j: -int(sp.index[k, j])):
        a = int(sp.index[k, j])
        i = a if a + 1 < len(B) and np.sign(tB[a]) != np.sign(tB[a + 1]) else a + 1
        if i + 1 >= len(B):
            continue
        B = np.insert(B, i + 1, float(sp.B[k, j]))
        n = np.insert(n, i + 1, np.asarray(sp.n[k, j]), axis=0)
        u = np.insert(u, i + 1, min(u[i], u[i + 1]))
    return B, n, u


def _specials(branch, sp, k, kinds):
    """Converged special points of run k; `t` is the branch tangent at the bracket's start
    (branch switching drops the emanating direction along it)."""
    out = []
    for j in range(sp.kind.shape[1]):
        kind = int(sp.kind[k, j])
        if kind in kinds and bool(sp.converged[k, j]):
            out.append({"kind": "fold" if kind == 1 else "branch_point", "B": float(sp.B[k, j]),
                        "n": np.asarray(sp.n[k, j]).tolist(), "v": np.asarray(sp.v[k, j]).tolist(),
                        "sigma": float(sp.sigma[k, j]), "t": np.asarray(branch.tangent[k, int(sp.index[k, j])])})
    return out


def _dedupe(points, group, *, tol_B=1e-6, tol_n=1e-5):
    """Merge points equal up to symmetry; keep the one with the smallest σ_min (most exact)."""
    kept: list[dict] = []
    for p in sorted(points, key=lambda p: p["sigma"]):
        images = orbit_states(np.asarray(p["n"]), group)
        if not any(abs(p["B"] - q["B"]) < tol_B and np.min(np.max(np.abs(images - np.asarray(q["n"])), axis=-1)) < tol_n
                   for q in kept):
            kept.append(p)
    return sorted(kept, key=lambda p: p["B"])


def _on_family(n, B, fam, group, tol=5e-3) -> bool:
    """Is the equilibrium (n, B) on the family polyline, up to symmetry? (Linear
    interpolation in B on every segment whose B range holds B; vectorised.)"""
    Bs, ns = fam.B, fam.n
    lo, hi = np.minimum(Bs[:-1], Bs[1:]), np.maximum(Bs[:-1], Bs[1:])
    seg = np.nonzero((lo <= B) & (B <= hi) & (hi > lo))[0]
    if seg.size == 0:
        return False
    w = ((B - Bs[seg]) / (Bs[seg + 1] - Bs[seg]))[:, None]
    guess = ns[seg] + w * (ns[seg + 1] - ns[seg])
    images = orbit_states(np.asarray(n, float), group)
    return bool(np.min(np.max(np.abs(images[:, None, :] - guess[None]), axis=-1)) < tol)


def _two_level_direction(N, S):
    v = -np.ones(N) / (N - len(S))
    v[list(S)] = 1.0 / len(S)
    return v / np.linalg.norm(v)
