"""Figures: every plot of the CLI, the artefacts and the report (matplotlib, Agg backend).

Each ``plot_*`` takes the data and a target, a path or a binary stream; :func:`png` renders
a plot into PNG bytes, which is how artefacts carry their figures.
"""

from __future__ import annotations

import io
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from ..core.io import atomic_path
from ..decisions.design import DesignSummary
from ..decisions.plansummary import CycleRow
from ..model.observation import cell_quantiles
from ..model.simulate import Trajectory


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


def _save(fig, path) -> None:
    """Write ``fig`` to a path (atomically) or a binary stream, then close it."""
    fig.tight_layout()
    try:
        if hasattr(path, "write"):
            fig.savefig(path, dpi=120, format="png", metadata={"Software": None})
            return
        with atomic_path(path) as tmp:
            fig.savefig(tmp, dpi=120, format=Path(path).suffix.lstrip(".") or "png",
                        metadata={"Software": None})
    finally:
        plt.close(fig)


def png(plot, *args, **kwargs) -> bytes:
    """PNG bytes of ``plot(*args, target, **kwargs)`` (same data, same bytes)."""
    buffer = io.BytesIO()
    plot(*args, buffer, **kwargs)
    return buffer.getvalue()


def show(plot, *args, **kwargs) -> None:
    """Show ``plot(*args, target, **kwargs)`` inline in a notebook (the same PNG bytes the
    artefacts and the report carry), a matplotlib figure or an artefact's PNG bytes."""
    from IPython.display import Image, display

    if isinstance(plot, bytes):
        display(Image(plot))
        return
    if isinstance(plot, plt.Figure):
        buffer = io.BytesIO()
        _save(plot, buffer)
        display(Image(buffer.getvalue()))
        return
    display(Image(png(plot, *args, **kwargs)))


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


# -- calibration -----------------------------------------------------------------------------


def plot_rank(idata, names, path: str | Path) -> None:
    """Trace and rank plots (ArviZ): well-mixed chains give flat, overlapping rank bars."""
    import arviz as az

    axes = az.plot_trace(idata, var_names=list(names), kind="rank_bars", compact=False,
                         figsize=(11, 1.6 * len(names)))
    _save(np.asarray(axes).ravel()[0].figure, path)


def most_correlated(draws: np.ndarray, names, k: int = 4) -> list[str]:
    """Names of the ``k`` parameters in the strongest posterior correlations (log scale)."""
    corr = np.corrcoef(np.log(np.abs(draws)).T)
    np.fill_diagonal(corr, 0.0)
    order = np.dstack(np.unravel_index(np.argsort(-np.abs(corr), axis=None), corr.shape))[0]
    chosen: list[str] = []
    for i, j in order:
        for idx in (i, j):
            if names[idx] not in chosen:
                chosen.append(names[idx])
        if len(chosen) >= k:
            break
    return chosen[:k]


def plot_pair(idata, names, path: str | Path) -> None:
    import arviz as az

    axes = az.plot_pair(idata, var_names=list(names), kind="kde", marginals=True,
                        figsize=(9, 9))
    _save(np.asarray(axes).ravel()[0].figure, path)


def plot_predictive_bands(census, predicted: np.ndarray, path: str | Path, title: str) -> None:
    """Median and 5-95 % band of predicted census values over the data, per experiment.

    predicted: (draws, experiment, day, 3) as
    :func:`bsf_robust.inference.idata.census_predictive` gives it, with or without
    observation noise: ``title`` must say which.
    """
    quantiles = cell_quantiles(predicted, [0.05, 0.5, 0.95])
    fig, axes = _grid(len(census))
    for e, (ax, exp) in enumerate(zip(axes, census, strict=True)):
        days = np.arange(exp.n_days + 1)
        band = quantiles[:, e, : exp.n_days + 1]
        egg_ax = ax.twinx()
        for k, (label, obs, color) in enumerate((("females", exp.females_alive, "C0"),
                                                 ("males", exp.males_alive, "C1"))):
            ax.fill_between(days, band[0, :, k], band[2, :, k], color=color, alpha=0.25)
            ax.plot(days, band[1, :, k], color=color, lw=1)
            ax.plot(days, obs, "o", ms=3, color=color, label=label)
        egg_ax.fill_between(days, band[0, :, 2], band[2, :, 2], color="C2", alpha=0.25)
        egg_ax.plot(days, band[1, :, 2], color="C2", lw=1)
        egg_ax.plot(days, exp.egg_mass_mg, "s", ms=3, color="C2", label="egg mass")
        ax.set_title(exp.name, fontsize=8)
        ax.set(xlabel="day", ylabel="live flies")
        egg_ax.set_ylabel("egg mass (mg)", color="C2")
    axes[0].legend(fontsize=6, loc="lower left")
    fig.suptitle(title)
    _save(fig, path)


