"""Test configuration: float64 everywhere, a private certificate cache per session."""

import os
import tempfile

import jax

# Bounds are only certified in float64; the library refuses to run without it.
jax.config.update("jax_enable_x64", True)
# No silent promotion between dtypes: a float32 (or int) array mixed into float64
# arithmetic is an error here, so the library's own casts are explicit.
jax.config.update("jax_numpy_dtype_promotion", "strict")

# Never read or write the user's real certificate cache from the tests. Certificates
# solved during one session are shared by all tests of that session.
os.environ["MOMRISK_CACHE_DIR"] = tempfile.mkdtemp(prefix="momrisk-test-cache-")
