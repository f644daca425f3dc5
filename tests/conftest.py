"""Test configuration: float64 everywhere, a private certificate cache per session."""

import os
import tempfile

import jax

# Bounds are only certified in float64; the library refuses to run without it.
jax.config.update("jax_enable_x64", True)

# Never read or write the user's real certificate cache from the tests. Certificates
# solved during one session are shared by all tests of that session.
os.environ["MOMRISK_CACHE_DIR"] = tempfile.mkdtemp(prefix="momrisk-test-cache-")