def plot_observed_vs_predicted(observed: np.ndarray, predicted_median: np.ndarray,
                               experiments, not_followed, path: str | Path) -> None:
    """Each observed census cell against the posterior predictive median, one panel per
    kind (females, males, eggs; eggs on log axes, so the onset's few mg show), the 1:1
    line, the cages the model does not follow in colour and named, the others grey: a
    misfit a wide noise band hides shows as a cage's points leaving the line.

    observed, predicted_median: (experiment, day, 3); day 0 (the set-up) is left out.
    """
    from ..model.observation import OBSERVED_COLUMNS

    fig, axes = plt.subplots(1, len(OBSERVED_COLUMNS), figsize=(13, 4.4))
    named = [e for e, name in enumerate(experiments) if name in set(not_followed)]
    for k, (ax, kind) in enumerate(zip(axes, OBSERVED_COLUMNS, strict=True)):
        obs, pred = observed[:, 1:, k], predicted_median[:, 1:, k]
        eggs = kind == "egg_mass_mg"
        seen = np.isfinite(obs) & np.isfinite(pred) & ((obs > 0) & (pred > 0) if eggs else True)
        others = np.ones(len(experiments), bool)
        others[named] = False
        ax.plot(pred[others][seen[others]], obs[others][seen[others]], "o", ms=3,
                color="0.6", alpha=0.6, label="cages followed")
        for i, e in enumerate(named):
            ax.plot(pred[e][seen[e]], obs[e][seen[e]], "o", ms=4, color=f"C{i % 10}",
                    label=experiments[e])
        if seen.any():
            both = np.r_[obs[seen], pred[seen]]
            ends = [both.min(), both.max()]
            ax.plot(ends, ends, color="k", lw=0.8, label="observed = predicted")
        if eggs:
            ax.set(xscale="log", yscale="log")
        ax.set(xlabel=f"posterior predictive median: {kind}", ylabel=f"observed: {kind}",
               title=kind)
        ax.grid(alpha=0.3)
    axes[-1].legend(fontsize=7, loc="upper left")
    fig.suptitle("observed against predicted per cell" + (
        f"; not followed: {len(named)} of {len(experiments)} cages" if named else
        "; every cage followed"), fontsize=10)
    _save(fig, path)


def plot_group_contrasts(contrasts: list[dict], path: str | Path) -> None:
    """Forest plot of the posterior fecundity ratios between groups: per contrast
    (``group`` over ``versus``) its median and 90 % interval on a log axis, with the line
    of no difference at 1; an interval that crosses it does not tell the groups apart.

    contrasts: [{"group", "versus", "ratio_median", "q05", "q95"}, ...]
    (:func:`~bsf_robust.inference.diagnostics.group_contrasts`)."""
    fig, ax = plt.subplots(figsize=(6.5, 1.2 + 0.45 * len(contrasts)))
    y = np.arange(len(contrasts))[::-1]
    mid = np.array([c["ratio_median"] for c in contrasts], float)
    lo = np.array([c["q05"] for c in contrasts], float)
    hi = np.array([c["q95"] for c in contrasts], float)
    apart = (lo > 1) | (hi < 1)
    ax.errorbar(mid, y, xerr=[mid - lo, hi - mid], fmt="none", ecolor="0.4", capsize=3)
    ax.scatter(mid, y, color=np.where(apart, "C3", "C0"), zorder=3)
    ax.axvline(1.0, color="k", lw=0.8, ls="--")
    ax.set_yticks(y, [f"{c['group']} / {c['versus']}" for c in contrasts])
    ax.set(xscale="log", xlabel="fecundity ratio (posterior median, 90 % interval)",
           title="group contrasts (red: the interval excludes 1)")
    ax.grid(alpha=0.3, axis="x")
    fig.tight_layout()
    _save(fig, path)


