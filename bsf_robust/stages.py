"""The stages of the pipeline: for each, its settings, a ``run`` function and its artefact.

A stage's settings dataclass is the one source of its defaults, bounds and help text (the
CLI is generated from it, :mod:`bsf_robust.settings`). ``run_*(settings, inputs...,
provenance)`` computes from domain objects (a census, a parameter set, posterior draws,
schedules) and returns an artefact that can ``save(folder)`` and ``load(folder)`` itself with
a manifest (:mod:`bsf_robust.artefacts`). ``provenance`` maps each input's name to its hash
for the manifest. Neither the CLI nor the pipeline knows a file name of another stage.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from .artefacts import Artefact, Manifest
from .control import ControlBox, OCPSettings, optimize
from .data import CensusData
from .errors import InputError
from .evaluate import NamedSchedule, evaluate, plan_label
from .io import read_text
from .model import CURVE_GRID_C, DYNAMIC_PARAMETER_NAMES, LOGAN_CURVES, TEMPERATURE_BOUNDS_C
from .observation import OBSERVED_COLUMNS, ObservationNoise
from .operations import FeedCosts, parse_cycle
from .parallel import Execution
from .parameters import FEEDS, Cage, CageOptions, ParameterSet
from .plausibility import plausibility
from .plots import (
    most_correlated,
    plot_census_fit,
    plot_curve_bands,
    plot_curve_fit,
    plot_cycle_search,
    plot_egg_distributions,
    plot_fan,
    plot_fit_residuals,
    plot_pair,
    plot_predictive_bands,
    plot_prior_posterior,
    plot_rank,
    plot_schedules,
    plot_sensitivity_bars,
    plot_time_resolved,
    plot_trajectories,
    png,
)
from .posterior import ParameterDraws
from .priors import CAGE_SD_NAME, LIMB_NAMES
from .progress import steps
from .schedule import Schedule
from .sensitivity import PARAMETER_SPREAD
from .settings import Settings, group, option, to_dict
from .simulate import BatchSimulator, Integrator, Simulator

Progress = Callable[[str], None] | None


def _say(progress: Progress, message: str) -> None:
    if progress:
        progress(message)


# -- data check and least squares -----------------------------------------------------------


@dataclass(frozen=True)
class FitSettings(Settings):
    """Least-squares identification (the paper's lsqcurvefit step)."""

    parameters: tuple[str, ...] = option(DYNAMIC_PARAMETER_NAMES, "comma-separated dynamic "
                                         "parameters to fit to a census", metavar="NAMES")
    starts: int = option(4, "multistart: number of starting points", minimum=1)
    seed: int = option(0, "seed of the multistart points")
    curve: str | None = option(None, "which Logan-10 curve temperature response data "
                               "describe (needed for temperature_c,response data)",
                               choices=LOGAN_CURVES)
    execution: Execution = group(Execution, "execution (multistarts)")


@dataclass(frozen=True, eq=False)
class FitArtefact(Artefact):
    """A census fit: estimates, goodness of fit and the fitted parameter set."""

    STAGE = "fit"
    FILES = (("report", "fit_report.json"), ("parameters_toml", "parameters.toml"))
    report: dict
    parameters_toml: str

    def write_files(self, out: Path) -> None:
        super().write_files(out)
        rows = ["parameter,initial,estimate,standard_error,relative_se"]
        rows += [f"{n},{p['initial']:.6g},{p['estimate']:.6g},{p['standard_error']:.6g},"
                 f"{p['relative_se']:.4g}" for n, p in self.report["parameters"].items()]
        (out / "estimates.csv").write_text("\n".join(rows) + "\n")


def run_fit(settings: FitSettings, census: CensusData, params: ParameterSet,
            provenance: dict[str, str], progress: Progress = None) -> FitArtefact:
    from .fit import fit_census

    fit = fit_census(census, settings.parameters, params, starts=settings.starts,
                     seed=settings.seed, progress=progress, execution=settings.execution)
    report = fit.to_dict() | {"data": census.source, "seed": settings.seed,
                              "starts": settings.starts}
    title = f"least-squares fit to {Path(census.source or 'census').name}"
    figures = {"fit_trajectories.png": png(plot_census_fit, census, fit.predictions,
                                           title=title),
               "fit_residuals.png": png(plot_fit_residuals, census, fit.predictions)}
    return FitArtefact(Manifest("fit", to_dict(settings), provenance), figures, report,
                       fit.parameters(params).to_toml())


@dataclass(frozen=True, eq=False)
class CurveFitArtefact(Artefact):
    """A Logan-10 or light-curve fit to response data."""

    STAGE = "curve-fit"
    FILES = (("report", "curve_fit.json"), ("parameters_toml", "parameters.toml"))
    report: dict
    parameters_toml: str


def run_curve_fit(settings: FitSettings, data, params: ParameterSet,
                  provenance: dict[str, str]) -> CurveFitArtefact:
    from .fit import fit_light_curve, fit_logan_curve

    if data.variable == "temperature_c":
        if settings.curve is None:
            raise InputError("temperature response data need --curve energy|stage|egg",
                             data.source)
        result = fit_logan_curve(data, params.curve(settings.curve))
        fitted = replace(params, **{f"logan_{settings.curve}": result.curve})
    else:
        result = fit_light_curve(data, params.light)
        fitted = replace(params, light=result.curve)
    return CurveFitArtefact(Manifest("curve-fit", to_dict(settings), provenance),
                            {"curve_fit.png": png(plot_curve_fit, result)}, result.to_dict(),
                            fitted.validate().to_toml())


# -- Bayesian calibration -------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PosteriorArtefact(Artefact):
    """``posterior.nc`` (ArviZ InferenceData), its summary table and diagnostics."""

    STAGE = "calibrate"
    FILES = (("diagnostics", "diagnostics.json"),)
    diagnostics: dict
    idata: object
    summary: object  # pandas DataFrame of az.summary

    def write_files(self, out: Path) -> None:
        super().write_files(out)
        self.idata.to_netcdf(str(out / "posterior.nc"), engine="h5netcdf")
        self.summary.to_csv(out / "summary.csv")

    @classmethod
    def read_files(cls, folder, manifest, figures):
        import arviz as az
        import pandas as pd

        return cls(manifest, figures, **cls.read_declared(folder),
                   idata=az.from_netcdf(folder / "posterior.nc"),
                   summary=pd.read_csv(folder / "summary.csv", index_col=0))

    def draws(self) -> ParameterDraws:
        return ParameterDraws.from_idata(self.idata, "posterior")


def run_calibrate(settings, census: CensusData, params: ParameterSet,
                  provenance: dict[str, str], progressbar: bool = True,
                  progress: Progress = None) -> PosteriorArtefact:
    """NUTS on the census, then diagnostics and the figures a user checks a posterior with:
    rank plots, pairs, prior against posterior, the model band without observation noise
    and the posterior predictive with it (with the share of observations inside its 90 %
    band)."""
    from .calibrate import band_coverage, calibrate, census_predictive, curve_bands

    _say(progress, f"{len(census)} experiments; building the model (compiles C once per "
                   "machine) ...")
    idata, diag, summary, cal = calibrate(census, settings, params, progressbar=progressbar)
    names = settings.parameter_names()
    draws = ParameterDraws.from_idata(idata, census.source or "census", names)
    rng = np.random.default_rng([settings.seed, 2])
    subset = draws.subset(np.sort(rng.choice(len(draws), min(200, len(draws)), replace=False)))
    model_band = census_predictive(census, subset, params, None, settings.seed)
    predictive = np.stack([idata.posterior_predictive[c].values.reshape(
        -1, len(census), idata.posterior_predictive.sizes["day"])
        for c in OBSERVED_COLUMNS], axis=-1)
    observed = np.stack([idata.observed_data[c].values for c in OBSERVED_COLUMNS], axis=-1)
    coverage = band_coverage(observed, predictive, 0.9)
    coverage_model = band_coverage(observed, model_band, 0.9)
    diagnostics = diag.to_dict() | {
        "data": census.source, "provenance": list(census.provenance),
        "experiments": [e.name for e in census],
        "parameter_names": list(names),
        "predictive_coverage_90": coverage, "model_band_coverage_90": coverage_model,
        "plausibility": {"parameter set": plausibility(params), "posterior median":
                         plausibility(params.with_values(dict(zip(
                             names, np.median(draws.values, axis=0).tolist(), strict=True))))}}
    figures = {
        "trace_rank.png": png(plot_rank, idata, [*names, *cal.hyper_names()]),
        "pair.png": png(plot_pair, idata, most_correlated(draws.values, names)),
        "model_band.png": png(plot_predictive_bands, census, model_band,
                              title="model trajectories under posterior draws (no "
                                    f"observation noise): median and 5-95 % band; "
                                    f"{coverage_model:.0%} of observations inside"),
        "posterior_predictive.png": png(plot_predictive_bands, census, predictive,
                                        title="posterior predictive (model plus observation "
                                              "noise): median and 5-95 % band; "
                                              f"{coverage:.0%} of observations inside (90 % "
                                              "expected)"),
    }
    # Prior against posterior from the model's own prior draws: the limbs' T_let is a
    # derived quantity (bound minus margin) with no closed-form density.
    prior = cal.prior_draws(4000, settings.seed + 3)
    shown = [*names, *([CAGE_SD_NAME] if draws.cage_sd is not None else [])]
    values = np.column_stack([draws.values, *([draws.cage_sd] if draws.cage_sd is not None
                                              else [])])
    prior_values = np.column_stack([prior[n] for n in shown])
    figures["prior_posterior.png"] = png(plot_prior_posterior, values, shown, prior_values)
    diagnostics["priors"] = {
        name: dict(zip(("family", "mu", "sigma"), cal.prior(name), strict=True))
        | {"mean": float(prior[name].mean()), "sd": float(prior[name].std()),
           "q05": float(np.quantile(prior[name], 0.05)),
           "q95": float(np.quantile(prior[name], 0.95))} for name in shown}
    limbs = [n for n in LIMB_NAMES if n in names]
    if limbs:
        span = draws.data_temperature_range_c  # from the census climates in posterior.nc
        diagnostics["data_temperature_range_c"] = list(span)
        figures["curve_bands.png"] = png(plot_curve_bands, curve_bands(cal, draws, limbs, prior),
                                         CURVE_GRID_C, span)
    return PosteriorArtefact(Manifest("calibrate", to_dict(settings), provenance),
                             figures, diagnostics, idata, summary)


def calibrated_folder(folder: Path, census: Path, params: ParameterSet,
                      quick: Path = Path("quick_posterior")) -> Path:
    """The folder of a calibration to plan with: ``folder`` (``make run``'s, say) if it
    holds one, else ``quick``, calibrated there first if need be (the census, 2 chains of
    100 draws: a minute) and reused after."""
    from .priors import CalibrationSettings

    for candidate in (folder, quick):
        if (candidate / "posterior.nc").exists():
            return candidate
    run_calibrate(CalibrationSettings(draws=100, tune=100, chains=2, seed=0),
                  CensusData.load(census), params, {}, progressbar=False).save(quick)
    return quick


# -- global sensitivity ---------------------------------------------------------------------


@dataclass(frozen=True)
class SensitivitySettings(Settings):
    """Global sensitivity of the outputs to a factor space (SALib)."""

    method: str = option("sobol", "Sobol (first and total order) or Morris screening",
                         choices=("sobol", "morris"))
    n: int = option(1024, "base sample size (Sobol: a power of 2; Morris: trajectories)",
                    minimum=2)
    space: str = option("parameters", "parameters (the 12 dynamic ones, uniform on +-spread), "
                        "posterior (between its 5 and 95 % quantiles; needs --posterior), "
                        "climate (constant T, light, feed) or a factor-space TOML file",
                        metavar="SPACE")
    spread: float = option(PARAMETER_SPREAD, "half-width of the 'parameters' space, "
                           "relative to each value", above=0.0, below=1.0)
    seed: int = option(0, "seed of the sample and of the bootstrap confidence intervals")
    convergence: bool = option(True, "rerun Sobol at 2N and report how much the total-order "
                               "indices moved")


@dataclass(frozen=True, eq=False)
class SensitivityArtefact(Artefact):
    """``sobol.csv`` or ``morris.csv`` (SPEC section 4) and ``sensitivity.json``."""

    STAGE = "sensitivity"
    FILES = (("details", "sensitivity.json"),)
    details: dict
    table_csv: str

    @property
    def method(self) -> str:
        return self.details["method"]

    def rows(self, output: str = "egg_mass_mg_final") -> list[dict]:
        import csv
        import io

        rows = [r for r in csv.DictReader(io.StringIO(self.table_csv)) if r["output"] == output]
        key = "ST" if self.method == "sobol" else "mu_star"
        return sorted(rows, key=lambda r: -float(r[key]))

    def write_files(self, out: Path) -> None:
        super().write_files(out)
        (out / f"{self.method}.csv").write_text(self.table_csv)  # SPEC section 4's name

    @classmethod
    def read_files(cls, folder, manifest, figures):
        declared = cls.read_declared(folder)
        return cls(manifest, figures, **declared,
                   table_csv=read_text(folder / f"{declared['details']['method']}.csv"))


def factor_space(settings: SensitivitySettings, params: ParameterSet,
                 draws: ParameterDraws | None):
    from .sensitivity import FactorSpace

    if settings.space == "parameters":
        return FactorSpace.parameters(params, settings.spread)
    if settings.space == "climate":
        return FactorSpace.climate()
    if settings.space == "posterior":
        if draws is None:
            raise InputError("--space posterior needs --posterior PATH")
        return FactorSpace.posterior(draws.new_cages(settings.seed, stream=3))
    return FactorSpace.load(settings.space)


def run_sensitivity_stage(settings: SensitivitySettings, params: ParameterSet,
                          draws: ParameterDraws | None, provenance: dict[str, str],
                          progress: Progress = None) -> SensitivityArtefact:
    from .sensitivity import run_sensitivity

    space = factor_space(settings, params, draws)
    _say(progress, f"{settings.method} over {len(space.names)} factors ({space.label})")
    result = run_sensitivity(space, params, settings.method, settings.n, settings.seed,
                             check_convergence=settings.convergence)
    details = {"method": settings.method, "n": settings.n, "space": space.label,
               "factors": dict(zip(space.names, space.bounds, strict=True)),
               "simulations": result.n_simulations, "seconds": result.seconds,
               "constant_outputs": list(result.constant_outputs),
               "convergence_max_abs_ST_change_N_to_2N": result.convergence,
               "time_resolved": {k: v.tolist() for k, v in result.time_resolved.items()}}
    figures = {f"{settings.method}_indices.png": png(plot_sensitivity_bars, result),
               "time_resolved.png": png(plot_time_resolved, result)}
    return SensitivityArtefact(Manifest("sensitivity", to_dict(settings), provenance), figures,
                               details, result.to_csv_text())


# -- optimal control ------------------------------------------------------------------------


@dataclass(frozen=True)
class PlanCageOptions(CageOptions):
    """The planned cage, whose feed may be chosen: ``--feed auto`` plans every feed."""

    feed: str = option("water", "liquid offered in the cage (water as in the benchmark), or "
                       "auto: plan each feed and keep the best by the objective with its "
                       "feed cost", choices=(*FEEDS, "auto"))

    def cage(self) -> Cage:
        if self.feed == "auto":
            raise InputError("--feed auto plans each feed in turn: no single cage")
        return super().cage()


@dataclass(frozen=True)
class OptimizeSettings(Settings):
    """One schedule: the paper's OCP (nominal) or a scenario OCP over new cages, with its
    out-of-sample validation (SPEC sections 4, 7, 8)."""

    ocp: OCPSettings = group(OCPSettings, "problem")
    scenarios: str = option("100", "new cages (posterior draw + fresh cage effect) optimised "
                            "over, or auto: grow S = 50, 100, 200, ... until the in-sample "
                            "value lies inside the held-out 95 % CI", metavar="S|auto")
    max_scenarios: int = option(800, "largest S tried by --scenarios auto", minimum=50)
    held_out: int = option(1000, "held-out new cages the plan is validated on", minimum=2,
                           metavar="H")
    gap_replications: int = option(0, "independent scenario sets re-solved for the "
                                   "optimality-gap estimate (multiple replications; 0 skips)",
                                   minimum=0, metavar="K")
    max_extrapolation_c: float | None = option(None, "trust region: temperatures at most C "
                                               "beyond the range of the posterior's data "
                                               "(off: the model's 15-40 C)", minimum=0.0,
                                               unit="C", flag="--max-extrapolation",
                                               metavar="C")
    seed: int = option(0, "seed for choosing the scenarios, their cages and the held-out set")
    cycle: str | None = option(None, "cycle length as a decision: plan every N = MIN..MAX "
                               "days and keep the most egg mass per cage-day, m_e(t_N) / "
                               "(N + D) with the input and feed costs per cage-day (off: "
                               "--days)", metavar="MIN:MAX")
    turnaround_days: int = option(1, "days a cage stands empty between cycles (cleaning and "
                                  "restocking): the D of --cycle", minimum=0, maximum=60,
                                  flag="--turnaround", metavar="D")
    cage: PlanCageOptions = group(PlanCageOptions, "cage")
    feed_costs: FeedCosts = group(FeedCosts, "feed costs (--feed auto)")

    def __post_init__(self):
        object.__setattr__(self, "scenarios", str(self.scenarios))
        super().__post_init__()
        if self.scenarios != "auto" and not (self.scenarios.isdigit()
                                             and int(self.scenarios) >= 1):
            raise InputError(f"--scenarios must be a positive number or auto, got "
                             f"{self.scenarios!r}")
        if self.cycle is not None:
            parse_cycle(self.cycle)
            if self.ocp.cage_starts != (0,):
                raise InputError("--cycle plans one cage: leave out --cage-starts")
            if self.scenarios == "auto" and self.ocp.mode != "nominal":
                raise InputError("--cycle needs a number of --scenarios, not auto")
        if self.scenarios == "auto" and self.ocp.mode == "worst":
            raise InputError("--scenarios auto cannot settle --mode worst: the maximum over S "
                             "scenarios lies below the maximum over more held-out cages for "
                             "every S; give a number of --scenarios")

    @property
    def scenario_count(self) -> int | None:
        """S, or None for ``auto``."""
        return None if self.scenarios == "auto" else int(self.scenarios)


def extrapolation(schedule: Schedule, data_range_c: tuple[float, float] | None) -> dict:
    """How far a schedule leaves the temperatures of the data (SPEC section 4)."""
    if data_range_c is None:
        return {"data_temperature_range_c": None, "days_outside": None, "max_excess_c": None}
    low, high = data_range_c
    excess = np.maximum(schedule.temperature_c - high, low - schedule.temperature_c)
    return {"data_temperature_range_c": [low, high],
            "days_outside": int(np.sum(excess > 1e-6)),
            "max_excess_c": float(max(excess.max(), 0.0))}


def trust_region(settings: OptimizeSettings, data_range_c: tuple[float, float] | None
                 ) -> tuple[float, float] | None:
    """Temperature bounds of ``--max-extrapolation``: the data's range widened by C, within
    the model's 15-40 C."""
    c = settings.max_extrapolation_c
    if c is None:
        return None
    if data_range_c is None:
        raise InputError("--max-extrapolation needs a posterior calibrated on census data "
                         "(--posterior): the data's temperatures set the trust region")
    (t_lo, t_hi), (low, high) = TEMPERATURE_BOUNDS_C, data_range_c
    return max(t_lo, low - c), min(t_hi, high + c)


@dataclass(frozen=True, eq=False)
class PlanArtefact(Artefact):
    """``schedule.csv`` and ``summary.json`` (SPEC section 4)."""

    STAGE = "optimize"
    FILES = (("summary", "summary.json"),)
    summary: dict
    schedule: Schedule

    @property
    def mode(self) -> str:
        return self.summary["mode"]

    @property
    def kind(self) -> str:
        """``plan`` (one cage, given days and feed) or the operations decision it answers:
        ``cycle`` (--cycle), ``feeds`` (--feed auto) or ``room`` (--cage-starts)."""
        s = self.summary
        if "cycle_days" in s:
            return "cycle"
        if s.get("feed_choice") == "auto":
            return "feeds"
        return "room" if len(s.get("cage_starts", [0])) > 1 else "plan"

    @property
    def label(self) -> str:
        """The name evaluation gives this plan (:func:`bsf_robust.evaluate.plan_label`)."""
        return plan_label(self.summary)

    def write_files(self, out: Path) -> None:
        super().write_files(out)
        (out / "schedule.csv").write_text(self.schedule.to_csv_text())

    @classmethod
    def read_files(cls, folder, manifest, figures):
        return cls(manifest, figures, **cls.read_declared(folder),
                   schedule=Schedule.load(folder / "schedule.csv"))

    def named(self) -> NamedSchedule:
        return NamedSchedule(self.label, self.schedule,
                             tuple(self.summary.get("scenarios_used") or ()), self.mode)


def run_optimize(settings: OptimizeSettings, params: ParameterSet,
                 draws: ParameterDraws | None, provenance: dict[str, str],
                 progress: Progress = None, applied: Schedule | None = None) -> PlanArtefact:
    """A plan for one feed, or with ``--feed auto`` for each feed in turn, keeping the one
    of the best objective with its feed cost (the summary lists every feed's result). A feed
    whose plan fails numerically is listed as failed with its message and the others go on;
    :class:`NumericalError` only if no feed is planned successfully.
    ``applied``: the first days, already run (replanning), fixed in every plan."""
    from .errors import NumericalError

    if settings.cage.feed != "auto":
        summary, schedule, figures = _plan_for_feed(settings, params, draws, progress, applied)
    else:
        if applied is not None:
            raise InputError("--feed auto plans a new cage: a running cage's feed is its own")
        plans, failed = {}, {}
        with steps(progress, len(FEEDS), "feeds") as advance:
            for feed in FEEDS:
                try:
                    plans[feed] = _plan_for_feed(replace(settings, cage=replace(
                        settings.cage, feed=feed)), params, draws, progress, None)
                except NumericalError as err:
                    failed[feed] = {"success": False, "error": str(err)}
                    advance(f"feed {feed}: failed ({err}), going on")
                    continue
                advance(f"feed {feed}: objective with its cost "
                        f"{plans[feed][0]['objective_with_feed_cost']:.6g}")
        solved = [f for f in plans if plans[f][0]["success"]]
        if not solved:
            raise NumericalError("no feed could be planned: " + "; ".join(
                f"{f}: {failed[f]['error'] if f in failed else plans[f][0]['solver_status']}"
                for f in FEEDS))
        best = min(solved, key=lambda f: plans[f][0]["objective_with_feed_cost"])
        summary, schedule, figures = plans[best]
        summary = summary | {"feed_choice": "auto", "feeds": {
            f: _feed_row(failed[f] if f in failed else plans[f][0]) for f in FEEDS}}
    return PlanArtefact(Manifest("optimize", to_dict(settings), provenance), figures, summary,
                        schedule)


def _feed_row(summary: dict) -> dict:
    """One feed's line of ``--feed auto``'s table, from its plan's summary or, for a feed
    that failed, ``{"success": False, "error": message}``: every feed keeps a line, a failed
    one with its error and None (JSON has no NaN) for the numbers."""
    row = {key: summary.get(key) for key in (
        "success", "error", "objective", "objective_with_feed_cost", "egg_mass_mg",
        "cycle_days", "egg_mass_per_cage_day", "objective_per_cage_day")}
    row["feed_cost_eur"] = summary.get("feed_cost", {}).get("eur")
    if "held_out" in summary:
        row["held_out_egg_mass_mg"] = summary["held_out"]["egg_mass_mg"]
    return row


def _plan_for_feed(settings: OptimizeSettings, params: ParameterSet,
                   draws: ParameterDraws | None, progress: Progress,
                   applied: Schedule | None) -> tuple[dict, Schedule, dict[str, bytes]]:
    if settings.cycle is not None:
        if applied is not None:
            raise InputError("a cycle search plans whole cycles: replan with a fixed --days")
        return _cycle_plan(settings, params, draws, progress)
    return _plan(settings, params, draws, progress, applied)


def _feed_cost(settings: OptimizeSettings, cage_days: float) -> dict:
    """``summary.json``'s record of the feed's cost over ``cage_days`` stocked cage-days."""
    per_day = getattr(settings.feed_costs, settings.cage.feed)
    return {"eur_per_cage_day": per_day, "cage_days": cage_days, "eur": per_day * cage_days}


def _plan(settings: OptimizeSettings, params: ParameterSet, draws: ParameterDraws | None,
          progress: Progress, applied: Schedule | None
          ) -> tuple[dict, Schedule, dict[str, bytes]]:
    """The nominal optimum always (a warm start of every scenario plan); for a scenario
    mode the plan over new cages, validated on held-out new cages (in sample vs held out,
    with CIs; ``--scenarios auto`` grows S until they agree), optionally its optimality gap,
    and in every summary how far it extrapolates beyond the data's temperatures. For a room
    (``--cage-starts``) also each cage's eggs and the room's under the benchmark climate."""
    from .planning import (
        ScenarioPool,
        auto_sizes,
        nominal_starts,
        optimality_gap,
        plan,
        validate,
    )

    ocp, cage = settings.ocp, settings.cage.cage()
    data_range = draws.data_temperature_range_c if draws is not None else None
    bounds = trust_region(settings, data_range)
    box = ControlBox(bounds, applied)
    theta_in = params.theta(cage)[None, :]
    nominal = optimize(theta_in, replace(ocp, mode="nominal"), progress=progress, box=box)
    extra: dict = {}
    pool = None
    if ocp.mode == "nominal":
        result, used, source = nominal, None, "parameter set"
        if draws is not None:  # in sample: the parameter set; held out: new cages
            pool = ScenarioPool(draws, params, cage, settings.seed, settings.held_out)
            extra = validate(nominal.schedule, theta_in, pool.held_out_theta, ocp,
                             settings.seed).summary(ocp)
    else:
        if draws is None:
            raise InputError(f"--mode {ocp.mode} needs --posterior (or draws from the prior)")
        largest = settings.scenario_count or auto_sizes(settings.max_scenarios)[-1]
        pool = ScenarioPool(draws, params, cage, settings.seed, settings.held_out, largest,
                            grow=settings.scenario_count is None)
        chosen = plan(pool, ocp, settings.scenario_count, settings.max_scenarios,
                      nominal_starts(ocp.n_days, nominal.schedule), box, progress)
        result, used, source = chosen.result, chosen.used.tolist(), \
            f"{draws.source}, new cages"
        theta_in = pool.scenarios(chosen.used)
        rival = validate(nominal.schedule, theta_in, pool.held_out_theta, ocp, settings.seed)
        extra = chosen.validation.summary(ocp) | {
            "scenario_growth": list(chosen.growth), "warnings": list(chosen.warnings),
            "nominal_schedule": rival.summary(ocp)}
        if settings.gap_replications:
            extra["optimality_gap"] = optimality_gap(
                pool, ocp, result.schedule, len(chosen.used), settings.gap_replications,
                nominal_starts(ocp.n_days, nominal.schedule), box)
        for warning in chosen.warnings:
            _say(progress, f"warning: {warning}")
    if len(ocp.cage_starts) > 1:
        extra["room"] = _room(ocp, result.schedule, theta_in, pool)
    cage_days = float(sum(ocp.n_days - day for day in ocp.cage_starts))
    summary = result.summary(used, source) | extra | _common(
        settings, result, data_range, bounds) | {
        "feed_cost": _feed_cost(settings, cage_days),
        "objective_with_feed_cost": result.objective + cage_days
        * settings.feed_costs.objective_units(settings.cage.feed, ocp)}
    sim = Simulator()
    figure = png(plot_trajectories, {
        "benchmark": sim.simulate(Schedule.benchmark(ocp.n_days), params, cage),
        ocp.mode: sim.simulate(result.schedule, params, cage)},
        title=f"{ocp.mode} schedule vs benchmark (simulated with the parameter set)")
    return summary, result.schedule, {"schedule.png": figure}


def _common(settings: OptimizeSettings, result, data_range, bounds) -> dict:
    """The summary entries of every plan: extrapolation, bounds, economics, the cage."""
    return {"extrapolation": extrapolation(result.schedule, data_range),
            "temperature_bounds_c": list(bounds or TEMPERATURE_BOUNDS_C),
            "max_ramp_c": settings.ocp.max_ramp_c, "cage_starts": list(settings.ocp.cage_starts),
            "economics_report": settings.ocp.economics.report(result.schedule, float(np.mean(
                result.egg_mass_mg))), "feed": settings.cage.feed, "n0": settings.cage.n0}


def _room(ocp: OCPSettings, schedule: Schedule, theta_in: np.ndarray, pool) -> dict:
    """A room's eggs per cage under its plan, and the room's under the benchmark climate,
    on the plan's own scenarios and (with a posterior) on the held-out new cages."""
    run = BatchSimulator(ocp.n_days).run
    bench = Schedule.benchmark(ocp.n_days)
    per_cage = [float(eggs[:, -1].mean()) for eggs in ocp.cage_eggs(schedule, theta_in, run)]
    out = {"cages": len(ocp.cage_starts), "egg_mass_mg_per_cage": per_cage,
           "benchmark_egg_mass_mg": float(ocp.judge(bench, theta_in, run)[1].mean())}
    if pool is not None:
        held = pool.held_out_theta
        out["held_out_egg_mass_mg"] = float(ocp.judge(schedule, held, run)[1].mean())
        out["held_out_benchmark_egg_mass_mg"] = float(ocp.judge(bench, held, run)[1].mean())
    return out


def _cycle_plan(settings: OptimizeSettings, params: ParameterSet,
                draws: ParameterDraws | None, progress: Progress
                ) -> tuple[dict, Schedule, dict[str, bytes]]:
    """The cycle length as a decision (:mod:`bsf_robust.operations`): the nominal search
    always, for a scenario mode the search over S new cages warm-started from it too; every
    N's plan and the benchmark climate's judged in eggs per cage-day (with a posterior also
    on the held-out new cages: mean, 95 % CI, 5-95 % band), the best N validated. A failed
    N keeps its row with its message and None for its plan's numbers; the benchmark
    climate's, simulated and not solved, stand in every row."""
    from .operations import FailedCycle, cycle_settings, search_cycles
    from .planning import ScenarioPool, mean_estimate, validate

    ocp, cage, d = settings.ocp, settings.cage.cage(), settings.turnaround_days
    low, high = parse_cycle(settings.cycle)
    data_range = draws.data_temperature_range_c if draws is not None else None
    bounds = trust_region(settings, data_range)
    box = ControlBox(bounds)
    feed_cost = settings.feed_costs.objective_units(cage.feed, ocp)
    theta_in = params.theta(cage)[None, :]
    search = nominal = search_cycles(theta_in, replace(ocp, mode="nominal"), (low, high),
                                     feed_cost=feed_cost, box=box, progress=progress)
    pool, used, source = None, None, "parameter set"
    if draws is not None:
        pool = ScenarioPool(draws, params, cage, settings.seed, settings.held_out,
                            settings.scenario_count if ocp.mode != "nominal" else 0)
    if ocp.mode != "nominal":
        if pool is None:
            raise InputError(f"--mode {ocp.mode} needs --posterior (or draws from the prior)")
        used = pool.scenario_index(settings.scenario_count)
        theta_in, source = pool.scenarios(used), f"{draws.source}, new cages"
        at = {r.settings.n_days: r.schedule for r in nominal.results
              if not isinstance(r, FailedCycle)}
        search = search_cycles(theta_in, ocp, (low, high),
                               lambda n: (at[n],) if n in at else (), feed_cost, box, progress)
    best = search.best(d)
    result = search.results[best]
    n_best = int(search.cycle_days[best])
    rows = search.rows(d)
    for r, row in zip(search.results, rows, strict=True):
        n = r.settings.n_days
        run = BatchSimulator(n).run
        bench = Schedule.benchmark(n)
        row["benchmark_egg_mass_per_cage_day"] = float(
            ocp.judge(bench, theta_in, run)[1].mean() / (n + d))
        if pool is not None:
            held = pool.held_out_theta
            row["held_out"] = dict.fromkeys(("egg_mass_per_cage_day", "egg_mass_per_cage_day_ci",
                                             "egg_mass_per_cage_day_band")) | {
                "benchmark_egg_mass_per_cage_day": float(
                    ocp.judge(bench, held, run)[1].mean() / (n + d))}
            if not isinstance(r, FailedCycle):
                plan_days = ocp.judge(r.schedule, held, run)[1] / (n + d)
                estimate = mean_estimate(plan_days)
                row["held_out"] |= {
                    "egg_mass_per_cage_day": estimate.value,
                    "egg_mass_per_cage_day_ci": list(estimate.ci),
                    "egg_mass_per_cage_day_band": [float(q) for q in np.percentile(
                        plan_days, [5, 95])]}
    bench_key = "benchmark_egg_mass_per_cage_day"
    best_bench = max(rows, key=lambda row: row[bench_key])
    benchmark = {"cycle_days": best_bench["cycle_days"],
                 "egg_mass_per_cage_day": best_bench[bench_key]}
    warnings = []
    if n_best in (low, high) and low < high:
        warnings.append(f"the best cycle, {n_best} days, is at the end of --cycle {low}:{high}: "
                        "widen the range to see whether a "
                        f"{'shorter' if n_best == low else 'longer'} one is better")
    failed = [row["cycle_days"] for row in rows if not row["success"]]
    if failed:
        warnings.append(f"no plan for N = {', '.join(map(str, failed))} days (IPOPT failed; "
                        "see cycle_search): the best is chosen among the other cycle lengths")
    extra: dict = {"warnings": warnings}
    if pool is not None:
        extra |= validate(result.schedule, theta_in, pool.held_out_theta,
                          cycle_settings(ocp, n_best), settings.seed).summary(ocp)
        extra["held_out_egg_mass_per_cage_day"] = rows[best]["held_out"][
            "egg_mass_per_cage_day"]
        held_bench = max(rows, key=lambda row: row["held_out"][bench_key])
        benchmark["held_out"] = {"cycle_days": held_bench["cycle_days"],
                                 "egg_mass_per_cage_day": held_bench["held_out"][bench_key]}
    summary = result.summary(None if used is None else used.tolist(), source) | extra | {
        "cycle_days": n_best, "turnaround_days": d,
        "egg_mass_per_cage_day": rows[best]["egg_mass_per_cage_day"],
        "objective_per_cage_day": rows[best]["objective_per_cage_day"],
        "cycle_search": rows,
        "benchmark_cycle": benchmark, "feed_cost": _feed_cost(settings, float(n_best)),
        # J(N) of operations: the per-cage-day objective, feed cost included.
        "objective_with_feed_cost": rows[best]["objective_per_cage_day"]} | _common(
        settings, result, data_range, bounds)
    for warning in warnings:
        _say(progress, f"warning: {warning}")
    figure = png(plot_cycle_search, rows, d, title=f"{ocp.mode} plans, {cage.feed}: eggs per "
                 "cage-day against cycle length")
    return summary, result.schedule, {"cycle.png": figure}


# -- out-of-sample evaluation ---------------------------------------------------------------


@dataclass(frozen=True)
class EvaluateSettings(Settings):
    """Schedules compared on posterior draws that no optimisation used."""

    draws: int | None = option(None, "use N held-out draws (default all)", minimum=2,
                               metavar="N")
    evpi_draws: int = option(20, "draws for the EVPI estimate, one OCP each (0 skips)",
                             minimum=0, metavar="K")
    seed: int = option(0, "seed of the held-out subset and of the EVPI draws")
    cage: CageOptions = group(CageOptions, "cage")
    execution: Execution = group(Execution, "execution (EVPI optima)")


@dataclass(frozen=True, eq=False)
class EvaluationArtefact(Artefact):
    """``evaluation.json`` (SPEC section 4) and ``value_of_information.json``."""

    STAGE = "evaluate"
    FILES = (("stats", "evaluation.json"), ("value_of_information", "value_of_information.json"))
    stats: dict
    value_of_information: dict


def run_evaluate(settings: EvaluateSettings, schedules: list[NamedSchedule],
                 draws: ParameterDraws, params: ParameterSet, provenance: dict[str, str],
                 progress: Progress = None) -> EvaluationArtefact:
    draws = draws.new_cages(settings.seed, stream=2)  # held out: other draws, other cages
    result = evaluate(schedules, draws, params, settings.cage.cage(), settings.draws,
                      settings.seed, settings.evpi_draws, progress=progress,
                      execution=settings.execution)
    figures = {"egg_mass_distributions.png": png(plot_egg_distributions, result),
               "egg_mass_fan.png": png(plot_fan, result),
               "schedules.png": png(plot_schedules, result.schedules)}
    return EvaluationArtefact(Manifest("evaluate", to_dict(settings), provenance), figures,
                              json.loads(result.to_json()),
                              json.loads(result.value_of_information_json(draws.source)))


# -- commands outside the pipeline: simulate and synth --------------------------------------


@dataclass(frozen=True)
class SimulateSettings(Settings):
    """One cage under a daily schedule (default: the paper's benchmark)."""

    temperature: float = option(25.0, "constant temperature (without --schedule)", unit="C",
                                minimum=15.0, maximum=40.0, metavar="C")
    light: float = option(16.0, "constant light per day (without --schedule)", unit="h",
                          minimum=2.0, maximum=24.0, metavar="H")
    days: int = option(14, "number of days (without --schedule)", minimum=1, maximum=10_000)
    integrator: Integrator = group(Integrator, "integrator")
    cage: CageOptions = group(CageOptions, "cage")


@dataclass(frozen=True)
class SynthSettings(Settings):
    """Synthetic census experiments from the model (SPEC section 3's observation model)."""

    seed: int = option(0, "random seed")
    noise: ObservationNoise = group(ObservationNoise, "observation model")
    response: str | None = option(None, "instead of census data, write response-curve data "
                                  "of this curve", choices=(*LOGAN_CURVES, "light"))

