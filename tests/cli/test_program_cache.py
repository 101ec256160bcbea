"""The command line's program cache: serialised with jax.export, keyed on versions and
source, and a failing cache reported once while the work goes on."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax._cli import _program_cache as cache
from granjax._core import compiled


@compiled
def _double_flux(model, n, B):
    return {"out": model.flux(n, B, model.n_boxes) * 2.0}


MODEL = gj.GranularModel(gj.Topology.cyclic(3))
ARGS = (MODEL, jnp.array([0.5, 0.3, 0.2]), jnp.asarray(0.8))


@pytest.fixture
def fresh(monkeypatch):
    monkeypatch.setattr(cache, "_MEMORY", {})
    monkeypatch.setattr(cache, "_REPORTED", [])
    yield
    cache.disable()


def test_unusable_folder_is_reported_once_and_the_program_still_runs(fresh, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    cache.enable(str(blocker))  # "file/exported" cannot be made
    cache.enable(str(blocker))
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("granjax: program cache not used: cannot use")
    expected = 2.0 * MODEL.flux(ARGS[1], ARGS[2], 3)
    np.testing.assert_array_equal(_double_flux(*ARGS)["out"], expected)


def test_artifacts_are_jax_export_serialisations_and_a_corrupt_one_is_replaced(fresh, tmp_path, capsys):
    cache.enable(str(tmp_path))
    first = _double_flux(*ARGS)["out"]
    (artifact,) = (tmp_path / "exported").glob("*.bin")
    restored = jax.export.deserialize(bytearray(artifact.read_bytes()))  # jax's own format
    np.testing.assert_array_equal(restored.call(*[x for x in jax.tree_util.tree_leaves(ARGS)])["out"], first)
    artifact.write_bytes(b"garbage")
    cache._MEMORY.clear()
    again = _double_flux(*ARGS)["out"]
    np.testing.assert_array_equal(again, first)
    err = capsys.readouterr().err
    assert err.count("program cache not used") == 1 and "unreadable artifact" in err


def test_key_covers_library_versions(monkeypatch):
    from importlib import metadata

    cache._source_hash.cache_clear()
    base = cache._source_hash()

    real_version = metadata.version
    monkeypatch.setattr(metadata, "version", lambda d: "0.0.0-other" if d == "lineax" else real_version(d))
    cache._source_hash.cache_clear()
    assert cache._source_hash() != base
    monkeypatch.setattr(metadata, "version", real_version)
    cache._source_hash.cache_clear()
    assert cache._source_hash() == base


def test_compiler_options_reach_xla_for_loaded_programs(fresh, tmp_path):
    # An option XLA does not know is refused by XLA itself: proof that the options given to
    # `enable` are the ones the loaded program is compiled with.
    expected = np.asarray(2.0 * MODEL.flux(ARGS[1], ARGS[2], 3))
    cache.enable(str(tmp_path), compiler_options={"xla_no_such_option": False})
    with pytest.raises(Exception, match="xla_no_such_option"):
        _double_flux(*ARGS)
    cache.enable(str(tmp_path), compiler_options={"xla_cpu_use_fusion_emitters": False})
    np.testing.assert_array_equal(_double_flux(*ARGS)["out"], expected)
    cache.enable(str(tmp_path))  # the same artifact, XLA's defaults again
    np.testing.assert_array_equal(_double_flux(*ARGS)["out"], expected)
