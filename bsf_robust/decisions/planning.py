"""Scenario plans that come with their out-of-sample estimate (SPEC sections 4, 7 and 8).

A scenario OCP's in-sample value is optimistic: the schedule was fitted to those scenarios.
Stochastic-programming practice (e.g. mpi-sppy's confidence intervals) therefore judges a
plan on scenarios it never saw and bounds its optimality gap by multiple replications. Here
every scenario is a NEW cage (a posterior draw with a fresh cage effect); the pool of valid
draws is split once, seeded, into the scenarios (nested: S = 50 uses the first 50 of the
S = 100 set), replication batches and a held-out set.

- :func:`estimate` gives the risk measure of per-scenario objectives with a 95 % CI (a
  normal interval for the mean; a seeded bootstrap for CVaR and the worst case).
- :func:`plan` solves, validates and, with ``scenarios=None`` (``--scenarios auto``), grows S
  (50, 100, 200, ...) until the in-sample value lies inside the held-out CI.
- :func:`optimality_gap`: the multiple-replication procedure (Mak, Morton and Wood 1999):
  K fresh scenario sets, each solved from the candidate and the other warm starts; the gap
  of the candidate is the mean of ``f_k(candidate) - z_k*`` with a one-sided 95 % upper
  bound, for the expected-value objective without chance constraints only (where it is a
  valid bound).
- :func:`level_draws` and :meth:`ScenarioPool.level_interval`: beside the held-out mean (a
  Monte Carlo estimate, its CI shrinking with the cages), what the posterior leaves open about
  it: the mean egg mass of a new cage per posterior draw, and its 90 % interval.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ..core.errors import InputError, NumericalError
from ..core.estimates import Estimate, mean_ci, t_half_width
from ..inference.posterior import ParameterDraws
from ..model.parameters import Cage, ParameterSet
from ..model.schedule import Schedule
from ..model.simulate import BatchSimulator
from .control import (
    MODEL_BOX,
    ControlBox,
    OCPResult,
    OCPSettings,
    default_starts,
    optimize,
    risk_measure,
)

#: Scenario counts tried by ``--scenarios auto``, up to the cap.
AUTO_SIZES = (50, 100, 200, 400, 800, 1600, 3200)
#: Held-out draws and Gauss-Hermite nodes of :meth:`ScenarioPool.level_interval`: 8,000
#: simulations, about half a second. On the shipped census's posterior its 5 and 95 %
#: quantiles move by about 5 % of the interval's width between seeds (200 draws: 20 %);
#: 8 nodes agree with 10 to 1e-11.
LEVEL_DRAWS, LEVEL_NODES = 1000, 8


def level_draws(draws: ParameterDraws, params: ParameterSet, cage: Cage, schedule: Schedule,
                settings: OCPSettings, rows: np.ndarray, nodes: int = LEVEL_NODES
                ) -> np.ndarray:
    """The mean final egg mass of a new cage under ``schedule`` (Eq. 21 at the last day, as
    the OCP judges it) for each posterior draw in ``rows``, the draw's cage effect
    integrated out by Gauss-Hermite quadrature on ``nodes`` points: the population mean the
    posterior holds possible. A Monte Carlo mean over a few fresh effects would add its own
    noise to their spread; draws without cage effects give their one cage. With several
    cage starts it is the room's (``settings.judge``: its cages share the effect)."""
    rows = np.asarray(rows)
    run = BatchSimulator(settings.n_days).run
    if draws.cage_sd is None:
        return settings.judge(schedule, draws.theta(params, cage, rows), run)[1]
    z, weights = np.polynomial.hermite_e.hermegauss(nodes)
    cages = draws.subset(np.repeat(rows, nodes)).with_cage_effects(np.tile(z, rows.size),
                                                                    "quadrature")
    eggs = settings.judge(schedule, cages.theta(params, cage), run)[1]
    return eggs.reshape(rows.size, nodes) @ (weights / weights.sum())


