"""Pictures of the closed loop: one episode, its animation, and the certified risk against the empirical."""

from __future__ import annotations

import pathlib

import matplotlib.pyplot as plt
import numpy as np
import scipy.stats
from matplotlib.animation import FuncAnimation, PillowWriter

from .scenario import Scenario


def _shape(ax, scenario: Scenario, centre, level, **kw):
    # The true set at the episode's level, as a filled contour of its polynomial.
    xs = np.linspace(-1.5, 1.5, 161)
    g1, g2 = np.meshgrid(xs, xs)
    c = scenario.obstacle.constraints[0]
    values = np.asarray(c.polynomial.evaluate({"x1": g1, "x2": g2, "e": level}))
    return ax.contourf(g1 + centre[0], g2 + centre[1], (values <= c.upper).astype(float), levels=[0.5, 1.5], **kw)


def _frame(ax, scenario: Scenario, record, i: int, level: float):
    ax.clear()
    ax.set_aspect("equal")
    ax.set_xlim(-0.5, 11.0)
    ax.set_ylim(-3.0, 3.5)
    robot, obstacle = record.robot[:, :2], record.obstacle[:, :2]
    _shape(ax, scenario, obstacle[i], level, colors=["tab:red"], alpha=0.5)
    est, std = record.obstacle_estimate[i], record.obstacle_std[i]
    ax.add_patch(plt.Circle(est, 2.0 * std, fill=False, ls="--", color="tab:red", label="estimate ±2σ"))
    ax.plot(*robot[: i + 1].T, "-", color="tab:blue", label="robot")
    ax.plot(*record.horizon[i].T, ".", color="tab:green", ms=3, label="horizon")
    ax.plot(*obstacle[: i + 1].T, ":", color="tab:red", lw=1)
    ax.plot(*scenario.goal, "k*", ms=10)
    ax.set_title(f"t = {i * scenario.dt:.2f} s, certified step risk ≤ {record.risk[i]:.1e}")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(loc="upper left", fontsize=7)


def _finish(fig, path: pathlib.Path | None):
    # Saved and closed (the study), or returned to be shown (the notebook).
    fig.tight_layout()
    if path is None:
        return fig
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return None


def episode_figure(scenario: Scenario, record, level: float, path: pathlib.Path | None = None,
                   steps=(4, 12, 20, 28)):
    """The paths, the obstacle's estimate (2σ circle) and the planned horizon at a few steps.

    Saved to `path`, or (`path=None`) returned as a figure.
    """
    fig, axes = plt.subplots(1, len(steps), figsize=(4.2 * len(steps), 3.2))
    for ax, i in zip(axes, steps):
        _frame(ax, scenario, record, min(i, len(record.risk) - 1), level)
    return _finish(fig, path)


def episode_gif(scenario: Scenario, record, level: float, path: pathlib.Path, fps: int = 8) -> None:
    """The episode, one frame per control step."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    anim = FuncAnimation(fig, lambda i: _frame(ax, scenario, record, i, level), frames=len(record.risk))
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)


def risk_figure(scenario: Scenario, records: dict, path: pathlib.Path | None = None):
    """The risk of the steps taken against the closed loop's collisions.

    Left, per step: the mean over episodes of the step's upper bound (an estimate for
    `sampled`) and the fraction of episodes colliding at that step. Right, up to each
    time: the mean of the bounds summed (which bounds the probability of a collision so
    far) and the fraction of episodes that have collided, with its exact 95 % upper limit.
    Saved to `path`, or (`path=None`) returned as a figure.
    """
    fig, (ax, cum) = plt.subplots(1, 2, figsize=(11.0, 3.6))
    t = scenario.dt * np.arange(1, scenario.steps + 1)
    for (name, rec), colour in zip(records.items(), ("tab:blue", "tab:orange", "tab:green")):
        n = rec.collision.shape[0]
        ax.semilogy(t, np.nanmean(rec.risk, axis=0), "-", color=colour, label=f"{name}: mean risk of the step taken")
        rate = rec.collision.mean(axis=0)
        ax.semilogy(t, np.where(rate > 0, rate, np.nan), "o", color=colour, ms=3,
                    label=f"{name}: collisions at the step (n = {n})")
        cum.semilogy(t, np.cumsum(np.nanmean(rec.risk, axis=0)), "-", color=colour, label=f"{name}: summed risk")
        hits = np.cumsum(rec.collision, axis=1).astype(bool).sum(axis=0)
        upper = scipy.stats.beta.ppf(0.975, hits + 1, n - hits)  # Clopper-Pearson
        cum.semilogy(t, upper, ":", color=colour, label=f"{name}: collided so far, 95 % upper limit")
        cum.semilogy(t, np.where(hits > 0, hits / n, np.nan), "o", color=colour, ms=3)
    ax.axhline(scenario.step_risk, color="k", ls="--", lw=1, label="per-step limit")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("risk of the step")
    ax.legend(fontsize=7)
    cum.set_xlabel("time (s)")
    cum.set_ylabel("probability of a collision so far")
    cum.legend(fontsize=7)
    return _finish(fig, path)
