import gc
import os

import jax
import pytest

from granjax._core import CPU_COMPILE_OPTIONS


jax.config.update("jax_enable_x64", True)

# The command line keeps a persistent compilation cache (~/.cache/granjax-xla); tests that
# call it in-process must not write there or share compiled state across tests: off unless
# a test sets GRANJAX_CACHE_DIR itself.
os.environ.setdefault("GRANJAX_CACHE_DIR", "")

# The suite is compile-bound: many tests and subprocesses compile the same programs (the
# shipped ring of 3's likelihood and its gradient, ~60 s of XLA each on 2 cores, in the
# fit, posterior, design and command-line tests). One persistent XLA cache for the whole
# run, shared by the xdist workers and the command-line subprocesses (through JAX's own
# JAX_COMPILATION_CACHE_DIR, which the command line leaves alone when GRANJAX_CACHE_DIR is
# ""), turns every repeat into a load. It is keyed on the compiled program, the XLA
# options and jax's version, so it cannot change a result. It sits in pytest's own cache
# folder (.pytest_cache/d/granjax-xla; `pytest --cache-clear` empties it);
# GRANJAX_TEST_XLA_CACHE="" switches it off, GRANJAX_TEST_XLA_CACHE=DIR moves it. The
# command line's own stores (its XLA cache in ~/.cache and its jax.export artifacts) stay
# off, as above; `count_compiles` counts a load from this cache as a compile.
XLA_CACHE_SETTING = "GRANJAX_TEST_XLA_CACHE"

# The tests' own jax.jit programs compiled with the options granjax compiles its programs
# with (`granjax._core.CPU_COMPILE_OPTIONS`: XLA's CPU fusion emitters off, 30-40% less
# compile time for these loops of small operations, results equal to rounding). Set
# through XLA_FLAGS before the first computation (which reads it; importing granjax
# computes nothing), so the subprocesses have them too; a user's own setting of an option
# wins, as in `granjax._core.compile_options`.
_user_flags = os.environ.get("XLA_FLAGS", "")
_granjax_flags = [f"--{name}={str(value).lower() if isinstance(value, bool) else value}"
                  for name, value in CPU_COMPILE_OPTIONS.items() if name not in _user_flags]
if _granjax_flags:
    os.environ["XLA_FLAGS"] = " ".join([_user_flags, *_granjax_flags]).strip()

# Programs that compile in under a second are cheaper to compile than to store (JAX's own
# default, stated once for this process and the subprocesses).
MIN_CACHED_COMPILE_SECONDS = 1.0


def pytest_configure(config):
    path = os.environ.get(XLA_CACHE_SETTING)
    if path is None:
        cache = getattr(config, "cache", None)  # None under -p no:cacheprovider: no cache
        path = str(cache.mkdir("granjax-xla")) if cache is not None else ""
    if not path:
        return
    os.makedirs(path, exist_ok=True)
    # The subprocesses' (through JAX's own environment settings) and this process's.
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = str(MIN_CACHED_COMPILE_SECONDS)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_CACHED_COMPILE_SECONDS)


# Each program XLA compiles for the CPU holds about three memory maps until JAX's caches
# drop it; a pytest worker that compiles for half an hour (the slow suite) reached 25,000
# maps in 4 minutes and has died twice inside XLA's compiler (a segmentation fault; the
# kernel's limit, vm.max_map_count, is 65,530). Past a budget of maps, the caches are
# cleared after the test: the default suite never gets there, so it compiles nothing
# twice.
MAP_BUDGET = 30_000


def _memory_maps() -> int:
    try:
        with open("/proc/self/maps") as maps:
            return sum(1 for _ in maps)
    except OSError:  # not Linux: no such limit to keep under
        return 0


@pytest.fixture(autouse=True)
def _release_compiled_programs():
    yield
    if _memory_maps() > MAP_BUDGET:
        jax.clear_caches()
        gc.collect()


@pytest.fixture
def count_compiles():
    """`count_compiles(fn)`: how many programs XLA compiles or loads from the persistent
    cache while `fn()` runs (JAX's own events), for tests that a repeated call reuses its
    program."""

    def count(fn):
        events = []

        def listener(event, duration, **kwargs):
            if event == "/jax/core/compile/backend_compile_duration":
                events.append(duration)

        def cache_hit_listener(event, **kwargs):
            # A program the suite's persistent cache supplied is still a program built.
            if event == "/jax/compilation_cache/cache_hits":
                events.append(0.0)

        jax.monitoring.register_event_duration_secs_listener(listener)
        jax.monitoring.register_event_listener(cache_hit_listener)
        try:
            fn()
        finally:
            jax.monitoring.unregister_event_duration_listener(listener)
            jax.monitoring.unregister_event_listener(cache_hit_listener)
        return len(events)

    return count


# The slow suite's scheduling: `.ci/run` hands whole files to its two workers
# (`--dist loadfile`, so that a file's tests share their compiled programs and
# module fixtures) in the order collected (`--no-loadscope-reorder`); xdist's own order,
# most tests first, left the one 5-minute test of tests/cli/test_cli_fit_geometry.py to
# start last, alone on one worker. Longest files first instead: each file weighs the sum
# of its tests' `slow(seconds=...)` (measured on 2 cores with both workers busy; a slow
# test without it counts 20 s, any other test 1 s).
UNHINTED_SLOW_SECONDS = 20.0


def _expected_seconds(item) -> float:
    marker = item.get_closest_marker("slow")
    if marker is None:
        return 1.0
    return float(marker.kwargs.get("seconds", UNHINTED_SLOW_SECONDS))


def pytest_collection_modifyitems(config, items):
    weight: dict = {}
    for item in items:
        weight[item.path] = weight.get(item.path, 0.0) + _expected_seconds(item)
    # (list.sort is stable: a file's tests keep their order; the path keeps equal-weight
    # files apart.)
    items.sort(key=lambda item: (-weight[item.path], str(item.path)))
