"""Seed Fig. 1: the pitchfork of the two-box system, against B and against frequency.

Same drawing as fig2_hysteresis.py for N = 2 (one wall). The asymmetric branch is
exactly B = artanh(w)/w with w = n1 - n2 (from F(n1) = F(n2) in log form); the JSON
records the largest deviation of the computed branch from it. Writes
experiments/output/fig1_pitchfork.png and .json.

    python experiments/fig1_pitchfork.py [--quick]
"""

import jax


jax.config.update("jax_enable_x64", True)

import json  # noqa: E402
import pathlib  # noqa: E402
import sys  # noqa: E402

import numpy as np  # noqa: E402


sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import fig2_hysteresis  # noqa: E402


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    code = fig2_hysteresis.main(argv + ["--boxes", "2"], name="fig1_pitchfork", default_N=2)
    path = fig2_hysteresis.OUT / "fig1_pitchfork.json"
    data = json.loads(path.read_text())
    worst = 0.0
    for br in data["branches"]:
        n = np.asarray(br["n"])
        w = n[:, 0] - n[:, 1]
        off = np.abs(w) > 1e-3
        if off.any():
            worst = max(worst, float(np.max(np.abs(np.asarray(br["B"])[off] - np.arctanh(w[off]) / w[off]))))
    data["max_abs_deviation_from_B_artanh_w_over_w"] = worst
    path.write_text(json.dumps(data))
    print(f"asymmetric branch vs B = artanh(w)/w: max |dB| = {worst:.2e}")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
