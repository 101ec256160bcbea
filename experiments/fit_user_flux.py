"""Calibrating a user's flux law: parameter recovery with known truth.

Data: the exact jump process with the user law `SoftWall(c=0.6)` (experiments/
user_flux_law.py; F = n^2 exp(-N^2 B n^2 / (1 + c n))), the shipped data's design (P = 600,
N = 3 ring, both starts, 10 frequencies x 3 repetitions, T = 120 s, t_off = 0.5 s, A = 1/s),
with kappa chosen so that B_bif falls at 25 Hz. Fits:

1. `SoftWall` with c, kappa, rate and spin-down free, from c = 0: c and kappa recovered?
2. the power family (the default law) on the same data: a misspecified law, for contrast;
3. `ScaledEggers` with s and kappa both free: must be reported non-identifiable.

    python experiments/fit_user_flux.py [--seed 7]

Writes experiments/output/fit_user_flux.json; progress on stderr.
"""

import jax


jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import granjax as gj  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import fit_coverage  # noqa: E402  (the same design and simulator)
from user_flux_law import ScaledEggers, SoftWall  # noqa: E402

C_TRUE = 0.6

B_BIF_TRUE = float(SoftWall(c=C_TRUE).uniform_instability_B(3))
TRUTH = {"c": C_TRUE, "kappa": B_BIF_TRUE * 25.0**2, "rate": 1.0, "spin_down": 0.5}


def simulate(seed):
    return fit_coverage.simulate(seed, law=SoftWall(c=C_TRUE), kappa=TRUTH["kappa"], spin_down=TRUTH["spin_down"])


def summary(result):
    return {"parameters": result.parameters, "stderr": result.stderr, "loss": result.loss,
            "converged": result.converged, "non_identifiable": list(result.non_identifiable),
            "profile_intervals_95": {k: list(v) for k, v in result.profile_intervals.items()},
            "start_losses": list(result.starts_losses)}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", default=str(pathlib.Path(__file__).resolve().parent / "output" / "fit_user_flux.json"))
    args = parser.parse_args()
    data = simulate(args.seed)
    out = {"truth": TRUTH, "seed": args.seed, "fits": {}}
    for label, kw in (("SoftWall", dict(flux=SoftWall(c=0.0))),
                      ("power (misspecified)", dict()),
                      ("ScaledEggers (redundant)", dict(flux=ScaledEggers(s=1.0), profile=()))):
        t0 = time.perf_counter()
        r = gj.fit(data, seed=args.seed, progress=False, **kw)
        out["fits"][label] = summary(r) | {"wall_s": time.perf_counter() - t0}
        print(f"{label}: {json.dumps(out['fits'][label]['parameters'])} loss {r.loss:.4f} non-identifiable "
              f"{list(r.non_identifiable)} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)
    pathlib.Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    pathlib.Path(args.out).write_text(json.dumps(out, indent=1, default=lambda x: np.asarray(x).tolist()) + "\n")
    print(json.dumps(out["fits"]["SoftWall"], indent=1))


if __name__ == "__main__":
    main()
