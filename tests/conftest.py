import gc
import os

import jax
import pytest


jax.config.update("jax_enable_x64", True)

# The command line keeps a persistent compilation cache (~/.cache/granjax-xla); tests that
# call it in-process must not write there or share compiled state across tests: off unless
# a test sets GRANJAX_CACHE_DIR itself.
os.environ.setdefault("GRANJAX_CACHE_DIR", "")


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
    """`count_compiles(fn)`: how many programs XLA compiles while `fn()` runs (JAX's own
    compile event), for tests that a repeated call reuses its program."""

    def count(fn):
        events = []

        def listener(event, duration, **kwargs):
            if event == "/jax/core/compile/backend_compile_duration":
                events.append(duration)

        jax.monitoring.register_event_duration_secs_listener(listener)
        try:
            fn()
        finally:
            jax.monitoring.unregister_event_duration_listener(listener)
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
