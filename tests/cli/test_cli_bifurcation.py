"""`granjax bifurcation` and `granjax sensitivity`: JSON contents against independent values."""

import json
import os

import jax
import mpmath as mp
import numpy as np
import pytest

from granjax._cli import main


def mp_fold3():
    """N = 3 Eggers fold of the one-high family in mpmath (h = log F; see test_bifurcations)."""
    mp.mp.dps = 40

    def eqs(x, B):
        y = 1 - 2 * x
        h = lambda t: 2 * mp.log(t) - 9 * B * t**2
        dh = lambda t: 2 / t - 18 * B * t
        return [h(x) - h(y), dh(x) + 2 * dh(y)]

    x, B = mp.findroot(eqs, (mp.mpf("0.12"), mp.mpf("0.73")))
    return float(B), float(x)


@pytest.fixture(autouse=True)
def no_persistent_cache(monkeypatch):
    # The CLI turns on XLA's on-disk cache for the whole process; keep tests free of it.
    monkeypatch.setenv("GRANJAX_CACHE_DIR", "")


def run_json(capsys, argv):
    code = main(argv)
    out = capsys.readouterr().out
    return code, json.loads(out)


@pytest.mark.slow  # 18 s of compiling: keeps the default suite under 5 minutes
def test_bifurcation_json_and_plot(capsys, tmp_path):
    png = tmp_path / "diagram.png"
    code, data = run_json(capsys, ["bifurcation", "--boxes", "3", "--json", "--plot", str(png)])
    assert code == 0 and data["converged"]
    B_ref, x_ref = mp_fold3()
    assert len(data["folds"]) == 1
    assert abs(data["folds"][0]["B"] - B_ref) < 1e-10
    assert abs(min(data["folds"][0]["n"]) - x_ref) < 1e-10
    assert len(data["branch_points"]) == 1 and abs(data["branch_points"][0]["B"] - 1.0) < 1e-10
    for br in data["branches"]:
        assert len(br["B"]) == len(br["n"]) == len(br["unstable"])
        n = np.asarray(br["n"])
        np.testing.assert_allclose(n.sum(axis=1), 1.0, atol=1e-13)
        assert all(isinstance(u, int) for u in br["unstable"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bifurcation_bad_range(capsys):
    assert main(["bifurcation", "--B-range", "2:1"]) == 2
    assert "--B-range needs STOP > START, got '2:1'" in capsys.readouterr().err
    assert main(["bifurcation", "--B-range", "1.0"]) == 2
    assert "--B-range expects START:STOP, got '1.0'" in capsys.readouterr().err
    assert main(["bifurcation", "--alpha", "1.5"]) == 2
    assert "--alpha/--beta need --flux power" in capsys.readouterr().err


@pytest.mark.slow
def test_sensitivity_json(capsys, tmp_path):
    png = tmp_path / "ratio.png"
    code, data = run_json(capsys, ["sensitivity", "--boxes", "3", "--flux", "power", "--alpha", "2",
                                   "--beta", "2", "--json", "--plot", str(png)])
    assert code == 0
    B_ref, x_ref = mp_fold3()
    assert abs(data["B_sn"] - B_ref) < 1e-10 and abs(min(data["n_sn"]) - x_ref) < 1e-10
    assert abs(data["B_bif"] - 1.0) < 1e-12
    assert abs(data["ratio"] - B_ref) < 1e-10
    g = data["gradient"]
    # Closed forms: B_sn and B_bif are proportional to alpha (so the ratio does not depend on
    # it); B_bif = alpha N^(beta-2)/beta gives dB_bif/dbeta = ln 3 - 1/2 at alpha = beta = 2.
    assert abs(g["B_sn"]["alpha"] - B_ref / 2) < 1e-12
    assert abs(g["B_bif"]["alpha"] - 0.5) < 1e-12 and abs(g["B_bif"]["beta"] - (np.log(3) - 0.5)) < 1e-12
    assert abs(g["ratio"]["alpha"]) < 1e-12
    assert abs(g["ratio"]["beta"] - (g["B_sn"]["beta"] - B_ref * g["B_bif"]["beta"])) < 1e-12
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_exported_programs_round_trip(tmp_path, monkeypatch):
    # The command line's start-up cache: a program exported to disk and loaded back in a
    # "new process" (empty memory) returns the same Modules and values as plain jit.
    import equinox as eqx
    import jax.numpy as jnp

    import granjax as gj
    from granjax._cli import _program_cache as _exported

    def f(model, n, B):
        return gj.Fold(B=B * 2.0, n=model.vector_field(n, B), v=n, converged=B > 0, residual=jnp.sum(n)), n[0]

    model = gj.GranularModel(gj.Topology.cyclic(3))
    args = (model, jnp.array([0.5, 0.3, 0.2]), jnp.asarray(0.7))
    reference = eqx.filter_jit(f)(*args)
    monkeypatch.setattr(_exported, "_MEMORY", {})
    _exported.enable(str(tmp_path))
    try:
        call = _exported.exported_jit(f)
        first = call(*args)
        assert len(list((tmp_path / "exported").glob("*.bin"))) == 1
        monkeypatch.setattr(_exported, "_MEMORY", {})
        again = call(*args)
    finally:
        _exported.disable()
    for out in (first, again):
        assert isinstance(out[0], gj.Fold)
        for a, b in zip(jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(reference)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


@pytest.mark.slow
def test_bifurcation_json_same_with_the_start_up_cache(tmp_path):
    # The start-up cache serves consecutive shell calls, so the check runs them as new
    # processes, as a user does: without the cache, storing into an empty one, loading from
    # it. (In one pytest worker, turning XLA's persistent cache on and off again between
    # calls once crashed the worker in CI; separate processes keep that state out.)
    import os
    import subprocess
    import sys

    def call(cache_dir):
        done = subprocess.run([sys.executable, "-m", "granjax", "bifurcation", "--boxes", "3", "--json"],
                              capture_output=True, text=True, timeout=600,
                              env=dict(os.environ, GRANJAX_CACHE_DIR=cache_dir))
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout)

    plain = call("")
    stored = call(str(tmp_path))
    artifacts = sorted((tmp_path / "exported").glob("*.bin"))
    stamps = [a.stat().st_mtime_ns for a in artifacts]
    loaded = call(str(tmp_path))
    assert artifacts, "the second call stored no exported program"
    # The third call loaded what the second stored: nothing new, nothing rewritten.
    assert sorted((tmp_path / "exported").glob("*.bin")) == artifacts
    assert [a.stat().st_mtime_ns for a in artifacts] == stamps
    assert stored == loaded
    # Loaded from the cache or compiled in-process, bifurcation's programs compile with the
    # same options (`granjax._core.compile_options`): the same diagram, to rounding.
    assert _numbers_close(plain, stored, tol=1e-12)


def _numbers_close(a, b, *, tol):
    """The same JSON structure, strings and booleans; numbers within `tol` (absolute)."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_numbers_close(a[k], b[k], tol=tol) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_numbers_close(x, y, tol=tol) for x, y in zip(a, b))
    if isinstance(a, float) or isinstance(b, float):
        return isinstance(a, (int, float)) and isinstance(b, (int, float)) and abs(a - b) <= tol
    return a == b


def test_console_script_exits_fast_with_the_actions_status(tmp_path):
    # `python -m granjax` goes through `entry()`, which ends with os._exit after flushing:
    # the JSON must arrive whole and the exit status must be the action's own.
    import os
    import subprocess
    import sys

    env = dict(os.environ, GRANJAX_CACHE_DIR="")
    ok = subprocess.run([sys.executable, "-m", "granjax", "simulate", "--boxes", "2", "--beads", "20", "--B", "0.5",
                         "--time", "1", "--runs", "2", "--seed", "1", "--json"],
                        capture_output=True, text=True, timeout=300, env=env)
    assert ok.returncode == 0, ok.stderr
    counts = np.asarray(json.loads(ok.stdout)["counts"])
    assert counts.shape == (2, 2) and np.all(counts.sum(axis=1) == 20)
    bad = subprocess.run([sys.executable, "-m", "granjax", "bifurcation", "--B-range", "1.0", "--json"],
                         capture_output=True, text=True, timeout=300, env=env)
    assert bad.returncode == 2
    assert "--B-range expects START:STOP, got '1.0'" in bad.stderr


def test_fast_compilation_is_chosen_per_action_and_a_users_setting_wins(monkeypatch):
    from granjax._cli._common import FAST_COMPILE_FLAG, prefer_fast_compilation

    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    prefer_fast_compilation("sweep")
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false"
    prefer_fast_compilation("bifurcation")
    assert os.environ["XLA_FLAGS"] == f"--xla_cpu_enable_fast_math=false {FAST_COMPILE_FLAG}"
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_optimization_level=3")
    prefer_fast_compilation("bifurcation")
    assert os.environ["XLA_FLAGS"] == "--xla_backend_optimization_level=3"
    # In-process `main(argv)` (tests, scripts) leaves the environment alone.
    monkeypatch.delenv("XLA_FLAGS")
    assert main(["bifurcation", "--B-range", "1.0", "--json"]) == 2
    assert "XLA_FLAGS" not in os.environ


@pytest.mark.slow  # two new processes that compile the diagram (~10 s each)
def test_console_script_diagram_at_optimisation_level_0_matches_xla_default():
    import subprocess
    import sys

    def call(flags):
        done = subprocess.run([sys.executable, "-m", "granjax", "bifurcation", "--boxes", "3", "--json"],
                              capture_output=True, text=True, timeout=600,
                              env=dict(os.environ, GRANJAX_CACHE_DIR="", XLA_FLAGS=flags))
        assert done.returncode == 0, done.stderr
        return json.loads(done.stdout)

    # "": the console script's own choice (level 0); level 2 is XLA's default.
    assert _numbers_close(call(""), call("--xla_backend_optimization_level=2"), tol=1e-10)


def test_program_options_compile_one_program_at_level_0_with_the_same_results(tmp_path, monkeypatch):
    # `enable(program_options=...)` adds options to the named program only; the flow's
    # symmetry-line equilibria at level 0 against plain jit (level 2) to rounding.
    import jax.numpy as jnp

    import granjax as gj
    from granjax._cli import _program_cache as _exported
    from granjax._cli._common import FAST_COMPILE_PROGRAMS
    from granjax._phase_plane import _lines

    name = "granjax._phase_plane._lines._triangle_equilibria"
    assert name in FAST_COMPILE_PROGRAMS
    model = gj.GranularModel(gj.Topology.cyclic(3))
    B = jnp.asarray(0.78)
    reference = jax.device_get(_lines._triangle_equilibria(model, B))
    monkeypatch.setattr(_exported, "_MEMORY", {})
    monkeypatch.setattr(_exported, "_CALLERS", {})
    _exported.enable(str(tmp_path), compiler_options={"xla_cpu_use_fusion_emitters": False},
                     program_options={name: {"xla_backend_optimization_level": 0}})
    try:
        out = jax.device_get(_exported.exported_jit(_lines._triangle_equilibria.__wrapped__)(model, B))
    finally:
        _exported.disable()
    (options,) = [dict(opts) for _, opts in _exported._CALLERS]
    assert options == {"xla_cpu_use_fusion_emitters": False, "xla_backend_optimization_level": 0}
    valid = np.asarray(reference.valid)
    np.testing.assert_array_equal(np.asarray(out.valid), valid)
    np.testing.assert_allclose(np.asarray(out.n)[valid], np.asarray(reference.n)[valid], rtol=0, atol=1e-13)
