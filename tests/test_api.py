"""The public surface: its exact names, lazy loading, types, and the package's layering."""

import ast
import importlib
import pathlib
import shutil
import subprocess
import sys

import pytest


PACKAGE = pathlib.Path(__file__).resolve().parent.parent / "granjax"

TOP_LEVEL = {
    "AbstractFlux", "B_from_experiment", "Branch", "ContinuationSettings", "CountsDataset", "DataError",
    "Diagram", "EggersFlux", "Equilibrium", "FitResult", "Fold", "FrequencyMap", "GranularModel",
    "PowerFlux", "Ramp", "Settled", "Stability", "Topology", "bifurcation_B", "bifurcation_diagram",
    "continuation", "equilibrium", "fit", "initial_state", "load_counts", "locate_fold", "ramp",
    "settle", "simulate_runs", "single_peak_fold", "stability", "sweep", "trajectory",
}
NAMESPACES = {
    "model": {"AbstractFlux", "B_from_experiment", "EggersFlux", "FrequencyMap", "GranularModel", "PowerFlux",
              "STANDARD_GRAVITY", "STARTS", "TOPOLOGIES", "Topology", "automorphisms", "equal_walls", "flux_derivative",
              "line_is_invariant", "mass_residual", "orbit_states", "subset_orbits", "tangent_basis", "tangent_jacobian"},
    "dynamics": {"DEFAULT_T_MAX", "Equilibrium", "Ramp", "STARTS", "STATUS_NAMES", "Settled", "Stability", "default_chunk_size",
                 "default_direction", "default_lanes", "default_ramp_threshold", "equilibrium", "first_crossing", "initial_state",
                 "largest_fraction", "LineRoots", "line_roots", "ramp", "settle", "settle_many", "stability", "stability_label", "sweep",
                 "trajectory"},
    "bifurcation": {"Branch", "ContinuationSettings", "Diagram", "Family", "Fold", "SpecialPoints",
                    "bifurcation_B", "bifurcation_diagram", "continuation", "correct", "detect_special_points",
                    "fold_curve", "locate_fold", "power_fold_sensitivity", "sigma_min", "single_peak_fold"},
    "phase_plane": {"BasinMap", "LineZeros", "RayBasin", "SaddleTransient", "SeparatrixBasin",
                    "TriangleEquilibria", "UNIFORM", "UNSETTLED", "basin_fractions_monte_carlo", "basin_map",
                    "classify_attractor", "dwell_time", "from_cartesian", "line_state", "saddle_transient",
                    "settle_labels", "symmetry_line_fold", "symmetry_line_rate", "symmetry_line_zeros",
                    "to_cartesian", "triangle_equilibria", "uniform_basin_rays", "uniform_basin_separatrices"},
    "stochastic": {"JumpPath", "LangevinPath", "MAX_STATES", "MasterEquation", "STARTS", "apparent_ratio",
                   "apparent_transition", "constant_schedule", "escape_rate", "evolve", "experiment",
                   "function_schedule", "hop_rates", "is_clustered", "linear_noise_covariance", "linear_noise_moments",
                   "linear_noise_step", "master_stationary", "mean_offset_step",
                   "mean_first_passage_time", "noise_matrix", "product_form_stationary", "ramp_schedule", "simulate_jump",
                   "simulate_langevin", "simulate_runs", "spin_down_schedule", "start_counts", "state_space",
                   "switched_fraction", "switching_probability"},
    "inference": {"CountsDataset", "DRIVE_PARAMETERS", "DataError", "FitResult", "ReactionLine", "Channels", "line_of", "run_log_likelihood", "RunLaw", "run_law", "clustered_start_fullest_box", "fit_topology",
                  "run_log_likelihoods", "run_scores", "robust_covariance", "run_influence", "influential_runs", "run_shifts", "INFLUENCE_NOTE", "to_internal", "coordinate_name",
                  "K_WARN", "Elpd", "fit_generalized_pareto", "psis_log_weights", "psis_loo", "waic", "compare",
                  "TARGETS", "Design", "design_runs", "run_information", "problem_with_runs", "greedy_runs",
                  "cross_fitted_sd",
                  "MAX_R_HAT", "MIN_ESS_PER_CHAIN", "Prior", "default_prior", "Posterior", "PosteriorCheckError",
                  "sample_posterior", "run_nuts", "split_r_hat", "effective_sample_size", "check_diagnostics",
                  "derived_draws", "pointwise_log_likelihood", "summarize",
                  "OPTIONAL_COLUMNS", "REQUIRED_COLUMNS", "STARTS", "TIME_PARAMETERS", "build_problem", "Evaluator",
                  "default_free", "fit", "flux_parameter_names", "law_with", "line_equilibria", "load_counts",
                  "negative_log_likelihood", "parameter_names", "unfittable_note", "write_counts"},
    "plots": {"START_MARKERS", "figure", "plot_flow_triangle", "plot_line_rate", "plot_ramp_loop",
              "plot_separatrices", "plot_sweep", "save"},
}
# Layers, lowest first: a module may import from its own layer and the ones before it.
LAYERS = ["_core", "_model", "_dynamics", "_bifurcation", "_phase_plane", "_stochastic", "_inference",
          "plots", "_cli"]


