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


def plot_predictive_bands(census, bands, path: str | Path, title: str = "") -> None:
    """Posterior predictive 5-95 % bands and medians of the model over the census data.

    bands[e]: (3 quantiles, n_days + 1, 3 outputs) for experiment e.
    """
    fig, axes = _grid(len(census))
    for ax, exp, band in zip(axes, census, bands, strict=True):
        days = np.arange(exp.n_days + 1)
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
    fig.suptitle(title or "posterior predictive: median and 5-95 % band of the model")
    _save(fig, path)


def plot_prior_posterior(draws, names, prior_centres, prior_sigma_log, path: str | Path) -> None:
    """Posterior histogram of each parameter against its lognormal prior density."""
    from scipy import stats

    fig, axes = _grid(len(names), width=3.2, height=2.4)
    for j, (ax, name) in enumerate(zip(axes, names, strict=True)):
        centre = prior_centres[j]
        values = draws[:, j]
        if centre > 0:
            prior = stats.lognorm(s=prior_sigma_log, scale=centre)
        else:
            prior = stats.norm(loc=centre, scale=prior_sigma_log * abs(centre))
        lo, hi = prior.ppf(0.005), prior.ppf(0.995)
        lo, hi = min(lo, values.min()), max(hi, values.max())
        grid = np.linspace(lo, hi, 200)
        ax.hist(values, bins=40, density=True, color="C0", alpha=0.6, label="posterior")
        ax.plot(grid, prior.pdf(grid), color="C3", label="prior")
        ax.set_title(name, fontsize=9)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7)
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


# -- the report -------------------------------------------------------------------------------

REPORT_FIGURES = (
    ("model", "benchmark_vs_optimum.png", "Benchmark (25 C, 16 h, water) and the nominal "
     "optimum of the paper's OCP, simulated with the paper's parameters."),
    ("calibrate", "calibrate/posterior_predictive.png", "Posterior predictive: median and "
     "5-95 % band of the calibrated model over the census data."),
    ("calibrate", "calibrate/prior_posterior.png", "Prior (line) against posterior "
     "(histogram) of each parameter."),
    ("calibrate", "calibrate/trace_rank.png", "Trace and rank plots: flat, overlapping rank "
     "bars mean the chains mix."),
    ("calibrate", "calibrate/pair.png", "Pair plot of the most correlated parameters."),
    ("sensitivity", "sensitivity/sobol_indices.png", "Sobol first-order (S1) and total-order "
     "(ST) indices with 95 % confidence intervals."),
    ("sensitivity", "sensitivity/time_resolved.png", "Total-order index of cumulative egg "
     "mass on each day."),
    ("plan", "evaluate/schedules.png", "Benchmark, nominal and robust schedules."),
    ("evaluation", "evaluate/egg_mass_distributions.png", "Final egg mass on held-out "
     "posterior draws."),
    ("evaluation", "evaluate/egg_mass_fan.png", "Egg mass over time on held-out draws "
     "(median, 25-75 % and 5-95 % bands)."),
)


