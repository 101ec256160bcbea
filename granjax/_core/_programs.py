"""`compiled`: the decorator for granjax's stand-alone compiled programs.

A decorated function is `equinox.filter_jit` of itself, compiled with `compile_options()`
(on a CPU, XLA's fusion emitters off): plain JAX, no disk, no state. A
front end may route these programs through its own compiler once, before any of them runs
(`set_program_compiler`): the command line stores them as `jax.export` artifacts so that a
new process neither traces nor compiles them again (see `granjax._cli`). The numerics do
not know whether or how that happens; a library user never meets it.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable

import equinox as eqx
import jax


_COMPILER: Callable | None = None

# XLA's CPU fusion emitters, off for granjax's programs: they are loops of small
# operations on a few numbers, which XLA compiles ~30-40% faster without them and runs as
# fast or faster. Measured on 2 cores, new processes: the ring of 3's 4096-B sweep (the
# lanes engine) compiles in 1.1-1.3 s instead of 1.8-2.1 s and runs warm in 0.07 s
# instead of 0.08 s; its bifurcation diagram 7.9 -> 5.4 s of XLA compilation; the shipped
# fit's likelihood runs ~20% faster. Results agree to rounding (sweep end states to
# 2e-15, diagrams to 1.3e-15, the fit's estimates within its own tolerance). CPU only;
# a user's own XLA_FLAGS setting of the option wins.
CPU_COMPILE_OPTIONS = {"xla_cpu_use_fusion_emitters": False}


def cpu_options_unless_set(options: dict) -> dict:
    """`options` on a CPU, less any the user's XLA_FLAGS sets; none on an accelerator."""
    if jax.default_backend() != "cpu":
        return {}
    user = os.environ.get("XLA_FLAGS", "")
    return {k: v for k, v in options.items() if k not in user}


def compile_options() -> dict:
    """The XLA options granjax compiles its programs with (`cpu_options_unless_set` of
    `CPU_COMPILE_OPTIONS`)."""
    return cpu_options_unless_set(CPU_COMPILE_OPTIONS)


def set_program_compiler(compiler: Callable | None) -> None:
    """Route every `compiled` function through `compiler(fn) -> callable` (None: filter_jit).

    Takes effect for programs not yet called; the command line sets it before any work.
    """
    global _COMPILER
    _COMPILER = compiler


def _inside_a_trace() -> bool:
    # jax's own test (what jax.jit asks before refusing options on a nested program). A
    # jax without it: the program without options, which is right everywhere.
    try:
        return not jax._src.core.trace_state_clean()
    except AttributeError:
        return True


def compiled(fn):
    """`eqx.filter_jit(fn)` with `compile_options()`, or the registered program compiler's
    version of `fn`."""
    state: dict = {}

    @functools.wraps(fn)
    def call(*args):
        compiler = _COMPILER
        key = id(compiler)
        if state.get("key") != key:
            state["key"] = key
            state["fn"] = eqx.filter_jit(fn, compiler_options=compile_options()) if compiler is None else compiler(fn)
        if compiler is None and _inside_a_trace():
            # Part of a caller's program, which its own compile options govern (XLA takes
            # options for top-level programs only).
            if "inner" not in state:
                state["inner"] = eqx.filter_jit(fn)
            return state["inner"](*args)
        return state["fn"](*args)

    call.__wrapped__ = fn
    return call