def run_python(code, timeout=120):
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stderr


def test_import_does_not_pull_matplotlib_or_enable_x64():
    run_python(
        "import sys, jax; import granjax\n"
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported'\n"
        "assert not jax.config.jax_enable_x64, 'x64 switched on by import'\n"
        "try:\n"
        "    granjax.EggersFlux()\n"
        "except TypeError as e:\n"
        "    assert 'jax_enable_x64' in str(e), e\n"
        "else:\n"
        "    raise SystemExit('float32 mode not refused')\n"
    )


def test_public_names_are_exactly_the_pinned_set():
    import granjax

    assert set(granjax.__all__) == TOP_LEVEL | set(NAMESPACES)
    # dir() (tab completion) offers the same names, not a front door's own imports.
    public = lambda module: {n for n in dir(module) if not n.startswith("_")}  # noqa: E731
    assert public(granjax) == TOP_LEVEL | set(NAMESPACES)
    for space, names in NAMESPACES.items():
        module = importlib.import_module(f"granjax.{space}")
        assert set(module.__all__) == names, space
        assert public(module) == names, space
        assert getattr(granjax, space) is module
        for name in names:
            assert getattr(module, name) is not None, (space, name)
    for name in TOP_LEVEL:  # a top-level name is the same object as in its namespace
        homes = [s for s, names in NAMESPACES.items() if name in names]
        assert homes, name
        assert all(getattr(granjax, name) is getattr(importlib.import_module(f"granjax.{s}"), name)
                   for s in homes), name


def test_public_names_load_on_first_use():
    # `import granjax` loads no solver library; a misspelt name is an AttributeError.
    run_python(
        "import sys, granjax\n"
        "heavy = [m for m in ('diffrax', 'optax', 'optimistix', 'scipy') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "granjax.GranularModel, granjax.bifurcation.Diagram\n"
        "assert 'diffrax' not in sys.modules\n"
        "granjax.stochastic.is_clustered, granjax.stochastic.apparent_transition\n"
        "assert 'scipy' not in sys.modules, 'the stochastic layer needs no scipy'\n"
        "assert 'sweep' in dir(granjax) and 'fit' in dir(granjax)\n"
        "try:\n"
        "    granjax.sweeep\n"
        "except AttributeError as e:\n"
        "    assert 'sweeep' in str(e)\n"
        "else:\n"
        "    raise SystemExit('misspelt name resolved')\n",
        timeout=300,
    )


def _lazy_table_and_typing_block(path):
    tree = ast.parse(path.read_text())
    table, typed = {}, {}
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) in ("_EXPORTS", "EXPORTS")
                                                for t in node.targets):
            if isinstance(node.value, ast.Dict) and all(isinstance(v, ast.Tuple) for v in node.value.values):
                table = {k.value: {e.value for e in v.elts} for k, v in zip(node.value.keys, node.value.values)}
            else:  # a public namespace: every name of its layer's front door
                table = {k.value: "all of the layer" for k in node.value.keys}
        if isinstance(node, ast.If) and getattr(node.test, "id", None) == "TYPE_CHECKING":
            for imp in node.body:
                key = "." * imp.level + (imp.module or "")
                for alias in imp.names:
                    if alias.name == "*":
                        typed[key] = "all of the layer"
                        continue
                    assert alias.asname == alias.name, f"{path}: {alias.name} needs `as {alias.name}`"
                    typed.setdefault(key if imp.module else "." + alias.name, set()).add(alias.name)
    return table, typed


