"""Start-up cache for the command line: granjax's compiled programs as `jax.export` artifacts.

XLA's persistent cache saves the compilation of a program, but JAX still has to trace and
lower the Python function to find the cache key: for the continuation-and-detection
programs of `bifurcation_diagram` that is seconds, on every `granjax bifurcation` call. An
exported (serialised StableHLO) program is called without tracing it again.

`enable(path)` routes every `granjax._core.compiled` program through `exported_jit`. An
artifact is keyed on the function, the static parts and array shapes of its arguments, the
installed versions of jax, jaxlib, equinox, optimistix, lineax and diffrax, and a hash of
all of granjax's source, so an upgrade or an edit never reuses a stale program. Artifacts
are written with `jax.export`'s own `serialize` and read with `deserialize`. A cache that
fails (unwritable folder, unreadable file, a program that cannot be exported) is reported
once on stderr and the program is compiled as usual. Only the command line enables it,
with granjax's own flux laws: a user's law is not part of the hashed source. XLA options
given to `enable` apply to the loaded programs only (the command line compiles them
without XLA's CPU fusion emitters: see `granjax._core.compile_options`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import os
import pathlib
import sys

import equinox as eqx
import jax

from granjax._core import set_program_compiler


_DIR: pathlib.Path | None = None
_MEMORY: dict[str, object] = {}
_REPORTED: list[str] = []
# XLA options for compiling the loaded programs (`enable(compiler_options=...)`), and the
# jitted callers of each artifact under them.
_OPTIONS: tuple = ()
_CALLERS: dict[tuple, object] = {}
# Extra XLA options per program ("module.qualname" of the `compiled` function), on top
# of _OPTIONS (`enable(program_options=...)`).
_PROGRAM_OPTIONS: dict[str, dict] = {}


def enable(path: str, *, compiler_options: dict | None = None, program_options: dict | None = None) -> None:
    """Store and load exported programs under `path`/exported; compile them with the XLA
    `compiler_options` given (e.g. {"xla_cpu_use_fusion_emitters": False}), if any, and
    the programs named in `program_options` ({"module.qualname": options}) with those
    options added."""
    global _DIR, _OPTIONS, _PROGRAM_OPTIONS
    try:
        directory = pathlib.Path(path) / "exported"
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        _report(f"cannot use {path!r} ({err})")
        return
    _DIR = directory
    _OPTIONS = tuple(sorted((compiler_options or {}).items()))
    _PROGRAM_OPTIONS = dict(program_options or {})
    set_program_compiler(exported_jit)


def disable() -> None:
    global _DIR, _OPTIONS, _PROGRAM_OPTIONS
    _DIR = None
    _OPTIONS = ()
    _PROGRAM_OPTIONS = {}
    set_program_compiler(None)


def _report(why: str) -> None:
    if not _REPORTED:  # once per process: the run goes on, compiling as usual
        print(f"granjax: program cache not used: {why}; compiling instead", file=sys.stderr)
    _REPORTED.append(why)


@functools.lru_cache(maxsize=1)
def _source_hash() -> str:
    from importlib.metadata import PackageNotFoundError, version

    h = hashlib.sha256()
    for dist in ("jax", "jaxlib", "equinox", "optimistix", "lineax", "diffrax"):
        try:
            h.update(f"{dist}={version(dist)};".encode())
        except PackageNotFoundError:
            h.update(f"{dist}=none;".encode())
    root = pathlib.Path(__file__).resolve().parent.parent
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()[:16]


def exported_jit(fn):
    """`eqx.filter_jit(fn)`, which after `enable` loads or stores an exported program."""
    jitted = eqx.filter_jit(fn)
    name = f"{fn.__module__}.{fn.__qualname__}"  # its key in `program_options`

    @functools.wraps(fn)
    def call(*args):
        if _DIR is None:
            return jitted(*args)
        dynamic, static = eqx.partition(args, eqx.is_array)
        leaves, treedef = jax.tree_util.tree_flatten(dynamic)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            # Called inside another traced program (one being exported, or under jacfwd):
            # an exported call has only a reverse-mode rule, so trace it inline.
            return jitted(*args)
        leaves = [jax.numpy.asarray(x) for x in leaves]
        signature = repr((fn.__module__, fn.__qualname__, treedef, static,
                          [(x.shape, str(x.dtype)) for x in leaves]))
        key = hashlib.sha256((signature + _source_hash()).encode()).hexdigest()[:32]
        if key not in _MEMORY:
            try:
                _MEMORY[key] = _load(key) or _export(fn, key, treedef, static, leaves)
            except Exception as err:  # noqa: BLE001 - an optimisation must never fail a run
                _report(f"{fn.__qualname__}: {type(err).__name__}: {err}")
                _MEMORY[key] = None
        exported = _MEMORY[key]
        if exported is None:
            return jitted(*args)
        options = tuple(sorted({**dict(_OPTIONS), **_PROGRAM_OPTIONS.get(name, {})}.items()))
        caller = _CALLERS.get((key, options))
        if caller is None:
            caller = _CALLERS[(key, options)] = jax.jit(exported.call, compiler_options=dict(options) or None)
        return _from_plain(caller(*leaves))

    return call


def _load(key):
    path = _DIR / f"{key}.bin"
    if not path.exists():
        return None
    try:
        return jax.export.deserialize(bytearray(path.read_bytes()))
    except Exception as err:  # noqa: BLE001 - an unreadable or foreign artifact: export again
        _report(f"unreadable artifact {path.name} ({type(err).__name__})")
        return None


def _export(fn, key, treedef, static, leaves):
    def flat(*xs):
        return _to_plain(fn(*eqx.combine(jax.tree_util.tree_unflatten(treedef, xs), static)))

    exported = jax.export.export(jax.jit(flat))(*[jax.ShapeDtypeStruct(x.shape, x.dtype) for x in leaves])
    tmp = _DIR / f"{key}.{os.getpid()}.tmp"
    tmp.write_bytes(exported.serialize())
    tmp.replace(_DIR / f"{key}.bin")  # atomic: concurrent runs never read half a file
    return exported


_MODULE = "__module__:"


def _to_plain(x):
    # Outputs as tuples and string-keyed dicts only, which `serialize` stores: a Module
    # becomes {"__module__:<module>:<class>": {field: value}}.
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
