"""Figures and tables for people: trajectory plots now, the full report as later stages land."""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from .io import atomic_path
from .simulate import Trajectory


def plot_trajectories(trajectories: dict[str, Trajectory], path: str | Path,
                      title: str = "") -> None:
    """Egg mass, live flies and life stages over time, plus the climate, one colour per run."""
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    (ax_egg, ax_live), (ax_stage, ax_climate) = axes
    ax_light = ax_climate.twinx()
    for i, (name, traj) in enumerate(trajectories.items()):
        color = f"C{i}"
        days = traj.days
        ax_egg.plot(days, traj.egg_mass_mg, color=color, marker="o", ms=3,
                    label=f"{name}: {traj.egg_mass_mg_final:.1f} mg")
        ax_live.plot(days, traj.females_alive, color=color, label=f"{name} females")
        ax_live.plot(days, traj.males_alive, color=color, ls="--", label=f"{name} males")
        for state, ls in (("N_f_young", ":"), ("N_f_active", "-."), ("N_fert", "-")):
            ax_stage.plot(days, traj.state(state), color=color, ls=ls,
                          label=f"{name} {state}")
        steps = [*list(traj.schedule.temperature_c), traj.schedule.temperature_c[-1]]
        ax_climate.step(days, steps, where="post", color=color, label=f"{name} T")
        lights = [*list(traj.schedule.light_h), traj.schedule.light_h[-1]]
        ax_light.step(days, lights, where="post", color=color, ls="--", label=f"{name} light")
    ax_egg.set(ylabel="cumulative egg mass (mg)", title="Egg mass")
    ax_live.set(ylabel="live flies", title="Live flies (solid: females, dashed: males)")
    ax_stage.set(ylabel="females", xlabel="day",
                 title="Female stages (dotted young, dash-dot active, solid fertilised)")
    ax_climate.set(ylabel="temperature (C)", xlabel="day", ylim=(14, 41),
                   title="Climate (solid T, dashed light)")
    ax_light.set(ylabel="light (h/d)", ylim=(0, 25))
    for ax in (ax_egg, ax_live, ax_stage):
        ax.grid(alpha=0.3)
    ax_egg.legend(fontsize=8)
    ax_live.legend(fontsize=7)
    if title:
        fig.suptitle(title)
    _save(fig, path)


def _save(fig, path: str | Path) -> None:
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format=Path(path).suffix.lstrip(".") or "png")
    plt.close(fig)


def _grid(n: int, width: float = 4.0, height: float = 3.0):
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(width * cols, height * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.set_visible(False)
    return fig, axes.ravel()[:n]


def plot_census_fit(census, predictions, path: str | Path, title: str = "") -> None:
    """Data (points) and model (lines) per experiment: live flies left axis, eggs right."""
    fig, axes = _grid(len(census))
    for ax, exp, pred in zip(axes, census, predictions, strict=True):
        days = np.arange(exp.n_days + 1)
        egg_ax = ax.twinx()
        for k, (label, obs, color) in enumerate((("females", exp.females_alive, "C0"),
                                                 ("males", exp.males_alive, "C1"))):
            ax.plot(days, obs, "o", ms=3, color=color, label=f"{label} data")
            ax.plot(days, pred[:, k], "-", color=color, label=f"{label} model")
        egg_ax.plot(days, exp.egg_mass_mg, "s", ms=3, color="C2", label="egg data")
        egg_ax.plot(days, pred[:, 2], "-", color="C2", label="egg model")
        ax.set_title(exp.name, fontsize=8)
        ax.set_xlabel("day")
        ax.set_ylabel("live flies")
        egg_ax.set_ylabel("egg mass (mg)", color="C2")
    axes[0].legend(fontsize=6, loc="lower left")
    if title:
        fig.suptitle(title)
    _save(fig, path)


def plot_fit_residuals(census, predictions, path: str | Path) -> None:
    """Observed minus fitted, per experiment: counts (left) and egg mass (right axis)."""
    fig, axes = _grid(len(census), height=2.6)
    for ax, exp, pred in zip(axes, census, predictions, strict=True):
        days = np.arange(exp.n_days + 1)
        egg_ax = ax.twinx()
        ax.axhline(0, color="grey", lw=0.8)
        ax.plot(days, exp.females_alive - pred[:, 0], "o-", ms=3, color="C0", label="females")
        ax.plot(days, exp.males_alive - pred[:, 1], "o-", ms=3, color="C1", label="males")
        egg_ax.plot(days, exp.egg_mass_mg - pred[:, 2], "s--", ms=3, color="C2", label="eggs")
        ax.set_title(exp.name, fontsize=8)
        ax.set_ylabel("count residual")
        egg_ax.set_ylabel("egg residual (mg)", color="C2")
    axes[0].legend(fontsize=6)
    _save(fig, path)


def plot_curve_fit(fit, path: str | Path) -> None:
    """Response data and the fitted curve over the model's domain."""
    fig, ax = plt.subplots(figsize=(6, 4))
    data = fit.data
    grid = np.linspace(data.x.min(), data.x.max(), 200)
    ax.plot(data.x, data.response, "o", label="data")
    ax.plot(grid, fit.curve(grid), "-", label=f"fit (RMSE {fit.rmse:.3g})")
    ax.set(xlabel=data.variable, ylabel="response", title=type(fit.curve).__name__)
    ax.legend()
    ax.grid(alpha=0.3)
    _save(fig, path)
