"""Figures and tables for people: trajectory plots now, the full report as later stages land."""

from __future__ import annotations

from pathlib import Path

import matplotlib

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
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format=Path(path).suffix.lstrip(".") or "png")
    plt.close(fig)
