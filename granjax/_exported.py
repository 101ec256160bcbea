"""Start-up cache for the command line: jitted programs stored as `jax.export` artifacts.

XLA's persistent cache saves the compilation of a program, but JAX still has to trace
and lower the Python function to find the cache key: for the continuation-and-detection
program of `bifurcation_diagram` that is seconds, on every `granjax bifurcation` call.
An exported (serialised StableHLO) program is called without tracing it again. Used only
once `enable(path)` has been called (the command line does it); otherwise
`exported_jit(f)` is `eqx.filter_jit(f)`, so library calls and tests never touch disk.

Artifacts are keyed on the function, the static parts and array shapes of its
arguments, the jax version and a hash of the source of the modules the programs run
(`_SOURCES`), so an edit there or a jax upgrade never reuses a stale program. A flux law
defined outside granjax is not hashed: only the command line (granjax's own laws) enables
the cache.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import os
import pathlib
import pickle

import equinox as eqx
import jax


_DIR: pathlib.Path | None = None
_MEMORY: dict[str, tuple] = {}


def enable(path: str) -> None:
    global _DIR
    _DIR = pathlib.Path(path) / "exported"
    _DIR.mkdir(parents=True, exist_ok=True)


# The modules whose code the exported programs run (the CLI's flux laws included). Not the
# whole package: an edit elsewhere (the fit, the sweep) must not invalidate the artifacts.
_SOURCES = ("_bifurcations", "_checks", "_continuation", "_diagram", "_diagram_points", "_diagram_seeds",
            "_exported", "_flux", "_linalg", "_model", "_sensitivity", "_symmetry", "_topology")


@functools.lru_cache(maxsize=1)
def _source_hash() -> str:
    h = hashlib.sha256(jax.__version__.encode())
    root = pathlib.Path(__file__).parent
    for name in _SOURCES:
        h.update((root / f"{name}.py").read_bytes())
    return h.hexdigest()[:16]


def exported_jit(fn):
    """`eqx.filter_jit(fn)`, which after `enable` loads or stores an exported program."""
    jitted = eqx.filter_jit(fn)

    @functools.wraps(fn)
    def call(*args):
        if _DIR is None:
            return jitted(*args)
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            # Called inside another traced program (e.g. one being exported, or under
            # jacfwd): an exported call has only a reverse-mode rule, so trace it inline.
            return jitted(*args)
        leaves = [jax.numpy.asarray(x) for x in leaves]
        signature = repr((fn.__module__, fn.__qualname__, treedef, static,
                          [(x.shape, str(x.dtype)) for x in leaves]))
        key = hashlib.sha256((signature + _source_hash()).encode()).hexdigest()[:32]
        if key not in _MEMORY:
            try:
                _MEMORY[key] = _load(key) or _export(fn, key, treedef, static, leaves)
            except Exception:  # export is an optimisation: never fail a run over it
                _MEMORY[key] = None
        if _MEMORY[key] is None:
            return jitted(*args)
        exported, out_tree = _MEMORY[key]
        return _from_plain(jax.tree_util.tree_unflatten(out_tree, exported.call(*leaves)))

    return call


def _load(key):
    path = _DIR / f"{key}.bin"
    if not path.exists():
        return None
    try:
        return pickle.loads(path.read_bytes())
    except Exception:  # an unreadable or foreign artifact: export again
        return None


def _export(fn, key, treedef, static, leaves):
    def flat(*xs):
        out = _to_plain(fn(*eqx.combine(jax.tree_util.tree_unflatten(treedef, xs), static)))
        flat_out, out_tree = jax.tree_util.tree_flatten(out)
        holder.append(out_tree)
        return flat_out

    holder: list = []
    exported = jax.export.export(jax.jit(flat))(*[jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves])
    out_tree = holder[-1]
    tmp = _DIR / f"{key}.{os.getpid()}.tmp"
    # Pickled rather than `Exported.serialize()` (which needs the flatbuffers package); the
    # VJP hook is a local function and is not needed to call the program.
    blob = pickle.dumps((dataclasses.replace(exported, _get_vjp=None), out_tree))
    tmp.write_bytes(blob)
    tmp.replace(_DIR / f"{key}.bin")  # atomic: concurrent runs never read half a file
    return exported, out_tree


_MODULE = "__module__:"


def _to_plain(x):
    # Outputs as tuples and dicts only (the class named in a dict key, which belongs to
    # the tree structure): their structure pickles, a Module's need not.
    if isinstance(x, eqx.Module):
        cls = type(x)
        fields = {f.name: _to_plain(getattr(x, f.name)) for f in dataclasses.fields(x)}
        return {f"{_MODULE}{cls.__module__}:{cls.__qualname__}": fields}
    if isinstance(x, (tuple, list)):
        return tuple(_to_plain(v) for v in x)
    return x


def _from_plain(x):
    if isinstance(x, dict) and len(x) == 1 and next(iter(x)).startswith(_MODULE):
        (tag, fields), = x.items()
        module, name = tag[len(_MODULE):].split(":")
        cls = getattr(importlib.import_module(module), name)
        return cls(**{k: _from_plain(v) for k, v in fields.items()})
    if isinstance(x, tuple):
        return tuple(_from_plain(v) for v in x)
    return x
