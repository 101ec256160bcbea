"""`compiled`: granjax's programs are compiled with `compile_options()`."""

import jax.numpy as jnp
import numpy as np
import pytest

from granjax._core import _programs, compile_options, compiled


def test_the_options_reach_xla(monkeypatch):
    # An option XLA does not know is refused by XLA itself: proof that `compiled` hands
    # its options to the compiler (and, with them gone, the same function compiles).
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr(_programs, "CPU_COMPILE_OPTIONS", {"xla_no_such_option_granjax": True})

    @compiled
    def twice(x):
        return 2 * x

    with pytest.raises(Exception, match="xla_no_such_option_granjax"):
        twice(jnp.arange(3.0))
    monkeypatch.setattr(_programs, "CPU_COMPILE_OPTIONS", {"xla_cpu_use_fusion_emitters": False})

    @compiled
    def thrice(x):
        return 3 * x

    np.testing.assert_array_equal(thrice(jnp.arange(3.0)), [0.0, 3.0, 6.0])


def test_a_users_xla_flags_win(monkeypatch):
    # (The command line hands the same options to the programs it loads from its cache.)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=true")
    assert compile_options() == {}
    monkeypatch.delenv("XLA_FLAGS")
    assert compile_options() == _programs.CPU_COMPILE_OPTIONS == {"xla_cpu_use_fusion_emitters": False}
