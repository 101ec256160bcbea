import subprocess
import sys


def test_import_does_not_pull_matplotlib_or_enable_x64():
    code = (
        "import sys, jax; import granjax; "
        "assert 'matplotlib' not in sys.modules, 'matplotlib imported'; "
        "assert not jax.config.jax_enable_x64, 'x64 switched on by import'; "
        "m = None\n"
        "try:\n"
        "    granjax.EggersFlux()\n"
        "except TypeError as e:\n"
        "    assert 'jax_enable_x64' in str(e), e\n"
        "else:\n"
        "    raise SystemExit('float32 mode not refused')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr


def test_public_names_load_on_first_use():
    # `import granjax` loads no solver library; every public name then resolves to the
    # object of the module that defines it, and a misspelt one is an AttributeError.
    code = (
        "import sys, importlib, granjax\n"
        "heavy = [m for m in ('diffrax', 'optax', 'optimistix', 'scipy') if m in sys.modules]\n"
        "assert not heavy, heavy\n"
        "for name in granjax.__all__:\n"
        "    module = importlib.import_module('granjax.' + granjax._MODULE_OF[name])\n"
        "    assert getattr(granjax, name) is getattr(module, name), name\n"
        "assert 'sweep' in dir(granjax) and 'fit' in dir(granjax)\n"
        "try:\n"
        "    granjax.sweeep\n"
        "except AttributeError as e:\n"
        "    assert 'sweeep' in str(e)\n"
        "else:\n"
        "    raise SystemExit('misspelt name resolved')\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
