"""`python -m examples.trajopt --out DIR [--quick | --full]`: run the trajectory-optimisation example.

By default a small instance that shows the whole method (two static obstacles, 12 steps,
degree 12: the tests' instance); `--quick` three obstacles at degree 20, `--full` the
study's size (degree 30, 40 steps). Measured 2026-12-24 on 2 cores, into an empty cache:
41 s, 63 s and 78 s. Every instance's certificates are in the shipped pack: nothing is fitted,
and the time is the optimiser's and the Monte Carlo's.
"""

import jax

# Certified bounds are float64 only; this is a program, so it sets the flag itself,
# before anything creates an array.
jax.config.update("jax_enable_x64", True)

import argparse  # noqa: E402
import dataclasses  # noqa: E402

from .experiment import Config, run  # noqa: E402


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m examples.trajopt", description=__doc__)
    parser.add_argument("--out", default="trajopt_out", help="output directory (default: trajopt_out)")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="three obstacles, 20 steps, degree 20 (about 1 min)")
    size.add_argument("--full", action="store_true", help="the study's size: 40 steps, degree 30 (about 80 s)")
    size.add_argument(
        "--tiny", action="store_true", help="the default: two static obstacles, 12 steps, degree 12 (about 40 s)"
    )
    parser.add_argument("--mc-samples", type=int, help="Monte Carlo runs per trajectory (default 100000)")
    parser.add_argument("--degree", type=int, help="certificate degree (default 12; 20 with --quick, 30 with --full)")
    parser.add_argument("--method", choices=("default", "canonical", "fitted", "paper"),
                        help="momrisk's certificates (default: the library's, shipped canonical ones at degrees 12-40)")
    parser.add_argument("--delta", type=float, help="total risk budget Delta (default 0.05; per step 0.4 Delta)")
    parser.add_argument("--model", choices=("local", "tiled"), help="momrisk's models: LocalModel (default) or TiledModel")
    parser.add_argument("--grid", type=int, help="the LocalModels' grid of intervals of [-1, 1] (default 64, the shipped pack's)")
    parser.add_argument("--trust", type=float, help="momrisk's initial trust radius in standard deviations (default 1)")
    parser.add_argument("--no-trust", action="store_true", help="momrisk with plain SLSQP (and its retries), no trust region")
    parser.add_argument("--no-local-support", action="store_true", help="momrisk's tiled models without local support (with --model tiled)")
    parser.add_argument("--momrisk-start", choices=("warm", "cantelli"), help="momrisk's SLSQP start (default cantelli)")
    args = parser.parse_args(argv)
    config = Config.full() if args.full else Config.quick() if args.quick else Config.tiny()
    overrides = {
        "mc_samples": args.mc_samples,
        "degree": args.degree,
        "method": args.method,
        "delta": args.delta,
        "local_support": False if args.no_local_support else None,
        "momrisk_start": args.momrisk_start,
        "model": args.model,
        "trust": args.trust,
        "grid": args.grid,
    }
    config = dataclasses.replace(config, **{k: v for k, v in overrides.items() if v is not None})
    if args.no_trust:
        config = dataclasses.replace(config, trust=None)
    run(config, args.out)


if __name__ == "__main__":
    main()