@pytest.mark.parametrize("path", sorted(p for p in PACKAGE.rglob("*.py") if "EXPORTS" in p.read_text()
                                         and p.name in ("__init__.py",) + tuple(f"{s}.py" for s in NAMESPACES)),
                         ids=lambda p: str(p.relative_to(PACKAGE)))
def test_lazy_table_mirrored_for_type_checkers(path):
    table, typed = _lazy_table_and_typing_block(path)
    assert table, path
    assert typed == table


def _imports(path):
    """(line, target module parts, imported name) for every granjax import in `path`."""
    rel = path.relative_to(PACKAGE).parts
    here = list(rel[:-1])
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[: len(here) - (node.level - 1)]
                mod = base + (node.module.split(".") if node.module else [])
            elif node.module and (node.module == "granjax" or node.module.startswith("granjax.")):
                mod = node.module.split(".")[1:]
            else:
                continue
            for alias in node.names:
                yield node.lineno, mod, alias.name
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("granjax."):
                    parts = alias.name.split(".")[1:]
                    yield node.lineno, parts[:-1], parts[-1]


def layering_violations():
    public_namespaces = set(NAMESPACES) - {"plots"}
    hits = []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).parts
        if len(rel) == 1:
            continue  # the top level and the public namespaces re-export the layers
        mine = rel[0]
        for line, mod, name in _imports(path):
            target = mod[0] if mod else name
            where = f"{'/'.join(rel)}:{line}"
            if target == mine:
                continue  # inside its own subpackage: anything goes
            if target in public_namespaces or (not mod and not name.startswith("_")):
                if mine != "_cli" and mine != "plots":
                    hits.append(f"{where}: a layer imports the public namespace granjax.{target}")
                continue
            if target not in LAYERS:
                hits.append(f"{where}: imports unknown granjax.{'.'.join(mod + [name])}")
                continue
            if LAYERS.index(target) > LAYERS.index(mine):
                hits.append(f"{where}: upward import of {target} from layer {mine}")
            if len(mod) > 1 or name.startswith("_"):
                hits.append(f"{where}: reaches past the front door of {target} ({'.'.join(mod)}.{name})")
    return hits


def test_layers_import_only_downwards_through_front_doors():
    assert layering_violations() == []


def test_layering_check_can_fail(tmp_path, monkeypatch):
    # The check above must see a violation when there is one: an upward import, and one
    # that reaches past a front door.
    fake = tmp_path / "granjax"
    for sub in ("_core", "_model"):
        (fake / sub).mkdir(parents=True)
        (fake / sub / "__init__.py").write_text("")
    (fake / "_core" / "_checks.py").write_text("from .._model import GranularModel\n")
    (fake / "_model" / "_flux.py").write_text("from .._core._checks import require_x64\n")
    monkeypatch.setattr(sys.modules[__name__], "PACKAGE", fake)
    hits = layering_violations()
    assert any("upward import of _model from layer _core" in h for h in hits), hits
    assert any("reaches past the front door of _core" in h for h in hits), hits


@pytest.mark.slow(seconds=10)  # a static check in a subprocess; the names it resolves are pinned above
@pytest.mark.skipif(shutil.which("node") is None, reason="pyright needs node")
def test_pyright_resolves_every_public_name(tmp_path):
    pytest.importorskip("pyright")
    lines = ["import granjax", "import granjax as gj"]
    lines += [f"from granjax import {name}" for name in sorted(TOP_LEVEL | set(NAMESPACES))]
    for space, names in NAMESPACES.items():
        lines += [f"from granjax.{space} import {name}" for name in sorted(names)]
        lines += [f"gj.{space}.{name}" for name in sorted(names)]
    lines += [f"gj.{name}" for name in sorted(TOP_LEVEL)]
    (tmp_path / "uses_everything.py").write_text("\n".join(lines) + "\n")
    (tmp_path / "pyrightconfig.json").write_text('{"reportAttributeAccessIssue": "error"}')
    done = subprocess.run([sys.executable, "-m", "pyright", "--pythonpath", sys.executable, "--outputjson", "uses_everything.py"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=600)
    import json

    report = json.loads(done.stdout)
    problems = [d["message"] for d in report["generalDiagnostics"]
                if d["severity"] == "error" or "is unknown" in d["message"] or "not a known" in d["message"]]
    assert problems == [], problems[:10]
    assert report["summary"]["filesAnalyzed"] >= 1
