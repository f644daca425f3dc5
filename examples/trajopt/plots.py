"""Figures: the scenario with every method's path, and the per-step risk of the momrisk plan."""

from __future__ import annotations

from collections.abc import Mapping

import jax
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Ellipse

from .scenario import STATE, Obstacle, Scenario

_COLOURS = {"warm start": "0.55", "momrisk": "C0", "cantelli": "C1", "sampled": "C2"}


def _margin(obstacle: Obstacle, x1, x2, params: Mapping[str, float]) -> np.ndarray:
    """> 0 inside the unsafe set, < 0 outside: its zero contour is the obstacle's boundary."""
    values = {STATE[0]: x1, STATE[1]: x2, **params}
    sides = []
    for c in obstacle.constraints:
        f = np.asarray(c.polynomial.evaluate(values))
        sides += [f - c.lower, c.upper - f]
    return np.min(sides, axis=0)


def _draw_obstacle(ax, obstacle: Obstacle, centre, samples: Mapping[str, np.ndarray], colour, alpha=1.0):
    lo, hi = obstacle.hull
    g1, g2 = np.meshgrid(np.linspace(lo[0], hi[0], 200), np.linspace(lo[1], hi[1], 200))
    for i in range(len(next(iter(samples.values())))):
        m = _margin(obstacle, g1, g2, {v: s[i] for v, s in samples.items()})
        ax.contour(g1 + centre[0], g2 + centre[1], m, levels=[0.0], colors=[colour], linewidths=0.8, alpha=alpha)


def _ellipse(ax, centre, cov, sigmas: float, colour):
    vals, vecs = np.linalg.eigh(cov)
    angle = np.degrees(np.arctan2(vecs[1, 1], vecs[0, 1]))
    w, h = 2.0 * sigmas * np.sqrt(vals[::-1])
    ax.add_patch(Ellipse(centre, w, h, angle=angle, fill=False, color=colour, lw=0.7, alpha=0.8))


def scenario_figure(
    scenario: Scenario,
    paths: Mapping[str, np.ndarray],
    path: str,
    *,
    n_shapes: int = 6,
    ellipse_sigmas: float = 3.0,
    seed: int = 0,
) -> None:
    """Obstacles for several sampled parameters, the paths, and uncertainty ellipses.

    The moving obstacle is drawn at the times the momrisk plan passes it (its track
    dashed); the ellipses are `ellipse_sigmas`-sigma ellipses of the position error
    along the momrisk path.

    **Arguments:**

    - `scenario`: the scenario.
    - `paths`: `{method: positions (T + 1, 2)}`.
    - `path`: the PNG file to write.
    - `n_shapes`: sampled parameter values per obstacle.
    - `ellipse_sigmas`: size of the drawn ellipses.
    - `seed`: for the parameter samples.
    """
    fig, ax = plt.subplots(figsize=(11, 5.2))
    key = jax.random.key(seed)
    times = scenario.times
    main = paths.get("momrisk", next(iter(paths.values())))
    for j, o in enumerate(scenario.obstacles):
        samples = {
            v: np.asarray(d.sample(jax.random.fold_in(key, 10 * j + i), (n_shapes,)))
            for i, (v, d) in enumerate(o.parameters.items())
        }
        if not np.any(o.velocity):
            _draw_obstacle(ax, o, o.start, samples, "k")
            continue
        track = o.reference(times)
        ax.plot(track[:, 0], track[:, 1], "k--", lw=0.6)
        # When the plan is closest to the moving obstacle, and a little before and after.
        closest = int(np.argmin(np.linalg.norm(main - track, axis=1)))
        step = max(1, round(1.0 / scenario.dt))  # one second apart
        for t in (closest - step, closest, closest + step):
            t = int(np.clip(t, 0, scenario.steps))
            # Every sampled offset at the closest approach; one, fainter, a second before and after.
            shown = samples if t == closest else {v: s[:1] for v, s in samples.items()}
            alpha = 1.0 if t == closest else 0.4
            _draw_obstacle(ax, o, track[t], shown, "C3", alpha)
            ax.annotate(f"t={times[t]:.1f}s", track[t] + [o.hull[1, 0] + 0.1, 0.0], fontsize=7, color="C3",
                        alpha=alpha)
            ax.plot(*main[t], "o", color="C3", ms=4, alpha=alpha)
    for name, p in paths.items():
        warm = name == "warm start"
        ax.plot(p[:, 0], p[:, 1], color=_COLOURS.get(name), lw=1.0 if warm else 1.8, ls=":" if warm else "-",
                marker=None if warm else ".", ms=3, label=name)
    covs = scenario.position_covariances()
    for t in range(0, scenario.steps + 1, max(1, scenario.steps // 10)):
        _ellipse(ax, main[t], covs[t], ellipse_sigmas, _COLOURS["momrisk"])
    ax.plot(*scenario.start, "ks", ms=6)
    ax.plot(*scenario.goal, "k*", ms=10)
    ax.set_aspect("equal")
    ax.set_xlabel("$p_1$")
    ax.set_ylabel("$p_2$")
    ax.set_title(
        f"Obstacle boundaries for {n_shapes} sampled parameters each; "
        f"{ellipse_sigmas:g}-sigma ellipses along the momrisk path"
    )
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def risk_figure(scenario: Scenario, panels: Mapping[str, Mapping[str, list]], path: str) -> None:
    """Per-step momrisk bounds (union over obstacles) against the Monte Carlo estimate.

    **Arguments:**

    - `scenario`: the scenario (for the times and the per-step budget).
    - `panels`: `{title: per_step}` with `per_step` holding `(T + 1,)` lists `lower`,
        `upper`, `mc` and `mc_stderr` (as in `summary.json`).
    - `path`: the PNG file to write.
    """
    t = scenario.times
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4), sharey=True, squeeze=False)
    for ax, (title, data) in zip(axes[0], panels.items()):
        lower, upper = np.maximum(data["lower"], 1e-9), np.asarray(data["upper"])
        mc, stderr = np.asarray(data["mc"]), np.asarray(data["mc_stderr"])
        ax.fill_between(t, lower, upper, color="C0", alpha=0.2, label="momrisk [lower, upper]")
        ax.semilogy(t, upper, "C0-", lw=1.5)
        seen = mc > 0
        ax.errorbar(t[seen], mc[seen], yerr=2 * stderr[seen], fmt="k.", ms=4, lw=0.8,
                    label="Monte Carlo +- 2 stderr (steps with no hit not drawn)")
        ax.axhline(scenario.step_delta, color="C3", lw=0.8, ls=":", label=r"per-step budget $\Delta_t$")
        ax.set_ylim(1e-7, 1.0)
        ax.set_xlabel("time (s)")
        ax.set_title(title)
    axes[0, 0].set_ylabel("P(collision at step t)")
    axes[0, 0].legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
