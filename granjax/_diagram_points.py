"""Host-side bookkeeping for `bifurcation_diagram`: trimming buffers, collecting and
merging special points, and testing whether a state lies on a computed family."""

from __future__ import annotations

import numpy as np

from ._symmetry import orbit_states


def _numpy_branch(branch, k: int):
    m = np.asarray(branch.valid[k])
    return (np.asarray(branch.B[k])[m], np.asarray(branch.n[k])[m], np.asarray(branch.n_unstable[k])[m])


def _specials(sp, k, kinds):
    out = []
    for j in range(sp.kind.shape[1]):
        kind = int(sp.kind[k, j])
        if kind in kinds and bool(sp.converged[k, j]):
            out.append({"kind": "fold" if kind == 1 else "branch_point", "B": float(sp.B[k, j]),
                        "n": np.asarray(sp.n[k, j]).tolist(), "v": np.asarray(sp.v[k, j]).tolist(),
                        "sigma": float(sp.sigma[k, j])})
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
    """Is the equilibrium (n, B) on the family polyline, up to symmetry?"""
    Bs, ns = fam.B, fam.n
    images = orbit_states(n, group)
    for i in range(len(Bs) - 1):
        lo, hi = sorted((Bs[i], Bs[i + 1]))
        if lo <= B <= hi and hi > lo:
            w = (B - Bs[i]) / (Bs[i + 1] - Bs[i])
            guess = ns[i] + w * (ns[i + 1] - ns[i])
            if np.min(np.max(np.abs(images - guess), axis=-1)) < tol:
                return True
    return False


def _two_level_direction(N, S):
    v = -np.ones(N) / (N - len(S))
    v[list(S)] = 1.0 / len(S)
    return v / np.linalg.norm(v)