def write_report(run: str | Path, out: str | Path) -> tuple[Path, Path]:
    """``report.html`` (self-contained, figures embedded) and ``report.md`` (figures in
    ``figures/``) from the artefacts of a pipeline run folder."""
    import base64
    import csv
    import html
    import json
    import os
    import platform
    import tempfile
    from importlib.metadata import version

    from .control import Economics
    from .errors import InputError
    from .parameters import paper_parameters
    from .schedule import Schedule
    from .simulate import Simulator

    run, out = Path(run), Path(out)

    def need(rel: str) -> Path:
        path = run / rel
        if not path.exists():
            raise InputError(f"missing artefact {rel} (run 'bsf-robust all' first)", str(run))
        return path

    def load_json(rel: str):
        return json.loads(need(rel).read_text())

    diag = load_json("calibrate/diagnostics.json")
    with open(need("calibrate/summary.csv")) as fh:
        summary_rows = list(csv.DictReader(fh))
    with open(need("sensitivity/sobol.csv")) as fh:
        sobol_rows = [r for r in csv.DictReader(fh) if r["output"] == "egg_mass_mg_final"]
    sobol_rows.sort(key=lambda r: -float(r["ST"]))
    nominal = load_json("nominal/summary.json")
    robust = {m: load_json(f"{m}/summary.json") for m in ("mean", "cvar")}
    evaluation = load_json("evaluate/evaluation.json")
    voi = load_json("evaluate/value_of_information.json")
    data_file = diag.get("data", "")

    paper = paper_parameters()
    sim = Simulator()
    bench = sim.simulate(Schedule.benchmark(), paper)
    opt_schedule = Schedule.load(need("nominal/schedule.csv"))
    opt = sim.simulate(opt_schedule, paper)
    econ = Economics()

    with tempfile.TemporaryDirectory() as tmp:
        model_fig = Path(tmp) / "benchmark_vs_optimum.png"
        plot_trajectories({"benchmark": bench, "nominal optimum": opt}, model_fig,
                          title="benchmark vs nominal optimum (paper parameters)")
        figures = []
        for section, rel, caption in REPORT_FIGURES:
            path = model_fig if rel == "benchmark_vs_optimum.png" else need(rel)
            figures.append((section, rel.replace("/", "_"), caption, path.read_bytes()))

    def table(header, rows):
        head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in row)
                       + "</tr>" for row in rows)
        md = ["| " + " | ".join(map(str, header)) + " |", "|" + "---|" * len(header)]
        md += ["| " + " | ".join(map(str, row)) + " |" for row in rows]
        return f"<table><tr>{head}</tr>{body}</table>", "\n".join(md)

    def f(value, digits=1):
        return "never" if value is None else f"{value:.{digits}f}"

    repro = table(["", "Sum T (C*d)", "Sum tau (h)", "m_e(14 d) (mg)", "day 400 mg"], [
        ["paper: benchmark", 350, 224, 447.6, "> 10"],
        ["paper: optimal control", 370, 72, 506.5, 6],
        ["ours: benchmark", f(bench.schedule.sum_temperature_cd), f(bench.schedule.sum_light_h),
         f(bench.egg_mass_mg_final), bench.day_egg_mass_reaches(400)],
        ["ours: nominal optimum", f(opt_schedule.sum_temperature_cd),
         f(opt_schedule.sum_light_h), f(opt.egg_mass_mg_final), opt.day_egg_mass_reaches(400)],
    ])
    key0 = next(iter(summary_rows[0]))
    post = table(["parameter", "mean", "sd", "hdi 3%", "hdi 97%", "bulk ESS", "R-hat"], [
        [r[key0], *(f"{float(r[c]):.4g}" for c in ("mean", "sd", "hdi_3%", "hdi_97%")),
         f"{float(r['ess_bulk']):.0f}", f"{float(r['r_hat']):.3f}"] for r in summary_rows])
    sens = table(["factor", "S1", "+-", "ST", "+-"], [
        [r["parameter"], *(f"{float(r[c]):.3f}" for c in ("S1", "S1_conf", "ST", "ST_conf"))]
        for r in sobol_rows[:8]])
    plan_rows = []
    for name, summ in [("nominal", nominal), *robust.items()]:
        sch = Schedule.load(need(f"{name}/schedule.csv"))
        e = econ.report(sch, summ["egg_mass_mg"])
        plan_rows.append([name, summ["solver_status"], f(sch.sum_temperature_cd),
                          f(sch.sum_light_h), f(summ["egg_mass_mg"]),
                          f(e["heating_cooling_kwh"], 2), f(e["lighting_kwh"], 2),
                          f(e["energy_cost_eur"], 2), f(summ["solve_seconds"], 2)])
    plan = table(["schedule", "IPOPT", "Sum T", "Sum tau", "egg mass (mg, scenario mean)",
                  "heat/cool kWh", "light kWh", "energy cost EUR", "solve s"], plan_rows)
    oos = table(["schedule", "mean", "sd", "p05", "p50", "p95", "cvar05", "P(beats benchmark)",
                 "Sum T", "Sum tau"], [
        [k, *(f(v[c]) for c in ("mean", "sd", "p05", "p50", "p95", "cvar05")),
         f(v["prob_beats_benchmark"], 2), f(v["sum_temperature_cd"], 0),
         f(v["sum_light_h"], 0)] for k, v in evaluation.items()])
    voi_rows = [[f"VSS {k}", f"{d['mean']:.4g}", f"{d['ci_low']:.4g} .. {d['ci_high']:.4g}",
                 d["n"]] for k, d in voi["vss"].items()]
    voi_rows += [[f"EVPI {k}", f"{d['mean']:.4g}", f"{d['ci_low']:.4g} .. {d['ci_high']:.4g}",
                  d["n"]] for k, d in voi["evpi"].items()]
    voi_table = table(["quantity", "estimate", "95 % CI", "draws"], voi_rows)
    versions = {p: version(p) for p in ("bsf-robust", "casadi", "numpy", "scipy", "pymc",
                                        "arviz", "SALib", "matplotlib")}
    manifests = {p.parent.name: json.loads(p.read_text()).get("args")
                 for p in sorted(run.glob("*/manifest.json"))}

    sections = [
        ("model", "The model and its assumptions", """
<p>The adult black soldier fly life-cycle model of Kobelski et al.: young, active, mating,
fertilised and old flies of both sexes, energy reserves, and temperature (Logan-10), light and
feed effects; 11 states, daily piecewise-constant temperature and light. Decisions where the
paper is ambiguous (SPEC section 2): mating pairs are counted once in each sex; ageing
<code>mu = 1 - E/E0</code> with <code>E0 = N0</code>; stage rates normalised at 25 C (the printed
curve is 5.5 there, which would lay all eggs by day 4); the other curves as printed; N0 = 500
per sex; fixed-step Dormand-Prince integration, 12 steps per day (error &lt; 1e-5 of each
state's range).</p>""", []),
        ("data", "Data used", f"""
<p>Calibration data: <code>{html.escape(str(data_file))}</code>. The shipped census set is
<b>synthetic</b>: generated by the project's own generator from the paper's parameters (8 cages,
20-32 C, 4-16 h light, all four feeds, one climate change mid-run; Binomial survivors,
lognormal egg increments). The literature data behind the paper (Chia 2018, Hoc 2019,
Bertinetti 2019, Nakamura 2016) are not reachable here; see <code>data/README.md</code> for
how to bring them in the census format.</p>""", []),
        ("calibrate", "Bayesian calibration", f"""
<p>PyMC NUTS, lognormal priors (sigma_log 0.3) on the paper values; the likelihood runs the
model for every experiment (Binomial survival from the previous count, lognormal egg
increments). {diag['sampling_seconds']:.0f} s of sampling; worst R-hat
{diag['max_r_hat']:.3f}, lowest bulk ESS {diag['min_ess_bulk']:.0f}, {diag['divergences']}
divergences. {'Warnings: ' + html.escape('; '.join(diag['warnings'])) if diag['warnings']
else 'No convergence warnings.'}</p>""", [post]),
        ("sensitivity", "Sensitivity ranking", """
<p>Sobol indices of the final egg mass over the 12 dynamic parameters, each uniform on
&plusmn;30 % of its paper value, at the benchmark climate (top 8 by total order).</p>""",
         [sens]),
        ("reproduction", "Paper reproduction", """
<p>Table III of the paper against this implementation (paper parameters).</p>""", [repro]),
        ("plan", "The robust plan", """
<p>One 14-day schedule optimised over posterior draws: <code>mean</code> (expected value) and
<code>cvar</code> (CVaR of the egg-related loss at alpha 0.1), next to the nominal optimum.
Energy and cost with the documented defaults of <code>Economics</code> (1.5 W/K cage, cooling
COP 3, 40 W light, 0.30 EUR/kWh).</p>""", [plan]),
        ("evaluation", "Out of sample: egg mass against the benchmark", f"""
<p>Every schedule simulated on {voi['held_out_draws']} posterior draws not used by any
optimisation (paired comparison).</p>""", [oos, voi_table]),
        ("settings", "Settings and versions", f"""
<p>Python {platform.python_version()}; {html.escape(', '.join(f'{k} {v}' for k, v in
versions.items()))}.</p><pre>{html.escape(json.dumps(manifests, indent=1))}</pre>""", []),
    ]

    css = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;"
           "line-height:1.45}table{border-collapse:collapse;margin:1em 0;font-size:90%}"
           "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}"
           "th{background:#eee}img{max-width:100%;border:1px solid #ddd}figure{margin:1em 0}"
           "figcaption{font-size:90%;color:#444}nav a{margin-right:1em}")
    nav = " ".join(f'<a href="#{key}">{html.escape(title)}</a>' for key, title, *_ in sections)
    parts_html = [f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>bsf-robust "
                  f"report</title><style>{css}</style></head><body><h1>bsf-robust report</h1>"
                  f"<p>Planning black soldier fly egg production under uncertainty.</p>"
                  f"<nav>{nav}</nav>"]
    parts_md = ["# bsf-robust report", "",
                "Planning black soldier fly egg production under uncertainty.", ""]
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        staging = Path(tmp)
        (staging / "figures").mkdir()
        for key, title, text, tables in sections:
            parts_html.append(f"<h2 id='{key}'>{html.escape(title)}</h2>{text}")
            parts_md += [f"## {title}", "", html.unescape(_strip_tags(text)).strip(), ""]
            for t_html, t_md in tables:
                parts_html.append(t_html)
                parts_md += [t_md, ""]
            for section, name, caption, data in figures:
                if section == key:
                    b64 = base64.b64encode(data).decode()
                    parts_html.append(f"<figure><img src='data:image/png;base64,{b64}' "
                                      f"alt='{html.escape(caption)}'><figcaption>"
                                      f"{html.escape(caption)}</figcaption></figure>")
                    (staging / "figures" / name).write_bytes(data)
                    parts_md += [f"![{caption}](figures/{name})", "", f"*{caption}*", ""]
        parts_html.append("</body></html>")
        (staging / "report.html").write_text("\n".join(parts_html))
        (staging / "report.md").write_text("\n".join(parts_md))
        out.mkdir(parents=True, exist_ok=True)
        (out / "figures").mkdir(exist_ok=True)
        for item in sorted(staging.rglob("*")):
            if item.is_file():
                os.replace(item, out / item.relative_to(staging))  # atomic per file
    return out / "report.html", out / "report.md"


def _strip_tags(text: str) -> str:
    import re

    return re.sub(r"<[^>]+>", "", text).replace("\n", " ")
