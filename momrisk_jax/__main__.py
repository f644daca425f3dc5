"""`python -m momrisk_jax`: the `momrisk` command line."""

import sys

from ._cli import main

sys.exit(main())
