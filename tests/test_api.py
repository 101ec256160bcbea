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
