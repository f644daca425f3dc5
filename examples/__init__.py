"""Worked examples built on momrisk-jax (not part of the installed package)."""
