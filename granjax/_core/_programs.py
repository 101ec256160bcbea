"""`compiled`: the decorator for granjax's stand-alone compiled programs.

A decorated function is `equinox.filter_jit` of itself: plain JAX, no disk, no state. A
front end may route these programs through its own compiler once, before any of them runs
(`set_program_compiler`): the command line stores them as `jax.export` artifacts so that a
new process neither traces nor compiles them again (see `granjax._cli`). The numerics do
not know whether or how that happens; a library user never meets it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import equinox as eqx


_COMPILER: Callable | None = None


def set_program_compiler(compiler: Callable | None) -> None:
    """Route every `compiled` function through `compiler(fn) -> callable` (None: filter_jit).

    Takes effect for programs not yet called; the command line sets it before any work.
    """
    global _COMPILER
    _COMPILER = compiler


def compiled(fn):
    """`eqx.filter_jit(fn)`, or the registered program compiler's version of `fn`."""
    state: dict = {}

    @functools.wraps(fn)
    def call(*args):
        compiler = _COMPILER
        key = id(compiler)
        if state.get("key") != key:
            state["key"] = key
            state["fn"] = eqx.filter_jit(fn) if compiler is None else compiler(fn)
        return state["fn"](*args)

    call.__wrapped__ = fn
    return call