def plot_prior_posterior(draws: np.ndarray, names, prior_draws: np.ndarray,
                         path: str | Path) -> None:
    """Posterior histogram of each parameter against its prior (the model's own prior
    draws, outlined): where the data teach a parameter and where it stays at its prior.

    draws, prior_draws: (draws, len(names)) each.
    """
    fig, axes = _grid(len(names), width=3.2, height=2.4)
    for j, (ax, name) in enumerate(zip(axes, names, strict=True)):
        values, prior = draws[:, j], prior_draws[:, j]
        lo, hi = np.quantile(np.r_[values, prior], [0.002, 0.998])
        bins = np.linspace(min(lo, values.min()), max(hi, values.max()), 50)
        ax.hist(values, bins=bins, density=True, color="C0", alpha=0.6, label="posterior")
        ax.hist(prior, bins=bins, density=True, histtype="step", color="C3", label="prior")
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7)
    _save(fig, path)


def plot_curve_bands(curves: dict[str, tuple[np.ndarray, np.ndarray]], grid_c: np.ndarray,
                     data_range_c: tuple[float, float], path: str | Path) -> None:
    """Temperature responses under prior and posterior draws, 5-95 % bands and medians, with
    the data's temperature range shaded: where the data teach the curve and where not.

    curves: name -> (prior responses, posterior responses), each (draws, len(grid_c)).
    """
    fig, axes = plt.subplots(1, len(curves), figsize=(5.2 * len(curves), 3.8), squeeze=False)
    for ax, (name, (prior, post)) in zip(axes[0], curves.items(), strict=True):
        ax.axvspan(*data_range_c, color="0.85", label="temperatures in the data")
        for values, color, label in ((prior, "C3", "prior"), (post, "C0", "posterior")):
            lo, mid, hi = np.quantile(values, [0.05, 0.5, 0.95], axis=0)
            ax.fill_between(grid_c, lo, hi, color=color, alpha=0.25)
            ax.plot(grid_c, mid, color=color, label=f"{label} median, 5-95 % band")
        ax.set(xlabel="temperature (C)", ylabel=f"r_T,{name}", title=f"{name} curve (Logan-10)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    _save(fig, path)


# -- optimisation and evaluation -------------------------------------------------------------


def plot_schedules(schedules: dict, path: str | Path, title: str = "") -> None:
    """Daily temperature and light of each schedule (step plots)."""
    fig, (ax_t, ax_l) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for i, (name, sch) in enumerate(schedules.items()):
        days = np.arange(sch.n_days + 1)
        ax_t.step(days, [*sch.temperature_c, sch.temperature_c[-1]], where="post",
                  color=f"C{i}", label=f"{name}: Sum T {sch.sum_temperature_cd:.0f} C*d")
        ax_l.step(days, [*sch.light_h, sch.light_h[-1]], where="post", color=f"C{i}",
                  label=f"{name}: Sum tau {sch.sum_light_h:.0f} h")
    ax_t.set(ylabel="temperature (C)", ylim=(14, 41), title=title or "schedules")
    ax_l.set(ylabel="light (h/d)", xlabel="day", ylim=(0, 25))
    for ax in (ax_t, ax_l):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    _save(fig, path)


def plot_cycle_search(rows: list[CycleRow], turnaround_days: int, path: str | Path,
                      title: str = "") -> None:
    """Eggs per cage-day against the cycle length N (``summary.json``'s ``cycle_search``):
    the plans on their own scenarios, on held-out new cages (mean and 5-95 % band) and the
    benchmark climate cleared after N days; the best N marked. A cycle length the solver
    failed on (its numbers None) is a gap in the plan's lines (None becomes NaN), shaded so
    the gap reads as no plan rather than as no eggs."""
    n = np.array([r.cycle_days for r in rows])
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    failed = [r.cycle_days for r in rows if r.egg_mass_per_cage_day is None]
    for k, day in enumerate(failed):
        ax.axvspan(day - 0.5, day + 0.5, color="0.85", lw=0,
                   label="no plan: the solver failed" if k == 0 else None)
    ax.plot(n, np.array([r.egg_mass_per_cage_day for r in rows], dtype=float), "o-",
            color="C0", label="plan, own scenarios")
    held = [r.held_out for r in rows]
    if all(held):
        band = np.array([h.egg_mass_per_cage_day_band or (None, None) for h in held],
                        dtype=float)
        ax.fill_between(n, band[:, 0], band[:, 1], color="C0", alpha=0.2,
                        label="plan, held-out new cages: 5-95 %")
        ax.plot(n, np.array([h.egg_mass_per_cage_day for h in held], dtype=float), "--",
                color="C0", label="plan, held-out mean")
        ax.plot(n, [h.benchmark_egg_mass_per_cage_day for h in held], "--", color="C1",
                label="25 C / 16 h, held-out mean")
    ax.plot(n, [r.benchmark_egg_mass_per_cage_day for r in rows], "s-", color="C1",
            label="25 C / 16 h benchmark climate")
    best = next(r for r in rows if r.best)
    ax.axvline(best.cycle_days, color="0.4", lw=0.8)
    ax.annotate(f"best: {best.cycle_days} d, {best.egg_mass_per_cage_day:.1f} mg per "
                "cage-day", (best.cycle_days, best.egg_mass_per_cage_day),
                textcoords="offset points", xytext=(8, -14), fontsize=8)
    ax.set(xlabel="cycle length N (days stocked)",
           ylabel=f"egg mass per cage-day, m_e(N) / (N + {turnaround_days}) (mg)",
           title=title or "throughput against cycle length")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    _save(fig, path)


def plot_egg_distributions(evaluation, path: str | Path) -> None:
    """Final egg mass on held-out draws per schedule: violins with p05/p50/p95 marks."""
    names = list(evaluation.stats)
    finals = [evaluation.egg_trajectories[n][:, -1] for n in names]
    fig, ax = plt.subplots(figsize=(1.8 * len(names) + 2, 4.5))
    parts = ax.violinplot(finals, showextrema=False, quantiles=[[0.05, 0.5, 0.95]] * len(names))
    for i, body in enumerate(parts["bodies"]):
        body.set_facecolor(f"C{i}")
        body.set_alpha(0.5)
    for i, n in enumerate(names):
        s = evaluation.stats[n]
        ax.text(i + 1, s.p95, f"mean {s.mean:.0f}\nP(>bench) {s.prob_beats_benchmark:.2f}",
                ha="center", va="bottom", fontsize=7)
    ax.set_xticks(range(1, len(names) + 1), names)
    ax.set(ylabel="final egg mass (mg)",
           title=f"out-of-sample egg mass on {evaluation.held_out.size} held-out draws")
    ax.grid(alpha=0.3, axis="y")
    _save(fig, path)


def plot_fan(evaluation, path: str | Path) -> None:
    """Fan charts: median and 5-95 % / 25-75 % bands of egg mass over time per schedule."""
    names = list(evaluation.stats)
    fig, axes = plt.subplots(1, len(names), figsize=(3.3 * len(names), 3.4), sharey=True,
                             squeeze=False)
    for i, (ax, n) in enumerate(zip(axes[0], names, strict=True)):
        eggs = evaluation.egg_trajectories[n]
        days = np.arange(eggs.shape[1])
        q = np.percentile(eggs, [5, 25, 50, 75, 95], axis=0)
        ax.fill_between(days, q[0], q[4], color=f"C{i}", alpha=0.2)
        ax.fill_between(days, q[1], q[3], color=f"C{i}", alpha=0.35)
        ax.plot(days, q[2], color=f"C{i}")
        ax.set(title=n, xlabel="day")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("cumulative egg mass (mg)")
    _save(fig, path)


# -- sensitivity ------------------------------------------------------------------------------


def plot_sensitivity_bars(result, path: str | Path) -> None:
    """Indices with 95 % confidence intervals per output (Sobol S1/ST or Morris mu*)."""
    outputs = list(result.indices)
    names = list(result.space.names)
    fig, axes = plt.subplots(1, len(outputs), figsize=(3.2 * len(outputs), 0.32 * len(names) + 2),
                             sharey=True, squeeze=False)
    y = np.arange(len(names))
    for ax, output in zip(axes[0], outputs, strict=True):
        res = result.indices[output]
        if result.method == "sobol":
            ax.barh(y - 0.2, res["S1"], 0.4, xerr=res["S1_conf"], label="S1", color="C0")
            ax.barh(y + 0.2, res["ST"], 0.4, xerr=res["ST_conf"], label="ST", color="C1")
        else:
            ax.barh(y, res["mu_star"], 0.6, xerr=res["mu_star_conf"], label="mu*", color="C0")
        ax.set_title(output, fontsize=9)
        ax.grid(alpha=0.3, axis="x")
    axes[0][0].set_yticks(y, names)
    axes[0][0].invert_yaxis()
    axes[0][0].legend(fontsize=8)
    fig.suptitle(f"{result.method} indices, {result.space.label}, N = {result.n}")
    _save(fig, path)


def plot_time_resolved(result, path: str | Path) -> None:
    """Total-order Sobol index (or Morris mu*) of egg mass on each day, per factor."""
    key = "ST" if result.method == "sobol" else "mu_star"
    values = result.time_resolved[key]
    days = np.arange(1, values.shape[0] + 1)
    fig, ax = plt.subplots(figsize=(8, 4.5))
    order = np.argsort(-values.max(axis=0))
    for rank, j in enumerate(order):
        ax.plot(days, values[:, j], marker="o", ms=3, color=f"C{rank % 10}",
                ls="-" if rank < 10 else "--", label=result.space.names[j])
    ax.set(xlabel="day", ylabel=key, title=f"time-resolved {key} of cumulative egg mass")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    _save(fig, path)




def plot_schedule_drivers(grid_c: np.ndarray, curves: dict[str, np.ndarray],
                          data_range_c: tuple[float, float], schedules: dict,
                          path: str | Path) -> None:
    """What drives a schedule: the posterior egg and energy curves (median, 5-95 % band,
    each scaled to its median's peak), where the data stop, and the days each schedule
    spends at each temperature.

    curves: name -> posterior responses (draws, len(grid_c)); schedules: label -> Schedule.
    """
    fig, (ax, ax_days) = plt.subplots(2, 1, figsize=(8, 6), sharex=True,
                                      gridspec_kw={"height_ratios": [2, 1]})
    for i, (name, values) in enumerate(curves.items()):
        lo, mid, hi = np.quantile(values, [0.05, 0.5, 0.95], axis=0)
        top = mid.max()
        ax.fill_between(grid_c, lo / top, hi / top, color=f"C{i}", alpha=0.2)
        ax.plot(grid_c, mid / top, color=f"C{i}", label=f"{name} curve (posterior median, "
                                                        "5-95 %)")
    for axis in (ax, ax_days):
        axis.axvspan(*data_range_c, color="0.85", zorder=0)
        axis.grid(alpha=0.3)
    ax.set(ylabel="response / its median's peak", ylim=(0, 1.6),
           title=f"curves against the schedules (grey: the data's {data_range_c[0]:g}-"
                 f"{data_range_c[1]:g} C)")
    ax.legend(fontsize=7, loc="upper left")
    bins = np.arange(grid_c[0], grid_c[-1] + 1.0, 1.0)
    width = 0.8 / max(len(schedules), 1)
    for i, (label, sch) in enumerate(schedules.items()):
        counts, _ = np.histogram(sch.temperature_c, bins)
        ax_days.bar(bins[:-1] + 0.1 + i * width, counts, width, align="edge",
                    color=f"C{i + 2}", label=label)
    ax_days.set(xlabel="temperature (C)", ylabel="days")
    ax_days.legend(fontsize=7)
    _save(fig, path)


def plot_closed_loop(cages: list[dict], policies: tuple[str, ...], path: str | Path) -> None:
    """Closed-loop study: final egg mass per cage under each policy (a line per cage joins
    its policies) and the value of replanning per cage against the cage's fecundity."""
    fig, (ax_eggs, ax_value) = plt.subplots(1, 2, figsize=(11, 4.2))
    x = np.arange(len(policies))
    eggs = np.array([[c[p]["egg_mass_mg"] for p in policies] for c in cages])
    for row in eggs:
        ax_eggs.plot(x, row, color="0.7", lw=0.8, zorder=1)
    ax_eggs.boxplot(eggs, positions=x, widths=0.4, showfliers=False, zorder=2)
    ax_eggs.set(xticks=x, xticklabels=[p.replace("_", " ") for p in policies],
                ylabel="final egg mass (mg)", title=f"{len(cages)} virtual cages, same truth")
    k_ovi = [c["k_ovi"] for c in cages]
    value = [c["open_loop"]["objective"] - c["replanned"]["objective"] for c in cages]
    ax_value.axhline(0, color="0.5", lw=0.8)
    ax_value.scatter(k_ovi, value, s=18)
    ax_value.set(xlabel="the cage's k_ovi (fecundity)", ylabel="open loop - replanned objective",
                 title="Value of replanning per cage (> 0: replanning better)")
    for ax in (ax_eggs, ax_value):
        ax.grid(alpha=0.3)
    _save(fig, path)


def plot_design(summary: DesignSummary, grid_c: np.ndarray, egg_band: np.ndarray,
                data_range_c: tuple[float, float] | None, path: str | Path) -> None:
    """The design step: per candidate (the recommended one filled) EVSI in egg mass per
    future cage and the net value in the expected objective for the K future cages, each
    with its 95 % CI (the recommendation: the largest net value whose CI lies above 0), and
    the posterior egg-curve band with each candidate's hottest temperature: where the
    experiments look and where the data stop."""
    rows = summary.candidates
    fig, (ax_eggs, ax_objective, ax_curve) = plt.subplots(
        1, 3, figsize=(15.5, 4.2), gridspec_kw={"width_ratios": [1, 1, 1.1]})
    y = np.arange(len(rows))
    best = [r.name == summary.recommended for r in rows]
    for ax, values, label in (
            (ax_eggs, [r.evsi_egg_mass_mg for r in rows], "EVSI: egg mass per future cage (mg)"),
            (ax_objective, [r.net_value_objective for r in rows],
             "net value: expected objective of the K future cages less the experiment's "
             "cost")):
        means = np.array([v.mean for v in values])
        lo, hi = (np.array([v.ci[k] for v in values]) for k in (0, 1))
        ax.axvline(0, color="0.5", lw=0.8)
        ax.errorbar(means, y, xerr=[means - lo, hi - means], fmt="none", ecolor="C0",
                    capsize=3)
        ax.scatter(means, y, c=["C3" if b else "white" for b in best], edgecolors="C0",
                   zorder=3, s=36)
        ax.set(yticks=y, yticklabels=[r.name for r in rows] if ax is ax_eggs else [],
               xlabel=f"{label}, 95 % CI")
        ax.grid(alpha=0.3)
    ax_eggs.set_title("Value of each experiment (red: recommended)")
    ax_objective.set_title("Net value in the objective (ranks them)")
    if data_range_c is not None:
        ax_curve.axvspan(*data_range_c, color="0.85", label="temperatures in the data")
    q05, q50, q95 = np.quantile(egg_band, [0.05, 0.5, 0.95], axis=0)
    ax_curve.fill_between(grid_c, q05, q95, color="C0", alpha=0.25)
    ax_curve.plot(grid_c, q50, color="C0", label="posterior median, 5-95 % band")
    for k, r in enumerate(rows):
        ax_curve.axvline(max(r.temperature_c), color="C3" if best[k] else "0.4",
                         lw=1.6 if best[k] else 0.7, ls="-" if best[k] else ":")
    ax_curve.set(xlabel="temperature (C)", ylabel="r_T,egg",
                 title="Egg curve and the candidates' hottest temperatures")
    ax_curve.legend(fontsize=7)
    ax_curve.grid(alpha=0.3)
    _save(fig, path)


def plot_compare(summary: dict, path: str | Path) -> None:
    """``compare``: ArviZ's comparison plot (az.plot_compare) of every model, once by
    PSIS-LOO over census cells and once by leave-one-cage-out when it was run: elpd with
    its SE (open circles), the difference to the best with its SE (grey triangles)."""
    import arviz as az
    import pandas as pd

    scores = [("psis_loo", "PSIS-LOO over census cells")]
    if all("leave_one_cage_out" in m for m in summary["models"]):
        scores.append(("leave_one_cage_out", "leave-one-cage-out (refits): the next cage"))
    fig, axes = plt.subplots(1, len(scores), figsize=(6.0 * len(scores),
                                                      1.2 + 0.7 * len(summary["models"])),
                             squeeze=False)
    for ax, (key, title) in zip(axes[0], scores, strict=True):
        rows = sorted(summary["models"], key=lambda m: -m[key]["elpd"])
        frame = pd.DataFrame({
            "rank": range(len(rows)), "elpd_loo": [m[key]["elpd"] for m in rows],
            "p_loo": [m[key].get("p_loo", np.nan) for m in rows],
            "elpd_diff": [m[key]["elpd_diff"] for m in rows],
            "weight": np.nan, "se": [m[key]["se"] for m in rows],
            "dse": [m[key]["dse"] for m in rows], "warning": False, "scale": "log"},
            index=[m["name"] for m in rows])
        az.plot_compare(frame, insample_dev=False, plot_ic_diff=True, ax=ax, legend=False,
                        textsize=9)
        ax.set_title(f"{title}\n(elpd, higher is better)", fontsize=9)
        ax.set_xlabel("elpd (nats)")
    _save(fig, path)


#: Axis labels of the decision-sensitivity drivers.
_DRIVERS = {"fall_off_c": "egg curve at half its peak (C)", "T_let_egg": "T_let_egg (C)",
            "dT_egg": "dT_egg (C)"}


def plot_decision_sensitivity(stats: dict, data_range_c: tuple[float, float] | None,
                              path: str | Path) -> None:
    """Each plan's gain over the benchmark (held-out draws, mean and 95 % CI per
    equal-count bin) along the parameters the data do not identify; grey: the
    temperatures the data reach, dashed: break-even."""
    plans = {k: v["decision_sensitivity"] for k, v in stats.items()
             if v.get("decision_sensitivity")}
    drivers = [d for d in _DRIVERS if any(d in s["bins"] for s in plans.values())]
    fig, axes = plt.subplots(1, len(drivers), figsize=(4.3 * len(drivers), 3.6),
                             squeeze=False)
    for ax, driver in zip(axes[0], drivers, strict=True):
        if driver == "fall_off_c" and data_range_c is not None:
            ax.axvspan(*data_range_c, color="0.88", label="temperatures in the data")
        for k, (name, s) in enumerate(plans.items()):
            rows = s["bins"].get(driver, [])
            x = np.array([r["centre"] for r in rows])
            y = np.array([r["gain_mean"] for r in rows])
            lo, hi = (np.array([r["gain_ci"][j] for r in rows]) for j in (0, 1))
            ax.errorbar(x, y, yerr=[y - lo, hi - y], marker="o", ms=4, capsize=2,
                        color=f"C{k}", label=name)
            cross = s.get("break_even_fall_off_c")
            if driver == "fall_off_c" and cross is not None:
                ax.axvline(cross, color=f"C{k}", ls="--", lw=1)
        ax.axhline(0, color="k", lw=0.8)
        ax.set(xlabel=_DRIVERS[driver], ylabel="gain over the benchmark (mg)")
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.suptitle("What the plans' gain rests on: held-out draws binned by what the census "
                 "does not identify", fontsize=10)
    _save(fig, path)


def plot_season_next(summary: dict, path: str | Path) -> None:
    """The next cycle of a season: each cage's temperature schedule (probes dashed) and its
    expected final egg mass with the 90 % interval, beside the value of its census for the
    cycles left."""
    fig, (ax_t, ax_e) = plt.subplots(1, 2, figsize=(11, 4.2))
    cages = summary["cages"]
    for c in cages:
        probe = c["role"] == "probe"
        ax_t.step(np.arange(len(c["temperature_c"])), c["temperature_c"], where="post",
                  ls="--" if probe else "-", label=f"{c['name']} ({c['role']})")
    ax_t.set(xlabel="day", ylabel="temperature (C)",
             title=f"cycle {summary['cycle']}: {summary['policy']}, "
                   f"{summary['cycles_left']} cycles left")
    ax_t.legend(fontsize=7)
    x = np.arange(len(cages))
    eggs = [c["expected_egg_mass_mg"] for c in cages]
    mean = np.array([e["mean"] for e in eggs])
    # A mean can lie outside its 90 % interval (a long tail): the bars then start at it.
    low = np.clip(mean - [e["p05"] for e in eggs], 0, None)
    high = np.clip(np.array([e["p95"] for e in eggs]) - mean, 0, None)
    ax_e.errorbar(x, mean, yerr=[low, high], fmt="o", capsize=4)
    for k, c in enumerate(cages):
        value = c["value_for_later_cages_objective"]
        if value:
            ax_e.annotate(f"value for later cages\n{value:.3g} (objective)", (k, mean[k]),
                          textcoords="offset points", xytext=(6, 6), fontsize=7)
    ax_e.set(xticks=x, xticklabels=[c["name"] for c in cages], ylabel="final egg mass (mg)",
             title="expected egg mass of a new cage (90 % interval)")
    for ax in (ax_t, ax_e):
        ax.grid(alpha=0.3)
    _save(fig, path)


def plot_season_study(summary: dict, path: str | Path) -> None:
    """Seasons in known worlds: each policy's eggs per cycle as a share of the oracle's
    (mean over worlds) and its cumulative regret with the 95 % CI over worlds; dual's probe
    cages per cycle (probing fades as the posterior contracts)."""
    fig, (ax_c, ax_r, ax_p) = plt.subplots(1, 3, figsize=(14, 4.2))
    policies = summary["policies"]
    for name, row in policies.items():
        ratio = row["ratio_to_oracle_per_cycle"]
        ax_c.plot(np.arange(1, len(ratio) + 1), ratio, marker="o", ms=3, label=name)
        ax_p.plot(np.arange(1, len(ratio) + 1), row["probes_per_cycle"], marker="o", ms=3,
                  label=name)
    ax_c.axhline(0.98, color="0.5", lw=0.8, ls=":")
    ax_c.set(xlabel="cycle", ylabel="eggs x the oracle's",
             title=f"{summary['worlds']} worlds, mean per cycle")
    ax_c.legend(fontsize=7)
    x = np.arange(len(policies))
    regret = [row["cumulative_regret"] for row in policies.values()]
    mean = np.array([r["mean"] for r in regret]) * 100
    err = np.array([[r["mean"] - r["ci"][0], r["ci"][1] - r["mean"]] if r["ci"] else [0, 0]
                    for r in regret]).T * 100
    ax_r.bar(x, mean, yerr=err, capsize=4, color="0.7")
    ax_r.set(xticks=x, xticklabels=list(policies), ylabel="cumulative regret (% of the "
             "oracle's eggs)", title="regret over the season (95 % CI over worlds)")
    ax_r.tick_params(axis="x", labelrotation=20)
    ax_p.set(xlabel="cycle", ylabel="probe cages per cycle (mean over worlds)",
             title="probing fades as the posterior contracts")
    for ax in (ax_c, ax_p):
        ax.xaxis.get_major_locator().set_params(integer=True)  # cycles are whole
    for ax in (ax_c, ax_r, ax_p):
        ax.grid(alpha=0.3)
    _save(fig, path)
