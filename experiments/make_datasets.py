"""Generate the shipped example datasets with granjax's exact jump-process simulator.

SIMULATED DATA, not measurements: modelled on the seed's experiments (600 glass beads,
r = 1.25 mm, e = 0.97, wall h = 23 mm, amplitude a = 6.5 mm, frequency varied). The
true parameters are written beside each file (data/<name>.truth.json).

    python experiments/make_datasets.py
"""

import jax


jax.config.update("jax_enable_x64", True)

import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import granjax as gj  # noqa: E402
from granjax.stochastic import experiment  # noqa: E402


HERE = pathlib.Path(__file__).resolve().parent.parent / "data"
BEADS = 600
SHAKE_TIME_S = 120.0


def make(name, N, starts, frequencies, *, kappa, rate, spin_down, repetitions, seed):
    topology = gj.Topology.pair() if N == 2 else gj.Topology.cyclic(N)
    model = gj.GranularModel(topology, gj.EggersFlux(A=rate))
    fmap = gj.FrequencyMap(kappa=kappa, gamma=2.0)
    rows = []
    key = jax.random.key(seed)
    for start in starts:
        key, sub = jax.random.split(key)
        counts = np.asarray(experiment(model, BEADS, start=start, time=SHAKE_TIME_S, key=sub,
                                       runs=repetitions, frequency=jnp.asarray(frequencies),
                                       frequency_map=fmap, spin_down=spin_down))
        for i, f in enumerate(frequencies):
            for r in range(repetitions):
                rows.append((f, start, counts[i, r]))
    ds = gj.CountsDataset.from_arrays(
        frequency_hz=np.array([r[0] for r in rows]), start=[r[1] for r in rows],
        counts=np.array([r[2] for r in rows]), shake_time_s=np.full(len(rows), SHAKE_TIME_S),
        amplitude_mm=np.full(len(rows), 6.5), beads=np.full(len(rows), BEADS),
        topology="pair" if N == 2 else "cyclic", run=[f"sim-{i + 1:03d}" for i in range(len(rows))])
    gj.inference.write_counts(HERE / f"{name}.csv", ds)
    truth = {"simulated": True, "generator": "granjax._protocols.experiment (exact Gillespie)",
             "command": "python experiments/make_datasets.py", "beads": BEADS, "n_boxes": N,
             "flux": "Eggers, alpha = beta = 2", "kappa_hz2": kappa, "gamma": 2.0, "rate_per_s": rate,
             "shake_time_s": SHAKE_TIME_S, "spin_down_s": spin_down, "seed": seed,
             "repetitions": repetitions, "frequencies_hz": list(map(float, frequencies))}
    (HERE / f"{name}.truth.json").write_text(json.dumps(truth, indent=2) + "\n")
    print(f"wrote data/{name}.csv ({len(rows)} runs)", file=sys.stderr)


if __name__ == "__main__":
    # N = 3 ring: B = 1 at 25 Hz, B_sn = 0.728 at 29.3 Hz.
    make("seed_N3_simulated", 3, ("uniform", "clustered"), np.linspace(21.0, 33.0, 10),
         kappa=625.0, rate=1.0, spin_down=0.5, repetitions=3, seed=2026)
    # N = 2 pair: pitchfork at B = 1, i.e. 25 Hz; uniform starts only (the seed's dots).
    make("seed_N2_simulated", 2, ("uniform",), np.linspace(18.0, 32.0, 15),
         kappa=625.0, rate=1.0, spin_down=0.5, repetitions=4, seed=2027)
