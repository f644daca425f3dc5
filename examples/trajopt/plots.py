"""Figures: the scenario with every method's path, and the per-step risk of the momrisk plan."""

from __future__ import annotations

from collections.abc import Mapping

import jax
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Ellipse

from momrisk_jax.advanced import gaussian_tail_mass

from .scenario import STATE, Obstacle, Scenario

_COLOURS = {"warm start": "0.55", "momrisk": "C0", "cantelli": "C1", "sampled": "C2"}
# One colour per obstacle, none of them a path's.
_OBSTACLE_COLOURS = ("k", "C4", "C3")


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
    along the momrisk path. A second legend, outside the axes, says what each
    obstacle is and what is uncertain about it, and what the ellipses, the times
    and the markers are.

    **Arguments:**

    - `scenario`: the scenario.
    - `paths`: `{method: positions (T + 1, 2)}`.
    - `path`: the PNG file to write.
    - `n_shapes`: sampled parameter values per obstacle.
    - `ellipse_sigmas`: size of the drawn ellipses.
    - `seed`: for the parameter samples.
    """
    fig, ax = plt.subplots(figsize=(12, 5.2))
    key = jax.random.key(seed)
    times = scenario.times
    main = paths.get("momrisk", next(iter(paths.values())))
    keys = []  # the second legend: what the obstacles, ellipses and markers are
    for j, o in enumerate(scenario.obstacles):
        colour = _OBSTACLE_COLOURS[j % len(_OBSTACLE_COLOURS)]
        samples = {
            v: np.asarray(d.sample(jax.random.fold_in(key, 10 * j + i), (n_shapes,)))
            for i, (v, d) in enumerate(o.parameters.items())
        }
        names = ", ".join(o.parameters)
        label = f"{o.name}:\n  boundary for {n_shapes} sampled values of {names}"
        if not np.any(o.velocity):
            _draw_obstacle(ax, o, o.start, samples, colour)
            keys.append(Line2D([], [], color=colour, lw=0.8, label=label))
            continue
        track = o.reference(times)
        ax.plot(track[:, 0], track[:, 1], "--", color=colour, lw=0.6)
        # When the plan is closest to the moving obstacle, and a little before and after.
        closest = int(np.argmin(np.linalg.norm(main - track, axis=1)))
        step = max(1, round(1.0 / scenario.dt))  # one second apart
        shown_times = []
        for t in (closest - step, closest, closest + step):
            t = int(np.clip(t, 0, scenario.steps))
            shown_times.append(times[t])
            # Every sampled offset at the closest approach; one, fainter, a second before and after.
            shown = samples if t == closest else {v: s[:1] for v, s in samples.items()}
            alpha = 1.0 if t == closest else 0.4
            _draw_obstacle(ax, o, track[t], shown, colour, alpha)
            ax.annotate(f"t={times[t]:.1f}s", track[t] + [o.hull[1, 0] + 0.1, 0.0], fontsize=7, color=colour,
                        alpha=alpha)
            ax.plot(*main[t], "o", color=colour, ms=4, alpha=alpha)
        speed = float(np.linalg.norm(o.velocity))
        keys += [
            Line2D([], [], color=colour, lw=0.8,
                   label=f"{o.name}, {speed:g} m/s\n  along the dashed track: at t={times[closest]:.1f}s, boundary\n"
                   f"  for {n_shapes} sampled values of {names};\n  faint: one value, 1 s before and after"),
            Line2D([], [], color=colour, marker="o", ls="none", ms=4,
                   label="momrisk position at those times\n  (t=" + ", ".join(f"{t:.1f}" for t in shown_times) + " s)"),
        ]
    for name, p in paths.items():
        warm = name == "warm start"
        ax.plot(p[:, 0], p[:, 1], color=_COLOURS.get(name), lw=1.0 if warm else 1.8, ls=":" if warm else "-",
                marker=None if warm else ".", ms=3, label=f"{name} path" + (" (risk-unaware)" if warm else ""))
    covs = scenario.position_covariances()
    every = max(1, scenario.steps // 10)
    for t in range(0, scenario.steps + 1, every):
        _ellipse(ax, main[t], covs[t], ellipse_sigmas, _COLOURS["momrisk"])
    ax.plot(*scenario.start, "ks", ms=6)
    ax.plot(*scenario.goal, "k*", ms=10)
    keys += [
        Ellipse((0, 0), 1, 1, fill=False, color=_COLOURS["momrisk"], lw=0.7,
                label=f"{ellipse_sigmas:g}-sigma ellipse of the position\n  belief on the momrisk path, every {every * scenario.dt:g} s"),
        Line2D([], [], color="k", marker="s", ls="none", ms=6, label=f"start {tuple(scenario.start.tolist())}, at rest"),
        Line2D([], [], color="k", marker="*", ls="none", ms=10, label=f"goal {tuple(scenario.goal.tolist())}, at rest"),
    ]
    ax.set_aspect("equal")
    ax.set_xlabel("$p_1$ (m)")
    ax.set_ylabel("$p_2$ (m)")
    ax.set_title(f"Planned paths among three uncertain obstacles ({scenario.steps} steps over {times[-1]:g} s)")
    paths_legend = ax.legend(loc="lower left", fontsize=8, title="paths", title_fontsize=8)
    ax.add_artist(paths_legend)
    ax.legend(handles=keys, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7.5, borderaxespad=0.0,
              labelspacing=0.9, title="obstacles and markers", title_fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)


def risk_floor(scenario: Scenario) -> float:
    """The upper bound far from every obstacle: the Gaussian tail mass, once per obstacle.

    Each model truncates each standardised noise component at $\\pm k$ and adds the
    mass beyond, `gaussian_tail_mass([k, k])`, to its upper bound; the union over the
    obstacles sums them (Boole), so no step's bound is below this.
    """
    return len(scenario.obstacles) * float(gaussian_tail_mass([scenario.sigmas] * 2))


def risk_figure(
    scenario: Scenario, panels: Mapping[str, Mapping[str, list]], path: str, *, mc_samples: int | None = None
) -> None:
    """Per-step momrisk bounds (union over obstacles) against the Monte Carlo estimate.

    On the log axis a lower bound of 0 has no place: the lower bound is drawn as a
    dashed line where it is positive, and its zero steps as markers on the bottom
    edge. The upper bound's floor (`risk_floor`) is a labelled line. Steps where
    Monte Carlo saw no collision get a marker at its 95 % upper limit
    $1 - 0.05^{1/N}$ (given `mc_samples`).

    **Arguments:**

    - `scenario`: the scenario (for the times, the per-step budget and the floor).
    - `panels`: `{title: per_step}` with `per_step` holding `(T + 1,)` lists `lower`,
        `upper`, `mc` and `mc_stderr` (as in `summary.json`).
    - `path`: the PNG file to write.
    - `mc_samples`: Monte Carlo runs per plan, for the no-hit markers (none drawn if `None`).
    """
    t = scenario.times
    bottom = 1e-7
    floor = risk_floor(scenario)
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 5.0), sharey=True, squeeze=False)
    for ax, (title, data) in zip(axes[0], panels.items()):
        lower, upper = np.asarray(data["lower"]), np.asarray(data["upper"])
        mc, stderr = np.asarray(data["mc"]), np.asarray(data["mc_stderr"])
        ax.fill_between(t, np.maximum(lower, bottom), upper, color="C0", alpha=0.2,
                        label="certified interval [lower, upper]")
        ax.semilogy(t, upper, "C0-", lw=1.5, label="momrisk upper bound")
        positive = lower > 0
        if positive.any():
            ax.semilogy(t, np.where(positive, lower, np.nan), "C0--", lw=1.2, label="momrisk lower bound")
        ax.plot(t[~positive], np.full((~positive).sum(), bottom), "v", color="C0", ms=4, clip_on=False,
                label="lower bound = 0 (drawn on the bottom edge)")
        ax.axhline(floor, color="0.3", lw=0.8, ls="-.",
                   label=f"floor {floor:.2g} = {len(scenario.obstacles)} x Gaussian tail beyond $\\pm{scenario.sigmas:g}\\sigma$")
        seen = mc > 0
        ax.errorbar(t[seen], mc[seen], yerr=2 * stderr[seen], fmt="k.", ms=4, lw=0.8,
                    label="Monte Carlo $\\pm$ 2 stderr")
        if mc_samples:
            limit = 1.0 - 0.05 ** (1.0 / mc_samples)
            ax.plot(t[~seen], np.full((~seen).sum(), limit), ls="none", marker="$\\downarrow$", color="0.45", ms=7,
                    label=f"Monte Carlo saw no hit in {mc_samples:,} runs: truth below {limit:.1g} (95 %)")
        ax.axhline(scenario.step_delta, color="C3", lw=0.8, ls=":",
                   label=f"per-step budget $\\Delta_t$ = {scenario.step_delta:g}")
        ax.set_ylim(bottom, 1.0)
        ax.set_xlabel("time t (s)")
        ax.set_title(title)
    axes[0, 0].set_ylabel("P(collision at step t), any obstacle")
    # One legend for both panels (a panel may lack an entry, e.g. no Monte Carlo hit at all).
    entries = {}
    for ax in axes[0]:
        entries.update(zip(*reversed(ax.get_legend_handles_labels())))
    fig.legend(entries.values(), entries.keys(), loc="lower center", bbox_to_anchor=(0.5, 0.045), ncol=4, fontsize=7.5, frameon=False)
    k = f"{scenario.sigmas:g}"
    fig.suptitle(
        "Per-step collision risk: momrisk's certified bounds (union over obstacles) against Monte Carlo",
        fontsize=11,
    )
    fig.text(
        0.5, 0.01,
        f"Floor: each obstacle's model truncates each noise component at $\\pm{k}\\sigma$ and adds the Gaussian mass "
        f"beyond ({floor / len(scenario.obstacles):.2g}) to its upper bound, so summed over the "
        f"{len(scenario.obstacles)} obstacles no step's bound is below {floor:.2g}.",
        ha="center", va="bottom", fontsize=8,
    )
    fig.tight_layout(rect=(0, 0.16, 1, 1))
    fig.savefig(path, dpi=130)
    plt.close(fig)
