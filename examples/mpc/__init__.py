"""Closed-loop receding-horizon planning with certified risk (`python -m examples.mpc --out DIR`)."""
