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
  smoothed (:func:`arviz.psislw`; k-hat and the effective sample size reported). Weights
  are trusted where k-hat is at most ``max_khat`` and the ESS at least ``min_ess``
  (:meth:`OutcomePosterior.trusted`); others are refitted (``refit``, the default): the
  census plus y by the calibration's Laplace approximation, importance-corrected to the
  exact posterior (:meth:`bsf_robust.inference.refit.Refit.corrected`), and
  the outcome is then valued, judged and reported (k-hat, ESS) on the refit's weights. On
  cages far above the data that correction's own k-hat is often above the limit too
  (benchmarks/design_refit.py at 38 C: 0.65-0.73; its means NUTS's, its egg-limb sd 64-85 %
  of NUTS's, its plans at most 0.94 mg short of NUTS's): such outcomes are counted as
  ``untrusted``, beside the refits, as are those not refitted (``--no-refit``, no census)
  and those whose refit left no usable draws (they keep their smoothed weights).
* The draws are split, seeded, into a planning half (S new cages resampled by weight) and a
  valuation half (new cages of fixed effects, weighted): a plan is never valued on the
  cages it was fitted to, so EVSI carries the small negative bias of re-optimising on a
  finite sample (its noise floor) rather than an optimistic one. The outcomes' own draws are
  a third, disjoint part (held out means disjoint draws).
* The information gain on each curve parameter: the log ratio of its sd before and after y
  (Gaussian: nats), both in the same approximation: the study's draws unweighted and
  weighted, or for a refitted outcome the Laplace approximation of the census alone
  (:class:`CensusLaplace`) and of the census plus y.

EVSI is reported in the plan's objective and in egg mass per future cage, beside the
information gain, the experiment cage's own expected eggs against a production cage's (its
cost) and the net value for K future cages, in egg mass and in the expected objective, all
per outcome and averaged over them, each with a 95 % CI that holds the Monte Carlo error of
the outcomes and of the valuation cages every outcome shares (:func:`summarise`) and, with
``plan_replications`` R of 2 or more, of the current plan u0 (:func:`replicated_estimate`):
u0 is itself a sample-average solution on a seeded planning half and its S cages, and what
an experiment can gain depends on it. The study then splits the draws R times
(:meth:`Context.of`: each replication its own weighted draws and planning and valuation
halves, its own outcomes' draws, scenario and valuation cages, and its own u0 by the OCP's
multistart: R - 1 solves more, and each candidate's integrated likelihood simulated per
replication) and deals the J outcomes among them in turn, each re-optimised warm from its
replication's u0: the CIs are then conditional on the posterior's draws alone. With R = 1
they are conditional on u0 and its planning cages (design.json's
``intervals_conditional_on`` says which). Candidates are ranked by the net value in the
expected objective (:func:`recommend`).
Units (candidate x outcome) run on :func:`bsf_robust.core.parallel.run_units`, on every
core by default (:class:`DesignExecution`).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, replace

import numpy as np

