import os

import jax


jax.config.update("jax_enable_x64", True)

# The command line keeps a persistent compilation cache (~/.cache/granjax-xla); tests that
# call it in-process must not write there or share compiled state across tests: off unless
# a test sets GRANJAX_CACHE_DIR itself.
os.environ.setdefault("GRANJAX_CACHE_DIR", "")