def estimate(values: np.ndarray, mode: str, alpha: float, seed: int,
             n_boot: int = 1000) -> Estimate:
    """The OCP's risk measure of ``values`` with a 95 % CI: Student's t for the mean
    (:func:`~bsf_robust.core.estimates.mean_ci`), a seeded percentile bootstrap for CVaR
    and the maximum (no closed form for either)."""
    values = np.asarray(values, dtype=float)
    if mode in ("nominal", "mean"):
        return mean_ci(values)
    value = risk_measure(values, mode, alpha)
    rng = np.random.default_rng([seed, 11])
    boot = [risk_measure(values[rng.integers(0, values.size, values.size)], mode, alpha)
            for _ in range(n_boot)]
    low, high = np.quantile(boot, [0.025, 0.975])
    return Estimate(value, (float(low), float(high)), values.size)


@dataclass(frozen=True)
class ScenarioPool:
    """The valid draws of a posterior split once, seeded, into scenarios (nested in S) and a
    held-out set (the last ``held_out_size`` of the permutation), each a NEW cage:
    scenarios and replication batches draw their cage effects on stream 1, the held-out set
    on stream 3 (evaluation uses stream 2).

    ``held_out`` new cages are asked for; when the posterior has few draws the set shrinks
    to leave room for ``largest`` scenarios (never below 50 or what was asked), with a note.
    With ``grow`` (``--scenarios auto``) ``largest`` is only a cap: where the draws cannot
    hold it beside 50 held-out cages, the held-out set keeps half of them (at least 50) and
    the scenarios grow into the rest. Copies of one draw (after an importance update) are
    never split between the scenarios and the held-out set.
    """

    draws: ParameterDraws
    params: ParameterSet
    cage: Cage
    seed: int
    held_out: int
    largest: int = 0
    grow: bool = False
    order: np.ndarray = field(init=False)
    held_out_size: int = field(init=False)
    notes: tuple[str, ...] = field(init=False)

    def __post_init__(self):
        valid = np.flatnonzero(self.draws.valid(self.params))
        size = min(self.held_out, valid.size - self.largest)
        if self.grow and size < min(self.held_out, 50):
            size = min(self.held_out, max(50, valid.size // 2))
        if size < min(self.held_out, 50):
            raise InputError(f"{valid.size} usable draws: too few for {self.largest} "
                             f"scenarios and {min(self.held_out, 50)} held-out new cages "
                             "(sample more draws or lower --scenarios)")
        order, size = _split_by_origin(valid, self.draws.origin[valid], size, self.seed)
        if size < min(self.held_out, 50):
            raise InputError(f"{np.unique(self.draws.origin[valid]).size} distinct usable "
                             f"draws: too few for {self.largest} scenarios and a held-out "
                             "set that shares none of them (sample more draws)")
        notes = () if size == self.held_out else (
            f"held-out set reduced to {size} new cages (the posterior has {valid.size} "
            f"usable draws, {valid.size - size} go to the scenarios)",)
        object.__setattr__(self, "order", order)
        object.__setattr__(self, "held_out_size", size)
        object.__setattr__(self, "notes", notes)

    @property
    def available(self) -> int:
        """Draws left for scenarios and replications."""
        return self.order.size - self.held_out_size

    def scenario_index(self, size: int, offset: int = 0) -> np.ndarray:
        if offset + size > self.available:
            raise InputError(f"--scenarios {offset + size} exceeds the {self.available} "
                             f"usable draws not held out (of {self.order.size})")
        return np.sort(self.order[offset:offset + size])

    def scenarios(self, index: np.ndarray) -> np.ndarray:
        return self.draws.new_cages(self.seed, stream=1).theta(self.params, self.cage, index)

    @property
    def held_out_index(self) -> np.ndarray:
        return np.sort(self.order[self.order.size - self.held_out_size:])

    @cached_property
    def held_out_theta(self) -> np.ndarray:
        """theta of the held-out new cages (computed once: every plan is judged on them)."""
        return self.draws.new_cages(self.seed, stream=3).theta(self.params, self.cage,
                                                               self.held_out_index)

    def level_interval(self, schedule: Schedule, settings: OCPSettings) -> list[float]:
        """The posterior's 90 % interval of a new cage's mean egg mass under ``schedule``
        (:func:`level_draws`) on up to :data:`LEVEL_DRAWS` of the held-out draws, evenly
        spread: how far the held-out mean may lie from the truth because the census
        leaves the level open, which its CI (Monte Carlo error only) does not say."""
        held = self.held_out_index
        rows = held[np.linspace(0, held.size - 1, min(LEVEL_DRAWS, held.size)).round()
                    .astype(int)]
        means = level_draws(self.draws, self.params, self.cage, schedule, settings, rows)
        return [float(q) for q in np.quantile(means, [0.05, 0.95])]


def _split_by_origin(rows: np.ndarray, origin: np.ndarray, size: int, seed: int
                     ) -> tuple[np.ndarray, int]:
    """``rows`` in a seeded random order whose last ``size'`` rows (the held-out set) share
    no draw (``origin``, aligned with ``rows``) with the others: copies of a draw (an
    importance update resamples them) go to one side, whole.

    Each draw is ranked by the position of ONE of its copies, chosen at random, in a row
    shuffle: uniform whatever its number of copies, so the held-out set takes each draw's
    copies with probability independent of their number, and its rows follow the
    resampled distribution. The held-out draws are taken from the last rank down, each
    that still fits in ``size``; the other rows keep the shuffle's order, so any prefix of
    the scenarios is a random sample of them. Without repeats this is the plain seeded
    permutation, its last ``size`` rows held out."""
    rng = np.random.default_rng(seed)
    shuffle = rng.permutation(rows.size)
    drawn = origin[shuffle]
    _, group = np.unique(drawn, return_inverse=True)
    # A random copy per draw: the first of its copies under an independent random key.
    by_key = np.lexsort((rng.random(rows.size), group))
    first = np.r_[True, group[by_key][1:] != group[by_key][:-1]]
    position = np.empty(group.max() + 1, dtype=int)
    position[group[by_key][first]] = by_key[first]
    copies = np.bincount(group)
    held, taken = np.zeros(copies.size, dtype=bool), 0
    for draw in np.argsort(-position):  # from the shuffle's end
        if taken + copies[draw] <= size:
            held[draw], taken = True, taken + copies[draw]
        if taken == size:
            break
    side = held[group]
    return np.r_[rows[shuffle][~side], rows[shuffle][side]], taken


@dataclass(frozen=True)
class Validation:
    """A schedule judged in sample and on held-out new cages (SPEC section 4 names)."""

    scenarios: int
    in_sample_objective: float
    in_sample_egg_mass_mg: float
    held_out_objective: Estimate
    held_out_egg_mass_mg: Estimate
    held_out_egg_mass_band_mg: tuple[float, float]  # 5-95 % of the new cages' egg mass
    chance_in_sample: float | None
    chance_held_out: Estimate | None

    def summary(self, settings: OCPSettings) -> dict:
        out = {"in_sample": {"objective": self.in_sample_objective,
                             "egg_mass_mg": self.in_sample_egg_mass_mg},
               "held_out": {"objective": self.held_out_objective.value,
                            "objective_ci": list(self.held_out_objective.ci),
                            "egg_mass_mg": self.held_out_egg_mass_mg.value,
                            "egg_mass_mg_ci": list(self.held_out_egg_mass_mg.ci),
                            "egg_mass_mg_band": list(self.held_out_egg_mass_band_mg),
                            "draws": self.held_out_objective.n}}
        if settings.min_egg_mass_mg is not None:
            out["chance"] = {"min_egg_mass_mg": settings.min_egg_mass_mg,
                             "confidence": settings.confidence,
                             "achieved_in_sample": self.chance_in_sample,
                             "achieved_held_out": self.chance_held_out.value,
                             "achieved_held_out_ci": list(self.chance_held_out.ci)}
        return out


def validate(schedule: Schedule, in_sample: np.ndarray, held_out: np.ndarray,
             settings: OCPSettings, seed: int) -> Validation:
    """In-sample and held-out risk measure and egg mass of ``schedule`` (theta arrays)."""
    run = BatchSimulator(settings.n_days).run
    (obj_in, eggs_in), (obj_out, eggs_out) = (settings.judge(schedule, theta, run)
                                              for theta in (in_sample, held_out))
    chance_in = chance_out = None
    if settings.min_egg_mass_mg is not None:
        chance_in = float(np.mean(eggs_in >= settings.min_egg_mass_mg))
        chance_out = mean_ci((eggs_out >= settings.min_egg_mass_mg).astype(float))
    return Validation(len(in_sample), risk_measure(obj_in, settings.mode, settings.alpha),
                      float(eggs_in.mean()),
                      estimate(obj_out, settings.mode, settings.alpha, seed),
                      mean_ci(eggs_out),
                      tuple(float(q) for q in np.percentile(eggs_out, [5, 95])), chance_in,
                      chance_out)


@dataclass(frozen=True)
class Plan:
    """The chosen scenario plan, its validation and how S was chosen."""

    result: OCPResult
    used: np.ndarray
    validation: Validation
    growth: tuple[dict, ...]
    warnings: tuple[str, ...]


def auto_sizes(max_scenarios: int) -> tuple[int, ...]:
    """The scenario counts ``--scenarios auto`` tries, up to the cap."""
    sizes = tuple(s for s in AUTO_SIZES if s <= max_scenarios)
    if not sizes:
        raise InputError(f"--max-scenarios {max_scenarios} is below the smallest automatic "
                         f"size {AUTO_SIZES[0]}")
    return sizes


def plan(pool: ScenarioPool, settings: OCPSettings, scenarios: int | None,
         max_scenarios: int, starts: tuple[Schedule, ...],
         box: ControlBox = MODEL_BOX,
         progress: Callable[[str], None] | None = None) -> Plan:
    """Solve the scenario OCP on ``scenarios`` new cages, or (``None``) grow S through
    :func:`auto_sizes` (as far as the pool reaches) until the in-sample value lies inside
    the held-out CI, each size warm-started from the previous solution too."""
    held_out = pool.held_out_theta
    sizes = [scenarios] if scenarios is not None else \
        [s for s in auto_sizes(max_scenarios) if s <= pool.available]
    if not sizes:
        raise InputError(f"--scenarios auto: {pool.available} usable draws beside the "
                         f"{pool.held_out_size} held out, fewer than the smallest automatic "
                         f"size {AUTO_SIZES[0]} (sample more draws)")
    growth, previous, warnings = [], None, list(pool.notes)
    for size in sizes:
        used = pool.scenario_index(size)
        theta = pool.scenarios(used)
        tried = (*starts, *((previous.result.schedule,) if previous else ()))
        result = optimize(theta, settings, tried, progress, box)
        check = validate(result.schedule, theta, held_out, settings, pool.seed)
        inside = check.held_out_objective.contains(check.in_sample_objective)
        growth.append({"scenarios": size, "in_sample_objective": check.in_sample_objective,
                       "held_out_objective": check.held_out_objective.value,
                       "held_out_objective_ci": list(check.held_out_objective.ci),
                       "inside_ci": bool(inside), "solve_seconds": result.solve_seconds,
                       "iterations": result.iterations})
        if progress:
            progress(f"S = {size}: in sample {check.in_sample_objective:.6g}, held out "
                     f"{check.held_out_objective.value:.6g} (95 % CI "
                     f"{check.held_out_objective.ci[0]:.6g} .. "
                     f"{check.held_out_objective.ci[1]:.6g})")
        previous = Plan(result, used, check, (), ())
        if scenarios is None and inside:
            break
    else:
        if scenarios is None and sizes[-1] < auto_sizes(max_scenarios)[-1]:
            warnings.append(f"--scenarios auto stopped at S = {sizes[-1]}, where the "
                            f"posterior's draws run out ({pool.available} beside the "
                            f"{pool.held_out_size} held out), with the in-sample value "
                            "outside the held-out 95 % CI: the plan may be fitted to its "
                            "scenarios (sample more draws)")
        elif scenarios is None:
            warnings.append(f"--scenarios auto stopped at the cap S = {sizes[-1]} with the "
                            "in-sample value outside the held-out 95 % CI: the plan may be "
                            "fitted to its scenarios (raise --max-scenarios)")
    return Plan(previous.result, previous.used, previous.validation, tuple(growth),
                tuple(warnings))


def gap_unavailable(settings: OCPSettings) -> str | None:
    """Why the multiple-replication bound does not hold for this problem, or None.

    It bounds ``E f(candidate) - z*`` because each batch's SAA optimum is, in expectation,
    below the true optimum (``E z_k* <= z*``) and the candidate is feasible in every batch.
    Neither holds for the sample CVaR and the sample maximum (biased low as estimates of
    the risk of a fixed schedule, so ``f_k(candidate)`` is optimistic too), nor with a chance
    constraint (the candidate may break it in a batch)."""
    if settings.min_egg_mass_mg is not None:
        return ("not available with a chance constraint: the candidate may be infeasible in "
                "a batch, so the batch optima do not bound its gap")
    if settings.mode in ("cvar", "worst"):
        return (f"not available for --mode {settings.mode}: the sample "
                f"{'CVaR' if settings.mode == 'cvar' else 'maximum'} of a batch is biased "
                "low, so the multiple-replication bound is not valid")
    return None


def optimality_gap(pool: ScenarioPool, settings: OCPSettings, candidate: Schedule,
                   size: int, replications: int, starts: tuple[Schedule, ...] = (),
                   box: ControlBox = MODEL_BOX) -> dict:
    """Multiple-replication estimate of the candidate's optimality gap (Mak, Morton and
    Wood 1999), for expected-value objectives without chance constraints
    (:func:`gap_unavailable` says why not otherwise): ``replications`` batches of ``size``
    fresh new cages (drawn after the candidate's scenarios); each batch's optimum ``z_k*``
    from the candidate and ``starts`` (the problem has several local optima: a batch optimum
    stuck at a worse one would hide the gap), failed or non-finite solves dropped and
    counted. ``G_k = f_k(candidate) - z_k*``, at least 0 (the candidate is one of the
    starts). Returns the mean, the one-sided 95 % upper bound (Student t) and each G_k."""
    reason = gap_unavailable(settings)
    k = min(replications, (pool.available - size) // size)
    if reason is None and k < 2:
        reason = (f"not available: the pool holds {pool.available - size} draws beside the "
                  f"plan's {size} scenarios, fewer than two batches of {size}")
    if reason is not None:
        return {"available": False, "reason": reason, "replications": 0}
    run = BatchSimulator(settings.n_days).run
    gaps, dropped = [], []
    for r in range(k):
        theta = pool.scenarios(pool.scenario_index(size, size * (r + 1)))
        value = risk_measure(settings.judge(candidate, theta, run)[0], settings.mode,
                             settings.alpha)
        try:
            best = optimize(theta, settings, (candidate, *starts), box=box)
        except NumericalError as err:
            dropped.append(str(err))
            continue
        if not (np.isfinite(best.objective) and np.isfinite(value)):
            dropped.append(f"batch {r + 1}: non-finite objective")
            continue
        gaps.append(value - min(best.objective, value))
    if len(gaps) < 2:
        return {"available": False, "replications": len(gaps), "dropped": len(dropped),
                "reason": f"not available: {len(dropped)} of {k} batch solves failed"}
    gaps = np.array(gaps)
    n = gaps.size
    # One-sided 95 %: the upper end of the two-sided 90 % interval.
    upper = gaps.mean() + t_half_width(float(gaps.std(ddof=1)), n, level=0.90)
    return {"available": True, "estimate": float(gaps.mean()), "ci_high": float(upper),
            "replications": n, "dropped": len(dropped), "scenarios_per_replication": size,
            "starts_per_replication": 1 + len(starts), "per_replication": gaps.tolist()}


def nominal_starts(n_days: int, nominal: Schedule) -> tuple[Schedule, ...]:
    """The warm starts of a scenario plan: the defaults and the nominal optimum (so a robust
    plan never loses to it in sample)."""
    return (*default_starts(n_days), nominal)
