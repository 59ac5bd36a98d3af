"""The value of the next experiment (SPEC section 10): which cage to run so the plan learns
what its data never reached, and what that is worth.

For a candidate experiment (a cage with its climate schedule, feed and N0) the expected
value of sample information for the decision is

    EVSI = E_y[ max_u E(J(u) | data, y) ] - max_u E(J(u) | data),

y the experiment's census drawn from the predictive of a new cage (a posterior draw, a fresh
cage effect, the observation noise). Since ``E_y[E(J(u0) | data, y)] = E(J(u0) | data)`` for
the current plan u0, EVSI is the mean over outcomes of the paired difference
``E(J(u_y) | data, y) - E(J(u0) | data, y)``, u_y the plan re-optimised under the posterior
given y (warm from u0). In CVaR mode the identity does not hold (CVaR is concave in
mixtures: ``E_y[CVaR(u0 | y)] <= CVaR(u0 | data)``); the paired mean reported is then the
value of changing the plan, ``E_y[CVaR(u0 | y) - CVaR(u_y | y)]``, not the drop in risk that
learning alone brings. Per outcome:

* The posterior given y: the posterior draws weighted by the experiment's likelihood
  (:class:`~bsf_robust.model.observation.ObservationPairs`), its own cage effect integrated
  out (:class:`~bsf_robust.inference.predictive.EffectIntegral`: the log-likelihood at a
  few simulated effects, interpolated in the effect and integrated on a fine grid), Pareto-
  smoothed (:func:`arviz.psislw`; k-hat and the effective sample size reported). Where k-hat
  exceeds ``max_khat`` the weights cannot be trusted and the census plus y is refitted by
  the calibration's Laplace approximation, importance-corrected to the exact posterior
  (:meth:`bsf_robust.inference.calibrate.Calibration.laplace_draws`). On cages far above
  the data that correction's own k-hat is often above the limit too
  (benchmarks/design_refit.py at 38 C: 0.65-0.73; its means NUTS's, its egg-limb sd 64-85 %
  of NUTS's, its plans at most 0.94 mg short of NUTS's): such outcomes are counted as
  ``untrusted``, beside the refits.
* The draws are split, seeded, into a planning half (S new cages resampled by weight) and a
  valuation half (new cages of fixed effects, weighted): a plan is never valued on the
  cages it was fitted to, so EVSI carries the small negative bias of re-optimising on a
  finite sample (its noise floor) rather than an optimistic one. The outcomes' own draws are
  a third, disjoint part (held out means disjoint draws).

EVSI is reported in the plan's objective and in egg mass per future cage, with a 95 % CI
over the outcomes (Student's t), beside the information gain on the curve parameters (the
expected log ratio of their sd before and after, Gaussian: nats), the experiment cage's
own expected eggs against a production cage's (its cost) and the net value for K future
cages, in egg mass and in the expected objective; candidates are ranked by the latter
(:func:`recommend`). Units (candidate x outcome) run on
:func:`bsf_robust.core.parallel.run_units`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace

import numpy as np
from scipy import stats
from scipy.special import logsumexp

from ..core.errors import InputError, NumericalError
from ..core.parallel import Execution, run_units, study_key
from ..core.settings import Settings, group, option, to_dict
from ..inference.posterior import ParameterDraws
from ..inference.predictive import EffectIntegral, experiment_of
from ..inference.priors import LIMB_NAMES, CalibrationSettings
from ..model.census import CensusData, ExperimentDesign
from ..model.equations import TEMPERATURE_BOUNDS_C
from ..model.observation import NoiseDraws, ObservationNoise, measure
from ..model.parameters import CageOptions, ParameterSet
from ..model.schedule import Schedule
from ..model.simulate import BatchSimulator
from .control import EGG, OCPSettings, ScheduleOptimizer, optimize, risk_measure


@dataclass(frozen=True)
class DesignOCPSettings(OCPSettings):
    """The plan the experiment informs: a scenario plan over ``--plan-days`` (``--days`` is
    the experiment's), in mean mode by default: EVSI is then exactly SPEC section 10's
    ``E_y[max_u E(J(u) | data, y)] - max_u E(J(u) | data)``, which CVaR mode is not (see the
    module's docstring)."""

    n_days: int = option(14, "the plan's horizon in days", minimum=1, maximum=366,
                         flag="--plan-days", metavar="N")
    mode: str = option("mean", "mean or cvar (at --alpha): the plan over S new cages whose "
                       "value the experiment may raise (the worst case of a weighted sample "
                       "ignores its weights)", choices=("mean", "cvar"))


@dataclass(frozen=True)
class DesignSettings(Settings):
    """Rank candidate experiments by their EVSI for the plan (SPEC section 10)."""

    ocp: DesignOCPSettings = group(DesignOCPSettings, "the plan")
    days: int = option(14, "days each candidate experiment runs", minimum=2, maximum=60,
                       metavar="N")
    light_h: float = option(12.0, "light of the default candidates", unit="h", minimum=2.0,
                            maximum=24.0, flag="--light", metavar="H")
    cage: CageOptions = group(CageOptions, "the experiment's cage (and the production cage "
                              "it costs)")
    outcomes: int = option(32, "experiment outcomes drawn from the predictive per candidate",
                           minimum=2, metavar="J")
    future_cages: int = option(100, "future production cages the better plan serves (the "
                               "net value's K)", minimum=1, metavar="K")
    scenarios: int = option(100, "new cages each plan is optimised over", minimum=1,
                            metavar="S")
    draws: int = option(2000, "posterior draws weighted per outcome (half plan, half "
                        "value; the outcomes come from others)", minimum=20)
    effect_nodes: int = option(9, "cage effects simulated per draw, between which the "
                               "experiment's likelihood is interpolated", minimum=5)
    max_khat: float = option(0.7, "Pareto k-hat above which an outcome's weights are not "
                             "trusted and its posterior is refitted (Laplace, corrected)",
                             above=0.0)
    refit_draws: int = option(1000, "draws of a refit", minimum=50)
    seed: int = option(0, "seed of the outcomes, the split and the cages")
    execution: Execution = group(Execution, "execution")

    def __post_init__(self):
        super().__post_init__()
        # The experiment's cost compares one cage with one production cage.
        self.ocp.single_cage("the design step")

    def unit_key(self, *inputs: str) -> str:
        """Hash of what a unit's result depends on (not where it runs): these settings and
        the ``inputs`` (texts; the draws are added by :class:`Context`)."""
        return study_key(self, *inputs)


def default_candidates(settings: DesignSettings,
                       data_range_c: tuple[float, float] | None) -> tuple[ExperimentDesign, ...]:
    """One cage each: constant climates inside the data's temperatures (25 C), at their
    hottest and above it in 2 C steps to the model's bound, and two-phase ones (the first
    half at 25 C, then hot: a cage that lays before it is stressed)."""
    hottest = data_range_c[1] if data_range_c is not None else 32.0
    top = TEMPERATURE_BOUNDS_C[1]
    temps = [25.0, hottest, *np.arange(hottest + 2.0, top - 1.0, 2.0)]
    cage, n, light = settings.cage.cage(), settings.days, settings.light_h
    out = [ExperimentDesign(f"constant_{t:g}C", cage, Schedule.constant(float(t), light, n))
           for t in dict.fromkeys(round(t, 1) for t in temps)]
    half = n // 2
    for t in (hottest + 4.0,):
        if t < top:
            out.append(ExperimentDesign(
                f"two_phase_25C_then_{t:g}C", cage,
                Schedule(np.r_[np.full(half, 25.0), np.full(n - half, t)],
                         np.full(n, light))))
    return tuple(out)


def candidates_of(census: CensusData) -> tuple[ExperimentDesign, ...]:
    """Candidate experiments from a file in the census schema (observation cells ignored)."""
    return tuple(ExperimentDesign(e.name, e.cage, e.schedule) for e in census)


def draw_outcome(design: ExperimentDesign, draws: ParameterDraws, noise: NoiseDraws,
                 params: ParameterSet, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """One census (days + 1, 3) the design records in a new cage of the predictive (a draw
    picked at random, a fresh cage effect, that draw's observation noise, no blank cells),
    and that cage's egg mass per day without the noise (what it lays)."""
    k = rng.integers(len(draws))
    truth = draws.subset([k]).with_cage_effects(rng.standard_normal(1), "outcome")
    states = BatchSimulator(design.schedule.n_days).run(truth.theta(params, design.cage),
                                                        design.schedule)
    drawn = noise.subset([k])
    observed = ObservationNoise(missing_fraction=0.0).sample(
        measure(states), rng, drawn.egg_sigma_log, blanks=False,
        death_dispersion=drawn.death_dispersion)[0]
    return observed, states[0, :, EGG]


def psis(log_weights: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Pareto-smoothed normalised importance weights, their k-hat and effective sample
    size (Vehtari et al. 2024, via :func:`arviz.psislw`)."""
    import arviz as az

    log_w = np.where(np.isfinite(log_weights), log_weights, -np.inf)
    if not np.isfinite(log_w).any():
        return np.full(log_w.size, np.nan), np.inf, 0.0
    smoothed, khat = az.psislw(log_w - log_w.max())
    w = np.exp(smoothed - logsumexp(smoothed))
    return w, float(khat), float(1.0 / np.sum(w ** 2))


def inputs_key(settings: DesignSettings, draws: ParameterDraws, noise: NoiseDraws,
               params: ParameterSet, census: CensusData | None,
               calibration: CalibrationSettings | None) -> str:
    """Hash of everything a unit reads: the settings, the draws in the study's order (with
    their cage sd and noise), the parameter set, and the census and calibration settings
    of the refits."""
    digest = hashlib.sha256(settings.unit_key(
        params.theta().tobytes().hex(), "" if census is None else census.to_csv_text(),
        json.dumps(None if calibration is None else to_dict(calibration), sort_keys=True)
    ).encode())
    for part in (draws.values, *noise.arrays(), draws.cage_sd):
        if part is not None:
            digest.update(np.ascontiguousarray(part).tobytes())
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class Context:
    """What every unit of a design study shares (pickled to the workers): the posterior's
    draws split into the weighted set (plan and value halves) and the outcomes' draws, the
    current plan and its valuation cages."""

    settings: DesignSettings
    params: ParameterSet
    weighted: ParameterDraws
    noise: NoiseDraws  # observation noise of the weighted draws
    plan_rows: np.ndarray  # rows of `weighted` that plans are optimised over
    value_rows: np.ndarray  # rows of `weighted` that plans are valued on
    outcome_draws: ParameterDraws
    outcome_noise: NoiseDraws
    current: Schedule  # u0
    census: CensusData | None  # the posterior's census (for refits), or None
    calibration: CalibrationSettings | None
    key: str  # what the units' results depend on: the settings and the draws

    @classmethod
    def of(cls, settings: DesignSettings, draws: ParameterDraws, noise: NoiseDraws,
           params: ParameterSet, census: CensusData | None,
           calibration: CalibrationSettings | None, progress=None) -> Context:
        """Split the valid draws (seeded), and plan u0 on the unweighted planning half."""
        valid = np.flatnonzero(draws.valid(params))
        _, first = np.unique(draws.origin[valid], return_index=True)
        distinct = valid[np.sort(first)]  # one row per source draw: halves never share one
        if distinct.size < 40:
            raise InputError(f"{distinct.size} distinct usable posterior draws: too few to "
                             "weigh outcomes and value plans (sample more draws)")
        order = np.random.default_rng([settings.seed, 21]).permutation(distinct)
        used = min(settings.draws, (2 * order.size) // 3)
        weighted, rest = order[:used], order[used:]
        half = used // 2
        ctx = cls(settings, params, draws.subset(weighted), noise.subset(weighted),
                  np.arange(half), np.arange(half, used), draws.subset(rest), noise.subset(rest),
                  Schedule.benchmark(settings.ocp.n_days), census, calibration,
                  inputs_key(settings, draws.subset(order), noise.subset(order), params, census,
                             calibration))
        uniform = np.full(half, 1.0 / half)
        current = ctx.plan(uniform, None, progress)  # the OCP's default starts
        return replace(ctx, current=current)

    def scenario_theta(self, draws: ParameterDraws, weights: np.ndarray) -> np.ndarray:
        """S new cages by systematic resampling of ``draws`` by weight, with common random
        numbers: one seeded order of the draws, one offset, and each draw's fresh effect
        fixed, for every plan. Uniform weights pick S draws evenly spread in that order; an
        outcome that hardly moves the weights picks the same ones, so its plan is the
        current plan and the paired difference 0 rather than the noise of fitting another
        sample (the bias that made an uninformative experiment look harmful); the slots'
        fresh effects are common too."""
        rng = np.random.default_rng([self.settings.seed, 22])
        order = rng.permutation(len(draws))
        offset = rng.random()
        cumulative = np.cumsum(weights[order])
        points = (np.arange(self.settings.scenarios) + offset) / self.settings.scenarios
        pick = order[np.minimum(np.searchsorted(cumulative, points * cumulative[-1]),
                                len(draws) - 1)]
        # The fresh effect belongs to the slot, not the draw: a heavy draw picked twice is
        # two cages (one effect per draw made its copies one cage, S shrinking to a few).
        z = rng.standard_normal(self.settings.scenarios)
        cages = draws.subset(pick).with_cage_effects(z, draws.source)
        return cages.theta(self.params, self.settings.cage.cage())

    def plan(self, weights: np.ndarray, starts: tuple[Schedule, ...] | None, progress=None
             ) -> Schedule:
        """The plan over S new cages of the planning half by weight: the OCP's own
        multistart (:func:`optimize`)."""
        theta = self.scenario_theta(self.weighted.subset(self.plan_rows), weights)
        return optimize(theta, self.settings.ocp, starts, progress).schedule

    def replan(self, weights: np.ndarray, draws: ParameterDraws) -> Schedule:
        """An outcome's plan: one solve warm from the current plan (where the re-optimised
        plan lies close to it, as for most outcomes, a few iterations), on a solver built
        once per process; the full multistart only where that solve fails."""
        theta = self.scenario_theta(draws, weights)
        key = (self.key, theta.shape[0])
        if key not in _OPTIMIZERS:
            _OPTIMIZERS.clear()
            _OPTIMIZERS[key] = ScheduleOptimizer(self.settings.ocp, theta.shape[0])
        result = _OPTIMIZERS[key].solve(theta, self.current)
        if result.success:
            return result.schedule
        return optimize(theta, self.settings.ocp, (self.current,)).schedule

    def value_theta(self, draws: ParameterDraws | None = None) -> np.ndarray:
        """The valuation cages: each draw a new cage with a seeded fresh effect."""
        draws = self.weighted.subset(self.value_rows) if draws is None else draws
        return draws.new_cages(self.settings.seed, stream=23).theta(
            self.params, self.settings.cage.cage())

    def judge(self, schedule: Schedule, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per valuation cage: the plan's objective (lower is better) and final egg mass."""
        return self.settings.ocp.judge(schedule, theta, BatchSimulator(
            self.settings.ocp.n_days, threads=self.settings.ocp.threads).run)


#: Each process's scenario OCP solver, by context key and S (one at a time).
_OPTIMIZERS: dict[tuple[str, int], ScheduleOptimizer] = {}
#: Each process's :class:`EffectIntegral` of the candidates it has met, by context key.
_INTEGRALS: dict[tuple[str, str], EffectIntegral] = {}


def _integral(ctx: Context, design: ExperimentDesign) -> EffectIntegral:
    """A candidate's :class:`EffectIntegral`, simulated once per process (a worker meets
    many outcomes of one candidate)."""
    key = (ctx.key, design.name)
    if key not in _INTEGRALS:
        if len(_INTEGRALS) >= 4:
            _INTEGRALS.pop(next(iter(_INTEGRALS)))
        _INTEGRALS[key] = EffectIntegral.of(design, ctx.weighted, ctx.params,
                                            ctx.settings.effect_nodes, ctx.settings.ocp.threads)
    return _INTEGRALS[key]


def outcome_value(ctx: Context, c: int, design: ExperimentDesign, j: int) -> dict:
    """One unit: outcome j of candidate c, its posterior, the re-optimised plan and the
    paired difference of the two plans' values under that posterior."""
    s = ctx.settings
    observed, laid = draw_outcome(design, ctx.outcome_draws, ctx.outcome_noise, ctx.params,
                                  np.random.default_rng([s.seed, 24, c, j]))
    log_w = _integral(ctx, design).log_likelihood(observed, ctx.noise.egg_sigma_log,
                                                  ctx.noise.death_dispersion)
    w, khat, ess = psis(log_w)
    # Without the census (a posterior file with no observed_data, or toy draws) there is
    # nothing to refit: the smoothed weights stand, and the outcome counts as untrusted.
    refit = bool(khat > s.max_khat) and ctx.census is not None
    if refit:
        draws, w_all, refit_khat = _refit(ctx, design, observed, c, j)
        half = len(draws) // 2
        plan_draws, value_draws = draws.subset(np.arange(half)), draws.subset(
            np.arange(half, len(draws)))
        w_plan, w_value = _normalised(w_all[:half]), _normalised(w_all[half:])
        before = draws
        w_before = w_all
    else:
        refit_khat = None
        plan_draws = ctx.weighted.subset(ctx.plan_rows)
        value_draws = ctx.weighted.subset(ctx.value_rows)
        w_plan, w_value = _normalised(w[ctx.plan_rows]), _normalised(w[ctx.value_rows])
        before, w_before = ctx.weighted, w
    try:
        plan, failed = ctx.replan(w_plan, plan_draws), None
    except NumericalError as err:
        # Keeping the current plan is what a user whose re-optimisation fails does: this
        # outcome then adds 0, so EVSI stays a lower bound rather than an unknown.
        plan, failed = ctx.current, str(err)
    theta = ctx.value_theta(value_draws)
    (obj_new, eggs_new), (obj_old, eggs_old) = (ctx.judge(u, theta) for u in (plan, ctx.current))
    # A cage whose states overflow under either plan (a refit's tail draw) cannot be valued:
    # it leaves the valuation (one NaN would make the outcome, and the candidate, NaN).
    finite = np.isfinite(obj_new) & np.isfinite(obj_old) & np.isfinite(eggs_new) & \
        np.isfinite(eggs_old)
    if not finite.all():
        w_value = _normalised(np.where(finite, w_value, 0.0))
        obj_new, obj_old, eggs_new, eggs_old = (np.where(finite, v, 0.0) for v in (
            obj_new, obj_old, eggs_new, eggs_old))
    mode, alpha = s.ocp.mode, s.ocp.alpha
    gain = {}
    for name in LIMB_NAMES:
        if name in ctx.weighted.names:
            prior = ctx.weighted.values[:, ctx.weighted.names.index(name)]
            after = before.values[:, before.names.index(name)]
            mean = w_before @ after
            # Unbiased weighted variance (1 / (1 - sum w^2)): at a small ESS the plain one
            # is low and the gain would look larger than it is.
            var_after = w_before @ (after - mean) ** 2 / max(1 - w_before @ w_before, 1e-12)
            spread = prior.var(ddof=1)  # 0 for a parameter the draws hold fixed
            gain[name] = float(0.5 * np.log(spread / max(var_after, 1e-300))) if spread > 0 \
                else 0.0
    return {"candidate": design.name, "outcome": j,
            "evsi_objective": risk_measure(obj_old, mode, alpha, w_value)
            - risk_measure(obj_new, mode, alpha, w_value),
            "evsi_egg_mass_mg": float(w_value @ (eggs_new - eggs_old)),
            # The expected objective's gain: the net value's (the objective's own, CVaR,
            # is not additive over future cages).
            "evsi_mean_objective": float(w_value @ (obj_old - obj_new)),
            "khat": khat, "ess": ess, "refit": refit, "refit_khat": refit_khat,
            "failed_plan": failed, "unvalued_cages": int((~finite).sum()),
            "information_gain": gain,
            "experiment_egg_mass_mg": float(laid[-1]),
            # The experiment cage's own objective (what it lays and its climate, as a
            # plan's), beside a production cage's under the current plan.
            "experiment_objective": float(s.ocp.objectives(design.schedule, laid[None, :])[0]),
            "plan_temperature_c": plan.temperature_c.tolist()}


def _normalised(w: np.ndarray) -> np.ndarray:
    total = w.sum()
    if not total > 0:
        return np.full(w.size, 1.0 / w.size)
    return w / total


#: Each process's refit models (census plus one new cage, its climate, cage and
#: observations as data), by context key and the new cage's days.
_REFITS: dict[tuple[str, int], object] = {}
#: Each process's Laplace mode of the posterior's own census (a point), by context key.
_CENSUS_MODES: dict[str, dict | None] = {}


def _census_mode(ctx: Context) -> dict | None:
    """The Laplace mode of the census the posterior was calibrated on, found once per
    process from the prior centre: the refits start there (a fifth of the time from the
    prior centre's, the same mode to the search's tolerance), and every unit from the same
    point whichever units its process ran before; None where it finds no mode."""
    from ..inference.calibrate import Calibration

    if ctx.key not in _CENSUS_MODES:
        _CENSUS_MODES.clear()
        # Without a mode the refits search from the prior centre, as their own fallback.
        _CENSUS_MODES[ctx.key] = Calibration(ctx.census, ctx.calibration,
                                             ctx.params).mode_point()
    return _CENSUS_MODES[ctx.key]


def _refit(ctx: Context, design: ExperimentDesign, observed: np.ndarray, c: int, j: int
           ) -> tuple[ParameterDraws, np.ndarray, float]:
    """The posterior given the census plus this outcome, by the calibration's Laplace
    approximation corrected by Pareto-smoothed importance weights; draws the model cannot
    simulate (invalid curves) or of no weight are left out (0 x NaN is NaN). One model per
    experiment length and process, the new cage's climate, feed and observations swapped
    per candidate and outcome (:meth:`Calibration.observe`: no recompile); each
    Laplace search starts from the census's own mode (:func:`_census_mode`) with the new
    cage's effect at its prior centre (from the prior centre if the search finds none
    there), so a unit's result does not depend on which units its process ran before
    (serial and parallel studies agree)."""
    from ..inference.calibrate import Calibration

    exp = experiment_of(design, observed)
    census = CensusData((*ctx.census.experiments, exp), ctx.census.provenance,
                        f"{ctx.census.source} + outcome {j} of {design.name}")
    key = (ctx.key, design.schedule.n_days)
    if key not in _REFITS:
        if len(_REFITS) >= 2:
            _REFITS.pop(next(iter(_REFITS)))
        _REFITS[key] = Calibration(census, ctx.calibration, ctx.params, shared=True)
    cal = _REFITS[key]
    cal.observe(census)
    draws, log_w, _ = cal.laplace_draws(ctx.settings.refit_draws,
                                        (ctx.settings.seed * 1000 + c) * 1000 + j,
                                        cal.raveled_start(_census_mode(ctx)))
    w, khat, _ = psis(log_w)
    keep = np.flatnonzero(draws.valid(ctx.params) & (w > 0) & np.isfinite(w))
    return draws.subset(keep), _normalised(w[keep]), khat


def summarise(design: ExperimentDesign, rows: list[dict], settings: DesignSettings,
              production_egg_mass_mg: float, production_objective: float,
              posterior_sd: dict[str, float]) -> dict:
    """A candidate's line of ``design.json``: EVSI with 95 % CIs over its outcomes (t), and
    the net value for K future cages in egg mass and in the plan's objective."""
    def mean_ci(values) -> dict:
        v = np.asarray(values, dtype=float)
        half = stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / np.sqrt(v.size)
        return {"mean": float(v.mean()), "ci": [float(v.mean() - half), float(v.mean() + half)]}

    egg = mean_ci([r["evsi_egg_mass_mg"] for r in rows])
    expected = float(np.mean([r["experiment_egg_mass_mg"] for r in rows]))
    # What the cage would have laid in production over the experiment's days (the plan's
    # egg mass per day of its horizon), less what the experiment's cage lays.
    share = design.schedule.n_days / settings.ocp.n_days
    cost = production_egg_mass_mg * share - expected
    # The same in the objective (lower is better): the experiment cage's objective less a
    # production cage's over as many days (prorated: exact when the experiment runs as
    # long as the plan, the default).
    cost_objective = float(np.mean([r["experiment_objective"] for r in rows])) \
        - production_objective * share
    k = settings.future_cages
    expected_gain = mean_ci([r["evsi_mean_objective"] for r in rows])

    def net(evsi: dict, cost: float) -> dict:
        """K future cages' gain less the experiment's cost, with the gain's CI."""
        return {"mean": k * evsi["mean"] - cost, "ci": [k * c - cost for c in evsi["ci"]]}

    gains = {n: float(np.mean([r["information_gain"][n] for r in rows]))
             for n in rows[0]["information_gain"]}
    return {"name": design.name, "temperature_c": design.schedule.temperature_c.tolist(),
            "light_h": design.schedule.light_h.tolist(), "feed": design.cage.feed,
            "n0": [design.cage.n_female_0, design.cage.n_male_0],
            "days": design.schedule.n_days,
            "evsi_egg_mass_mg": egg,
            "evsi_objective": mean_ci([r["evsi_objective"] for r in rows]),
            "evsi_mean_objective": expected_gain,
            "information_gain": gains,
            "posterior_sd_before": posterior_sd,
            "expected_egg_mass_mg": expected, "cost_egg_mass_mg": cost,
            "future_cages": k,
            "net_value_egg_mass_mg": net(egg, cost),
            "cost_objective": cost_objective,
            "net_value_objective": net(expected_gain, cost_objective),
            "outcomes": len(rows),
            "min_ess": float(min(r["ess"] for r in rows)),
            "median_ess": float(np.median([r["ess"] for r in rows])),
            "max_khat": float(max(r["khat"] for r in rows)),
            "refits": int(sum(r["refit"] for r in rows)),
            "untrusted": int(sum((r["khat"] > settings.max_khat and not r["refit"])
                                 or (r["refit"] and r["refit_khat"] > settings.max_khat)
                                 for r in rows)),
            "max_refit_khat": max((r["refit_khat"] for r in rows if r["refit"]),
                                  default=None),
            "failed_plans": int(sum(r["failed_plan"] is not None for r in rows))}


def recommend(rows: list[dict]) -> tuple[str | None, str]:
    """(recommended, largest EVSI) among :func:`summarise`'s lines: the largest net value
    in the expected objective whose 95 % CI lies above 0 (worth running: the K future
    cages' expected gain beats the experiment's cost with confidence), None if none does;
    and the largest EVSI in the expected objective whatever its CI."""
    positive = [r for r in rows if r["net_value_objective"]["ci"][0] > 0]
    best = max(positive, key=lambda r: r["net_value_objective"]["mean"], default=None)
    largest = max(rows, key=lambda r: r["evsi_mean_objective"]["mean"])
    return (best["name"] if best else None), largest["name"]


def study(settings: DesignSettings, candidates: tuple[ExperimentDesign, ...],
          draws: ParameterDraws, noise: NoiseDraws, params: ParameterSet,
          census: CensusData | None, calibration: CalibrationSettings | None,
          store=None, progress=None) -> dict:
    """EVSI of every candidate (``design.json``'s content): ``candidates``,
    ``recommended`` (the largest net value in the plan's objective for the K future cages
    whose 95 % CI lies above 0; None if none does) and ``largest_evsi`` (whatever its CI),
    plus the current plan and its production cage's expected eggs and objective. The
    ranking is in the expected objective, the plan's criterion in mean mode (the default):
    egg mass alone leaves out the running eggs' weight and the climate's cost; in CVaR mode
    the plan's own risk measure (``evsi_objective``) is reported beside it but does not add
    up over future cages."""
    if not candidates:
        raise InputError("no candidate experiments")
    names = [d.name for d in candidates]
    if len(set(names)) != len(names):
        raise InputError("candidate experiments need distinct names")
    ctx = Context.of(settings, draws, noise, params, census, calibration, progress)
    # The key comes from the settings as given; the units run on their own threads.
    unit_ctx = replace(ctx, settings=replace(settings,
                                             ocp=settings.ocp.for_units(settings.execution)))
    units = [(f"{d.name}_{j:03d}", (unit_ctx, c, d, j)) for c, d in enumerate(candidates)
             for j in range(settings.outcomes)]
    digest = hashlib.sha256(ctx.key.encode())
    for d in candidates:
        digest.update(json.dumps([d.name, d.cage.feed, d.cage.n_female_0, d.cage.n_male_0,
                                  d.schedule.temperature_c.tolist(),
                                  d.schedule.light_h.tolist()]).encode())
    done = run_units(outcome_value, units, settings.execution,
                     None if store is None else store / digest.hexdigest()[:16], progress)
    objectives, eggs = ctx.judge(ctx.current, ctx.value_theta())
    production, production_objective = float(eggs.mean()), float(objectives.mean())
    sd = {n: float(ctx.weighted.values[:, ctx.weighted.names.index(n)].std())
          for n in LIMB_NAMES if n in ctx.weighted.names}
    rows = [summarise(d, [done[f"{d.name}_{j:03d}"] for j in range(settings.outcomes)],
                      settings, production, production_objective, sd)
            for d in candidates]
    best, largest = recommend(rows)
    return {"candidates": rows, "recommended": best, "largest_evsi": largest,
            "current_plan_temperature_c": ctx.current.temperature_c.tolist(),
            "current_plan_light_h": ctx.current.light_h.tolist(),
            "production_egg_mass_mg": production,
            "production_objective": production_objective,
            "weighted_draws": len(ctx.weighted), "outcome_draws": len(ctx.outcome_draws),
            "mode": settings.ocp.mode, "alpha": settings.ocp.alpha,
            "outcomes": list(done.values())}
