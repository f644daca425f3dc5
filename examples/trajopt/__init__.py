"""Chance-constrained trajectory optimisation with momrisk-jax bounds: `python -m examples.trajopt --out DIR`."""