from ..core.errors import InputError, NumericalError
from ..core.estimates import Estimate, t_critical, t_half_width
from ..core.jsonform import JsonRecord
from ..core.parallel import Execution, run_units, study_key
from ..core.settings import Settings, group, option, to_dict
from ..inference.posterior import ParameterDraws
from ..inference.predictive import EffectIntegral, experiment_of
from ..inference.priors import LIMB_NAMES, CalibrationSettings
from ..inference.refit import psis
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
class DesignExecution(Execution):
    """Where a design study's units run: on every core by default (``workers`` 0), since a
    study is tens to hundreds of independent re-optimisations (32 outcomes of one candidate
    on a 1,000-draw posterior: 510 s serially, 241 s on 2 workers) and a user expects a
    tool to use the machine; the other stages' studies keep :class:`Execution`'s default.
    Results do not depend on the workers (each unit is seeded and starts from the same
    points whichever process runs it)."""

    workers: int = option(0, "local processes for the outcomes (0: one per core)",
                          minimum=0, metavar="N")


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
    plan_replications: int = option(3, "independent splits of the draws, each with its own "
                                    "current plan (a multistart solve), its own weighted "
                                    "draws and every R-th outcome: EVSI's CI then holds the "
                                    "current plan's Monte Carlo error (1: conditional on "
                                    "it; at most J / 2, two outcomes each)", minimum=1,
                                    metavar="R")
    future_cages: int = option(100, "future production cages the better plan serves (the "
                               "net value's K)", minimum=1, metavar="K")
    scenarios: int = option(100, "new cages each plan is optimised over", minimum=1,
                            metavar="S")
    draws: int = option(2000, "posterior draws weighted per outcome (half plan, half "
                        "value; the outcomes come from others)", minimum=20)
    effect_nodes: int = option(15, "cage effects simulated per draw, between which the "
                               "experiment's likelihood is interpolated", minimum=5)
    max_khat: float = option(0.7, "Pareto k-hat above which an outcome's weights are not "
                             "trusted (refitted where --refit)", above=0.0)
    min_ess: float = option(100.0, "effective sample size below which an outcome's weights "
                            "are not trusted (refitted where --refit): each half then has "
                            "under 50 effective draws, a weighted mean's Monte Carlo error "
                            "over 14 % of its sd", minimum=1.0)
    refit: bool = option(True, "refit the posterior of an outcome whose weights are not "
                         "trusted (Laplace, corrected); off, such outcomes are valued on "
                         "their smoothed weights and counted untrusted")
    refit_draws: int = option(1000, "draws of a refit", minimum=50)
    seed: int = option(0, "seed of the outcomes, the split, the cages and the bootstrap")
    execution: DesignExecution = group(DesignExecution, "execution")

    def __post_init__(self):
        super().__post_init__()
        # The experiment's cost compares one cage with one production cage.
        self.ocp.single_cage("the design step")

    def unit_key(self, *inputs: str) -> str:
        """Hash of what a unit's result depends on (not where it runs): these settings and
        the ``inputs`` (texts; the draws are added by :class:`Context`)."""
        return study_key(self, *inputs)

    def replications(self) -> int:
        """The planning splits a study uses: ``plan_replications``, at most ``outcomes // 2``
        (each replication's interval needs two outcomes; design.json reports the number
        used)."""
        return max(1, min(self.plan_replications, self.outcomes // 2))


def _seeds(seed: int, stream: int, replication: int) -> list[int]:
    """A seed stream of planning replication ``replication``: replication 0's is the
    study's own (a study of one replication draws what it drew before replications)."""
    return [seed, stream] if replication == 0 else [seed, stream, replication]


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
    # What the units' results depend on: the settings and the draws; the same for every
    # planning replication (the per-process caches of solvers and refits, which depend on
    # neither the split nor the plan, hold across them).
    key: str
    # The study's split of the draws (:meth:`of`); the store keys its units by it.
    replication: int = 0

    @classmethod
    def of(cls, settings: DesignSettings, draws: ParameterDraws, noise: NoiseDraws,
           params: ParameterSet, census: CensusData | None,
           calibration: CalibrationSettings | None, progress=None,
           replication: int = 0) -> Context:
        """Planning replication ``replication`` of the study: the valid draws split (seeded
        by the study and the replication; replication 0's is the study's split before
        replications) into the weighted draws, halved into a planning and a valuation half,
        and the outcomes' draws, with its own streams of scenario and valuation cages, and
        its current plan u0 by the OCP's multistart on the unweighted planning half. Every
        replication of a study has the same ``key`` (its units' store keys name the
        replication). Raises :class:`NumericalError` where no start converges."""
        valid = np.flatnonzero(draws.valid(params))
        _, first = np.unique(draws.origin[valid], return_index=True)
        distinct = valid[np.sort(first)]  # one row per source draw: halves never share one
        if distinct.size < 40:
            raise InputError(f"{distinct.size} distinct usable posterior draws: too few to "
                             "weigh outcomes and value plans (sample more draws)")
        study_order = np.random.default_rng([settings.seed, 21]).permutation(distinct)
        order = (study_order if replication == 0 else np.random.default_rng(
            _seeds(settings.seed, 21, replication)).permutation(distinct))
        used = min(settings.draws, (2 * order.size) // 3)
        weighted, rest = order[:used], order[used:]
        half = used // 2
        ctx = cls(settings, params, draws.subset(weighted), noise.subset(weighted),
                  np.arange(half), np.arange(half, used), draws.subset(rest), noise.subset(rest),
                  Schedule.benchmark(settings.ocp.n_days), census, calibration,
                  inputs_key(settings, draws.subset(study_order), noise.subset(study_order),
                             params, census, calibration), replication)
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
        rng = np.random.default_rng(_seeds(self.settings.seed, 22, self.replication))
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
        """The valuation cages: each draw a new cage with a seeded fresh effect (a stream
        per planning replication)."""
        draws = self.weighted.subset(self.value_rows) if draws is None else draws
        stream = 23 if self.replication == 0 else 2300 + self.replication
        return draws.new_cages(self.settings.seed, stream=stream).theta(
            self.params, self.settings.cage.cage())

    def judge(self, schedule: Schedule, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per valuation cage: the plan's objective (lower is better) and final egg mass."""
        return self.settings.ocp.judge(schedule, theta, BatchSimulator(
            self.settings.ocp.n_days, threads=self.settings.ocp.threads).run)


#: Each process's scenario OCP solver, by context key and S (one at a time).
_OPTIMIZERS: dict[tuple[str, int], ScheduleOptimizer] = {}
#: Each process's :class:`EffectIntegral` of the candidates it has met, by context key and
#: planning replication.
_INTEGRALS: dict[tuple[str, str], EffectIntegral] = {}


def _integral(ctx: Context, design: ExperimentDesign) -> EffectIntegral:
    """A candidate's :class:`EffectIntegral`, simulated once per process (a worker meets
    many outcomes of one candidate)."""
    key = (ctx.key, ctx.replication, design.name)  # each replication weighs its own draws
    if key not in _INTEGRALS:
        if len(_INTEGRALS) >= 4 * ctx.settings.replications():
            _INTEGRALS.pop(next(iter(_INTEGRALS)))
        _INTEGRALS[key] = EffectIntegral.of(design, ctx.weighted, ctx.params,
                                            ctx.settings.effect_nodes, ctx.settings.ocp.threads)
    return _INTEGRALS[key]


@dataclass(frozen=True)
class OutcomePosterior:
    """An outcome's posterior as weighted draws: the study's weighted draws under the
    outcome's Pareto-smoothed importance weights, or a refit's corrected Laplace draws;
    ``khat`` and ``ess`` are those of these weights (the ones the outcome is valued on),
    ``variance_before`` each curve parameter's variance before the outcome in the same
    approximation (the information gain's baseline: like with like), None where that
    approximation has no usable draws."""

    draws: ParameterDraws
    weights: np.ndarray  # normalised over `draws`
    khat: float
    ess: float
    plan_rows: np.ndarray
    value_rows: np.ndarray
    variance_before: dict[str, float] | None

    def trusted(self, settings: DesignSettings) -> bool:
        """Whether these weights can be trusted: k-hat at most ``max_khat`` (their tail
        is finite enough for the estimates to converge) and an effective sample size of
        at least ``min_ess`` (a k-hat below 0 with 54 effective draws of 400 is a small
        sample, not a good one). A NaN or infinite k-hat is not trusted."""
        return bool(self.khat <= settings.max_khat and self.ess >= settings.min_ess)

    def information_gain(self) -> dict[str, float | None]:
        """Per curve parameter: the log ratio of its sd before and after the outcome
        (Gaussian: nats), both in this posterior's approximation; 0 for a parameter the
        draws hold fixed, None without a baseline."""
        gain = {}
        for name in LIMB_NAMES:
            if name not in self.draws.names:
                continue
            before = None if self.variance_before is None else self.variance_before[name]
            after = weighted_variance(self.draws.values[:, self.draws.names.index(name)],
                                      self.weights)
            gain[name] = (None if before is None else 0.0 if before <= 0 else
                          float(0.5 * np.log(before / max(after, 1e-300))))
        return gain


def weighted_variance(values: np.ndarray, weights: np.ndarray) -> float:
    """The unbiased weighted variance (``1 / (1 - sum w^2)``, ``weights`` normalised): at a
    small ESS the plain one is low and an information gain would look larger than it is."""
    mean = weights @ values
    return float(weights @ (values - mean) ** 2 / max(1 - weights @ weights, 1e-12))


def _variances(draws: ParameterDraws, weights: np.ndarray) -> dict[str, float]:
    """Each curve parameter's weighted variance (:func:`weighted_variance`)."""
    return {n: weighted_variance(draws.values[:, draws.names.index(n)], weights)
            for n in LIMB_NAMES if n in draws.names}


def outcome_value(ctx: Context, c: int, design: ExperimentDesign, j: int) -> dict:
    """One unit: outcome j of candidate c, its posterior, the re-optimised plan and the
    paired difference of the two plans' values under that posterior, with the per-cage
    values it is the weighted mean of (``valuation``: :func:`summarise` resamples the
    valuation cages from them)."""
    s = ctx.settings
    observed, laid = draw_outcome(design, ctx.outcome_draws, ctx.outcome_noise, ctx.params,
                                  np.random.default_rng([s.seed, 24, c, j]))
    log_w = _integral(ctx, design).log_likelihood(observed, ctx.noise.egg_sigma_log,
                                                  ctx.noise.death_dispersion)
    smoothed = psis(log_w)
    w, khat, ess = smoothed.weights, smoothed.khat, smoothed.ess
    uniform = np.full(len(ctx.weighted), 1.0 / len(ctx.weighted))
    importance = OutcomePosterior(ctx.weighted, w, khat, ess, ctx.plan_rows, ctx.value_rows,
                                  _variances(ctx.weighted, uniform))
    posterior, refit_failed = importance, False
    # Without the census (a posterior file with no observed_data, or toy draws), or with
    # --no-refit, the smoothed weights stand and the outcome counts as untrusted; so does
    # one whose refit has no usable draws (it keeps its smoothed weights, flagged).
    if not importance.trusted(s) and s.refit and ctx.census is not None:
        refitted = _refit(ctx, design, observed, c, j)
        refit_failed = refitted is None
        posterior = importance if refitted is None else refitted
    plan_draws = posterior.draws.subset(posterior.plan_rows)
    value_draws = posterior.draws.subset(posterior.value_rows)
    w_plan = _normalised(posterior.weights[posterior.plan_rows])
    w_value = _normalised(posterior.weights[posterior.value_rows])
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
    return {"candidate": design.name, "outcome": j,
            "evsi_objective": risk_measure(obj_old, mode, alpha, w_value)
            - risk_measure(obj_new, mode, alpha, w_value),
            "evsi_egg_mass_mg": float(w_value @ (eggs_new - eggs_old)),
            # The expected objective's gain: the net value's (the objective's own, CVaR,
            # is not additive over future cages).
            "evsi_mean_objective": float(w_value @ (obj_old - obj_new)),
            # The weights valued on (a refit's where one is used), and the importance
            # weights the outcome started from.
            "khat": posterior.khat, "ess": posterior.ess, "trusted": posterior.trusted(s),
            "importance_khat": khat, "importance_ess": ess,
            "refit": posterior is not importance, "refit_failed": refit_failed,
            "failed_plan": failed, "unvalued_cages": int((~finite).sum()),
            "information_gain": posterior.information_gain(),
            "experiment_egg_mass_mg": float(laid[-1]),
            # The experiment cage's own objective (what it lays and its climate, as a
            # plan's), beside a production cage's under the current plan.
            "experiment_objective": float(s.ocp.objectives(design.schedule, laid[None, :])[0]),
            "plan_temperature_c": plan.temperature_c.tolist(),
            # Per valuation cage (in the order of their fresh effects): its weight and the
            # two plans' values; unvalued cages weigh 0.
            "valuation": {"weight": w_value.tolist(), "objective_new": obj_new.tolist(),
                          "objective_old": obj_old.tolist(),
                          "egg_gain_mg": (eggs_new - eggs_old).tolist()}}


def _normalised(w: np.ndarray) -> np.ndarray:
    total = w.sum()
    if not total > 0:
        return np.full(w.size, 1.0 / w.size)
    return w / total


#: Each process's refit engines (census plus one new cage, its climate, cage and
#: observations as data), by context key and the new cage's days.
_REFITS: dict[tuple[str, int], object] = {}
#: Each process's Laplace approximation of the posterior's own census, by context key.
_CENSUS_LAPLACE: dict[str, CensusLaplace] = {}
#: The seed of the census's own Laplace draws: beyond every refit's
#: ``(seed * 1000 + c) * 1000 + j`` of the study's seeds.
_CENSUS_DRAWS_SEED = 2 ** 40


@dataclass(frozen=True)
class CensusLaplace:
    """The calibration's Laplace approximation of the census the posterior was calibrated
    on: its mode (a point; None where none is found), where every refit starts, and each
    curve parameter's variance under its corrected draws (None where it has no usable
    draws): the information gain's "before" for a refitted outcome, the same
    approximation as the refit's "after" (against NUTS's spread a refit's narrower one,
    64-85 % of NUTS's sd on the egg limb above the data, added 0.16-0.45 nats per
    refitted outcome from the approximation alone)."""

    mode: dict | None
    variance: dict[str, float] | None


def _census_laplace(ctx: Context) -> CensusLaplace:
    """The census's :class:`CensusLaplace`, found once per process from the prior centre
    (a refit from its mode takes a fifth of the time from the prior centre's, the same mode
    to the search's tolerance) and drawn with a fixed seed: every unit sees the same one
    whichever units its process ran before."""
    from ..inference.calibrate import Calibration
    from ..inference.refit import Refit

    if ctx.key not in _CENSUS_LAPLACE:
        _CENSUS_LAPLACE.clear()
        refit = Refit(Calibration(ctx.census, ctx.calibration, ctx.params))
        mode = refit.mode_point()
        # Without a mode the refits search from the prior centre, as their own fallback.
        corrected = refit.corrected(ctx.settings.refit_draws,
                                    _CENSUS_DRAWS_SEED + ctx.settings.seed,
                                    refit.raveled_start(mode))
        _CENSUS_LAPLACE[ctx.key] = CensusLaplace(
            mode, None if corrected is None else _variances(corrected.draws, corrected.weights))
    return _CENSUS_LAPLACE[ctx.key]


def _refit(ctx: Context, design: ExperimentDesign, observed: np.ndarray, c: int, j: int
           ) -> OutcomePosterior | None:
    """The posterior given the census plus this outcome, by the calibration's Laplace
    approximation corrected by Pareto-smoothed importance weights (:meth:`Refit.corrected
    <bsf_robust.inference.refit.Refit.corrected>`), its first half planned on and its second
    valued on; None where no usable draws are left. One model per experiment length and
    process, the new cage's climate, feed and observations swapped per candidate and outcome
    (:meth:`Refit.observe <bsf_robust.inference.refit.Refit.observe>`: no recompile); each
    Laplace search starts from the census's own mode (:func:`_census_laplace`) with the new
    cage's effect at its prior centre (from the prior centre if the search finds none
    there), so a unit's result does not depend on which units its process ran before
    (serial and parallel studies agree)."""
    from ..inference.calibrate import Calibration
    from ..inference.refit import Refit

    exp = experiment_of(design, observed)
    census = CensusData((*ctx.census.experiments, exp), ctx.census.provenance,
                        f"{ctx.census.source} + outcome {j} of {design.name}")
    key = (ctx.key, design.schedule.n_days)
    if key not in _REFITS:
        if len(_REFITS) >= 2:
            _REFITS.pop(next(iter(_REFITS)))
        _REFITS[key] = Refit(Calibration(census, ctx.calibration, ctx.params, shared=True))
    refit = _REFITS[key]
    refit.observe(census)
    baseline = _census_laplace(ctx)
    corrected = refit.corrected(ctx.settings.refit_draws,
                                (ctx.settings.seed * 1000 + c) * 1000 + j,
                                refit.raveled_start(baseline.mode))
    if corrected is None:
        return None
    half = len(corrected.draws) // 2
    return OutcomePosterior(corrected.draws, corrected.weights, corrected.khat, corrected.ess,
                            np.arange(half), np.arange(half, len(corrected.draws)),
                            baseline.variance)


#: Bootstrap replicates of the valuation cages (:func:`summarise`): the variance they
#: estimate to about 4.5 % (sqrt(2 / B)); a fraction of a second per candidate in mean
#: mode, about ten seconds for 32 outcomes on 1,000 cages in CVaR mode.
BOOTSTRAP_REPLICATES = 1000


@dataclass(frozen=True)
class Production:
    """The current plan's production cage on the study's valuation cages (unweighted, in
    the order of their fresh effects): per cage its objective and final egg mass. Their
    means are what the experiment's cage does not give, the same for every outcome."""

    objective: np.ndarray
    egg_mass_mg: np.ndarray


def _resampled_means(counts: np.ndarray, weights: np.ndarray, values: np.ndarray,
                     own: np.ndarray) -> np.ndarray:
    """(B, J) each outcome's weighted mean of its ``values`` on each replicate's cages:
    ``counts`` (B, slots) per valuation slot, ``weights`` and ``values`` (J, slots) per
    outcome (0 past an outcome's own cages), the weights renormalised on the resampled
    cages; ``own`` (J,), the means on the cages as drawn, where a replicate leaves an
    outcome none of positive weight."""
    num, den = counts @ (weights * values).T, counts @ weights.T
    return np.where(den > 0, num / np.where(den > 0, den, 1.0), own)


def _resampled_risks(counts: np.ndarray, valuation: dict, mode: str, alpha: float,
                     own: float) -> np.ndarray:
    """(B,) an outcome's EVSI in the plan's risk measure on each replicate's cages, in CVaR
    mode (each replicate's CVaR of the two plans, sorted afresh)."""
    w, new, old = (valuation[k] for k in ("weight", "objective_new", "objective_old"))
    out = np.full(counts.shape[0], own)
    for b, slot_counts in enumerate(counts[:, :w.size]):
        weights = slot_counts * w
        if weights.sum() > 0:
            out[b] = (risk_measure(old, mode, alpha, weights)
                      - risk_measure(new, mode, alpha, weights))
    return out


def two_way_estimate(values: np.ndarray, replicates: np.ndarray) -> dict:
    """The mean over outcomes of per-outcome ``values`` with its 95 % CI, counting both
    sources of its Monte Carlo error. The outcomes are independent given the valuation
    cages: the variance of their values over J (Student's t's), which also holds the noise
    of each outcome's own weighting of the cages. The cages are shared: they move every
    outcome's value together, which the outcomes' spread cannot show; that part is the
    mean covariance between two different outcomes' values over the bootstrap
    ``replicates`` (B, J) (the cages resampled, the outcomes held), ``(J var(mean) -
    mean(var)) / (J - 1)``: the replicates' variance of the mean over outcomes less each
    outcome's own, already counted (counted twice, it widened the intervals of a nil
    experiment valued on 20 cages by 7 %). Student's t on the outcomes' J - 1 degrees of
    freedom of the total (the cages' part has hundreds). ``se``, ``se_outcomes`` and
    ``se_valuation_cages`` report the parts."""
    v = np.asarray(values, dtype=float)
    n = v.size
    se_outcomes = float(v.std(ddof=1) / np.sqrt(n))
    shared = (n * replicates.mean(axis=1).var(ddof=1)
              - replicates.var(axis=0, ddof=1).mean()) / (n - 1)
    se_cages = float(np.sqrt(max(shared, 0.0)))
    se = float(np.hypot(se_outcomes, se_cages))
    mean = float(v.mean())
    half = t_half_width(se * np.sqrt(n), n)
    return {**Estimate(mean, (mean - half, mean + half), n).as_dict(), "se": se,
            "se_outcomes": se_outcomes, "se_valuation_cages": se_cages}


def replicated_estimate(lines: list[dict]) -> dict:
    """The mean over R planning replications of their :func:`two_way_estimate` ``lines``
    with its 95 % CI, counting the current plan's Monte Carlo error beside the outcomes'
    and the valuation cages' (a two-stage, replicated sample-average estimate).

    Replication r's mean m_r has, given its current plan u0_r (and its planning cages),
    the variance v_r that its line estimates (``se`` squared: outcomes and valuation
    cages). Over the replications, independent given the study's draws, ``Var(m_r) = s_b^2
    + E[v_r]``, s_b^2 the variance over planning splits of m_r's expectation given u0_r (a
    worse u0 leaves more to gain): the current plan's error, which no line can show. The
    mean of the R values has variance ``(s_b^2 + E[v]) / R``, estimated by the one-way
    random-effects decomposition (method of moments): ``s_b^2 = max(s^2 - v, 0)``, s^2 the
    replications' sample variance of m_r and v the mean of the v_r, so ``se^2 = max(s^2, v)
    / R``. Student's t takes the replications' R - 1 degrees of freedom where the between
    part is present (s^2 > v: se is then the replications' own spread, the batch-means
    interval of replicated SAA, Mak, Morton and Wood 1999), else the outcomes' J - R (the
    lines' pooled). On synthetic replications of known between and within variance
    (normal; R = 3, 5-10 outcomes each; s_b / s_w from 0 to 5) the interval covers 93-97 %;
    the batch-means interval alone covers 95 % but is up to 1.7 x as wide where u0's error
    is small; Satterthwaite's degrees of freedom covered 88-96 %; R = 2 covers 86-97 %.
    Where u0 sometimes lands in a poor optimum the m_r are heavy-tailed and three rarely
    show the tail (a toy study's independent reruns: 83-90 %, against 50 % conditional on
    u0; benchmarks/design_plan_replications_heavy.json). The study deals its J outcomes
    among the R replications rather than J to each: for R - 1 multistart solves more, the
    mean's variance is ``s_b^2 / R + s_o^2 / J + s_c^2 / R`` (s_o^2 an outcome's, s_c^2 the
    valuation cages'), against ``s_b^2 + s_o^2 / J + s_c^2`` with one.

    ``se_outcomes``, ``se_valuation_cages`` and ``se_plan_replications`` are the parts of
    ``se`` (their squares add up to its); ``by_plan_replication`` holds the lines, each
    conditional on its u0. One line is returned as it is, ``se_plan_replications`` None
    (not estimable: the CI is conditional on u0)."""
    if len(lines) == 1:
        return {**lines[0], "se_plan_replications": None}
    r = len(lines)
    means = np.array([line["mean"] for line in lines])
    within = float(np.mean([line["se"] ** 2 for line in lines]))
    spread = float(means.var(ddof=1))
    between = max(spread - within, 0.0)
    se = float(np.sqrt((within + between) / r))
    n = int(sum(line["n"] for line in lines))
    df = r - 1 if spread > within else n - r
    mean = float(means.mean())
    half = t_critical(df) * se

    def part(key: str) -> float:
        return float(np.sqrt(np.mean([line[key] ** 2 for line in lines]) / r))

    return {**Estimate(mean, (mean - half, mean + half), n).as_dict(), "se": se,
            "se_outcomes": part("se_outcomes"),
            "se_valuation_cages": part("se_valuation_cages"),
            "se_plan_replications": float(np.sqrt(between / r)),
            "degrees_of_freedom": df, "by_plan_replication": lines}


def _replication_lines(rows: list[dict], settings: DesignSettings, production: Production,
                       share: float, replication: int) -> dict[str, dict]:
    """One planning replication's :func:`two_way_estimate` of each of :func:`summarise`'s
    quantities, on its outcomes ``rows`` and its current plan's ``production`` cage, the
    bootstrap of its valuation cages seeded by the replication."""
    k = settings.future_cages
    mode, alpha = settings.ocp.mode, settings.ocp.alpha
    valuations = [{key: np.asarray(v) for key, v in r["valuation"].items()} for r in rows]
    slots = max(production.objective.size, *(v["weight"].size for v in valuations))
    counts = np.random.default_rng(_seeds(settings.seed, 25, replication)).poisson(
        1.0, (BOOTSTRAP_REPLICATES, slots)).astype(float)
    cages = counts[:, :production.objective.size]
    produced = {"objective": float(production.objective.mean()),
                "egg_mass_mg": float(production.egg_mass_mg.mean())}
    produced_b = {key: cages @ getattr(production, key) / cages.sum(axis=1)
                  for key in produced}

    egg = np.array([r["evsi_egg_mass_mg"] for r in rows])
    gain = np.array([r["evsi_mean_objective"] for r in rows])
    risk = np.array([r["evsi_objective"] for r in rows])
    laid = np.array([r["experiment_egg_mass_mg"] for r in rows])
    objective = np.array([r["experiment_objective"] for r in rows])

    def padded(arrays: list[np.ndarray]) -> np.ndarray:
        """(J, slots): each outcome's per-cage values, 0 past its own cages."""
        out = np.zeros((len(arrays), slots))
        for row, values in zip(out, arrays, strict=True):
            row[:values.size] = values
        return out

    weights = padded([v["weight"] for v in valuations])
    egg_b = _resampled_means(counts, weights, padded([v["egg_gain_mg"] for v in valuations]),
                             egg)
    gain_b = _resampled_means(counts, weights, padded(
        [v["objective_old"] - v["objective_new"] for v in valuations]), gain)
    # In mean mode the plan's risk measure is the expectation: its EVSI is the gain's.
    risk_b = gain_b if mode == "mean" else np.column_stack([
        _resampled_risks(counts, v, mode, alpha, r)
        for v, r in zip(valuations, risk, strict=True)])
    cost_egg = share * produced["egg_mass_mg"] - laid
    cost_egg_b = share * produced_b["egg_mass_mg"][:, None] - laid[None, :]
    cost_objective = objective - share * produced["objective"]
    cost_objective_b = objective[None, :] - share * produced_b["objective"][:, None]
    return {"evsi_egg_mass_mg": two_way_estimate(egg, egg_b),
            "evsi_objective": two_way_estimate(risk, risk_b),
            "evsi_mean_objective": two_way_estimate(gain, gain_b),
            "cost_egg_mass_mg": two_way_estimate(cost_egg, cost_egg_b),
            "cost_objective": two_way_estimate(cost_objective, cost_objective_b),
            "net_value_egg_mass_mg": two_way_estimate(k * egg - cost_egg,
                                                      k * egg_b - cost_egg_b),
            "net_value_objective": two_way_estimate(k * gain - cost_objective,
                                                    k * gain_b - cost_objective_b)}


def summarise(design: ExperimentDesign, rows: list[dict], settings: DesignSettings,
              production: Production | tuple[Production, ...],
              posterior_sd: dict[str, float]) -> dict:
    """A candidate's line of ``design.json``: EVSI, the experiment's cost and the net value
    for K future cages, in egg mass and in the plan's objective, each a mean over the
    outcomes with its 95 % CI (:func:`two_way_estimate`), over the planning replications
    (:func:`replicated_estimate`; a row's ``plan_replication``, 0 if it has none, names its
    planning split, and ``production`` holds the current plans' production cages, one per
    split in the splits' order).

    Per outcome j the cost is what the experiment's cage lays less than a production cage
    over as many days (the current plan's egg mass per day of its horizon, prorated:
    exact when the experiment runs as long as the plan, the default), and in the
    objective (lower is better) its own objective less a production cage's; the net value
    is ``K x gain_j - cost_j``, so its CI holds the cost's spread over outcomes (the
    experiment cage's eggs vary as the outcomes' cages do) beside the gain's.

    The CIs include the Monte Carlo error of the outcomes and of the valuation cages (their
    draws, their fresh effects and the production cage's value on them), by a seeded
    bootstrap of the cages: each valuation slot (one fresh effect, and for the outcomes
    valued on the study's draws one draw) gets a Poisson(1) count per replicate, common to
    every outcome and the production cage, each outcome's weights renormalised on the
    resampled cages (a refitted outcome values on draws of its own: their noise is then
    its own, already in the outcomes' spread, and the common counts add only its share of
    the fresh effects). Within a replication they are conditional on its current plan u0
    and the planning half's S scenario cages, which every outcome's plan shares (common
    random numbers); over two or more replications the spread of their estimates adds u0's
    error (``se_plan_replications``)."""
    productions = (production,) if isinstance(production, Production) else tuple(production)
    replication = [r.get("plan_replication", 0) for r in rows]
    splits = sorted(set(replication))  # the k-th of them is the k-th production's
    if len(splits) != len(productions):
        raise ValueError(f"outcomes of replications {splits} against {len(productions)} "
                         "current plans")
    share = design.schedule.n_days / settings.ocp.n_days
    per = [_replication_lines([r for r, i in zip(rows, replication, strict=True) if i == p],
                              settings, production, share, p)
           for p, production in zip(splits, productions, strict=True)]
    line = {key: replicated_estimate([p[key] for p in per]) for key in per[0]}
    laid = np.array([r["experiment_egg_mass_mg"] for r in rows])

    gains = {}
    for name in rows[0]["information_gain"]:
        known = [r["information_gain"][name] for r in rows
                 if r["information_gain"][name] is not None]
        gains[name] = float(np.mean(known)) if known else None
    refitted = [r for r in rows if r["refit"]]
    return {"name": design.name, "temperature_c": design.schedule.temperature_c.tolist(),
            "light_h": design.schedule.light_h.tolist(), "feed": design.cage.feed,
            "n0": [design.cage.n_female_0, design.cage.n_male_0],
            "days": design.schedule.n_days,
            "evsi_egg_mass_mg": line["evsi_egg_mass_mg"],
            "evsi_objective": line["evsi_objective"],
            "evsi_mean_objective": line["evsi_mean_objective"],
            "information_gain": gains,
            "posterior_sd_before": posterior_sd,
            "expected_egg_mass_mg": float(laid.mean()),
            "cost_egg_mass_mg": line["cost_egg_mass_mg"]["mean"],
            "cost_egg_mass_mg_ci": line["cost_egg_mass_mg"]["ci"],
            "future_cages": settings.future_cages,
            "net_value_egg_mass_mg": line["net_value_egg_mass_mg"],
            "cost_objective": line["cost_objective"]["mean"],
            "cost_objective_ci": line["cost_objective"]["ci"],
            "net_value_objective": line["net_value_objective"],
            "outcomes": len(rows),
            "plan_replications": len(productions),
            # Of the weights each outcome is valued on (a refit's where one is used).
            "min_ess": float(min(r["ess"] for r in rows)),
            "median_ess": float(np.median([r["ess"] for r in rows])),
            "max_khat": float(max(r["khat"] for r in rows)),
            "refits": len(refitted),
            "failed_refits": int(sum(r["refit_failed"] for r in rows)),
            "untrusted": int(sum(not r["trusted"] for r in rows)),
            "max_refit_khat": max((r["khat"] for r in refitted), default=None),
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
    plus the current plan and its production cage's expected eggs and objective (of the
    first planning replication; ``current_plans``: every replication's). The ranking is in
    the expected objective, the plan's criterion in mean mode (the default): egg mass
    alone leaves out the running eggs' weight and the climate's cost; in CVaR mode the
    plan's own risk measure (``evsi_objective``) is reported beside it but does not add up
    over future cages. Outcome j of every candidate belongs to the (j % R)-th planning
    replication (:meth:`DesignSettings.replications`), its unit keyed by both. A split on
    whose cages no start of the multistart converges is replaced by the next split
    (``failed_plan_splits``; R of them in 3 R tries, else the study fails as it does for
    the first): a replication's u0 is a solved plan, as the first's must be."""
    if not candidates:
        raise InputError("no candidate experiments")
    names = [d.name for d in candidates]
    if len(set(names)) != len(names):
        raise InputError("candidate experiments need distinct names")
    first = Context.of(settings, draws, noise, params, census, calibration, progress)
    replications, contexts, failed = settings.replications(), [first], []
    split = 1
    while len(contexts) < replications:
        try:
            contexts.append(Context.of(settings, draws, noise, params, census, calibration,
                                       progress, split))
        except NumericalError as err:
            if split >= 3 * replications:
                raise
            failed.append(split)
            if progress:
                progress(f"planning split {split}: {err}; the next split instead")
        split += 1
    # The key comes from the settings as given; the units run on their own threads.
    unit_settings = replace(settings, ocp=settings.ocp.for_units(settings.execution))
    unit_contexts = [replace(ctx, settings=unit_settings) for ctx in contexts]

    def unit_name(d: ExperimentDesign, j: int) -> str:
        return f"{d.name}_r{contexts[j % replications].replication}_{j:03d}"

    units = [(unit_name(d, j), (unit_contexts[j % replications], c, d, j))
             for c, d in enumerate(candidates) for j in range(settings.outcomes)]
    digest = hashlib.sha256(first.key.encode())
    for d in candidates:
        digest.update(json.dumps([d.name, d.cage.feed, d.cage.n_female_0, d.cage.n_male_0,
                                  d.schedule.temperature_c.tolist(),
                                  d.schedule.light_h.tolist()]).encode())
    done = run_units(outcome_value, units, settings.execution,
                     None if store is None else store / digest.hexdigest()[:16], progress)
    done = {key: {**done[key], "plan_replication": args[0].replication} for key, args in units}
    productions = tuple(Production(*ctx.judge(ctx.current, ctx.value_theta()))
                        for ctx in contexts)
    sd = {n: float(first.weighted.values[:, first.weighted.names.index(n)].std())
          for n in LIMB_NAMES if n in first.weighted.names}
    rows = [summarise(d, [done[unit_name(d, j)] for j in range(settings.outcomes)],
                      settings, productions, sd)
            for d in candidates]
    best, largest = recommend(rows)
    return {"candidates": rows, "recommended": best, "largest_evsi": largest,
            "current_plan_temperature_c": first.current.temperature_c.tolist(),
            "current_plan_light_h": first.current.light_h.tolist(),
            "production_egg_mass_mg": float(productions[0].egg_mass_mg.mean()),
            "production_objective": float(productions[0].objective.mean()),
            "weighted_draws": len(first.weighted), "outcome_draws": len(first.outcome_draws),
            "mode": settings.ocp.mode, "alpha": settings.ocp.alpha,
            "plan_replications": replications,
            "failed_plan_splits": failed,
            "current_plans": [{"split": ctx.replication,
                               "temperature_c": ctx.current.temperature_c.tolist(),
                               "light_h": ctx.current.light_h.tolist(),
                               "production_egg_mass_mg": float(p.egg_mass_mg.mean()),
                               "production_objective": float(p.objective.mean())}
                              for ctx, p in zip(contexts, productions, strict=True)],
            # SPEC section 10: with one planning replication the CIs hold the current plan
            # u0 and its planning cages fixed; with more they hold u0's error too.
            "intervals_conditional_on": (
                "the current plan and its planning cages" if replications == 1 else
                f"the posterior draws (each of the {replications} planning replications "
                "splits them afresh and plans its own current plan on its own cages)"),
            # Each unit without its per-cage values (thousands of numbers per outcome).
            "outcomes": [{key: v for key, v in unit.items() if key != "valuation"}
                         for unit in done.values()]}


@dataclass(frozen=True, kw_only=True)
class ValueEstimate(JsonRecord):
    """A mean over the outcomes with its 95 % CI and the parts of its standard error
    (:func:`two_way_estimate`, over planning replications :func:`replicated_estimate`: then
    also ``degrees_of_freedom`` and each replication's line; ``se_plan_replications`` null
    with one replication, absent from a replication's own line)."""

    mean: float
    ci: tuple[float, float] | None
    n: int
    se: float
    se_outcomes: float
    se_valuation_cages: float
    se_plan_replications: float | None = None
    degrees_of_freedom: int | None = None
    by_plan_replication: tuple[ValueEstimate, ...] | None = None


@dataclass(frozen=True, kw_only=True)
class CandidateValue(JsonRecord):
    """A candidate's line of ``design.json`` (:func:`summarise`)."""

    name: str
    temperature_c: tuple[float, ...]
    light_h: tuple[float, ...]
    feed: str
    n0: tuple[float, float]
    days: int
    evsi_egg_mass_mg: ValueEstimate
    evsi_objective: ValueEstimate
    evsi_mean_objective: ValueEstimate
    information_gain: dict[str, float | None]
    posterior_sd_before: dict[str, float]
    expected_egg_mass_mg: float
    cost_egg_mass_mg: float
    cost_egg_mass_mg_ci: tuple[float, float] | None
    future_cages: int
    net_value_egg_mass_mg: ValueEstimate
    cost_objective: float
    cost_objective_ci: tuple[float, float] | None
    net_value_objective: ValueEstimate
    outcomes: int
    plan_replications: int
    min_ess: float
    median_ess: float
    max_khat: float
    refits: int
    failed_refits: int
    untrusted: int
    max_refit_khat: float | None
    failed_plans: int


@dataclass(frozen=True, kw_only=True)
class CurrentPlan(JsonRecord):
    """One planning replication's current plan and its production cage."""

    split: int
    temperature_c: tuple[float, ...]
    light_h: tuple[float, ...]
    production_egg_mass_mg: float
    production_objective: float


@dataclass(frozen=True, kw_only=True)
class DesignSummary(JsonRecord):
    """``design.json`` (SPEC section 10): :func:`study`'s JSON form read in by the design
    stage (:mod:`bsf_robust.core.jsonform` keeps its keys as written). ``outcomes`` holds
    each unit's record as :func:`outcome_value` made it, without its per-cage values:
    nothing reads it key by key but a study of its own."""

    candidates: tuple[CandidateValue, ...]
    recommended: str | None
    largest_evsi: str
    current_plan_temperature_c: tuple[float, ...]
    current_plan_light_h: tuple[float, ...]
    production_egg_mass_mg: float
    production_objective: float
    weighted_draws: int
    outcome_draws: int
    mode: str
    alpha: float
    plan_replications: int
    failed_plan_splits: tuple[int, ...]
    current_plans: tuple[CurrentPlan, ...]
    intervals_conditional_on: str
    outcomes: tuple[dict, ...]

    def candidate(self, name: str) -> CandidateValue:
        """The line of the candidate named ``name`` (the recommended one, say)."""
        return next(c for c in self.candidates if c.name == name)
