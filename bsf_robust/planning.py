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
  K fresh scenario sets, each solved from the candidate; the gap of the candidate is the mean
  of ``f_k(candidate) - z_k*`` with a one-sided 95 % upper bound.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
from scipy import stats

from .control import (
    MODEL_BOX,
    ControlBox,
    OCPResult,
    OCPSettings,
    ScheduleOptimizer,
    default_starts,
    optimize,
    risk_measure,
)
from .errors import InputError
from .parameters import Cage, ParameterSet
from .posterior import ParameterDraws
from .schedule import Schedule
from .simulate import BatchSimulator

#: Scenario counts tried by ``--scenarios auto``, up to the cap.
AUTO_SIZES = (50, 100, 200, 400, 800, 1600, 3200)


@dataclass(frozen=True)
class Estimate:
    """A Monte Carlo estimate with its 95 % confidence interval."""

    value: float
    ci: tuple[float, float]
    n: int

    def contains(self, x: float) -> bool:
        return self.ci[0] <= x <= self.ci[1]


def estimate(values: np.ndarray, mode: str, alpha: float, seed: int,
             n_boot: int = 1000) -> Estimate:
    """The OCP's risk measure of ``values`` with a 95 % CI: normal for the mean, a seeded
    percentile bootstrap for CVaR and the maximum (no closed form for either)."""
    values = np.asarray(values, dtype=float)
    value = risk_measure(values, mode, alpha)
    if mode in ("nominal", "mean"):
        half = 1.96 * values.std(ddof=1) / np.sqrt(values.size)
        return Estimate(value, (value - half, value + half), values.size)
    rng = np.random.default_rng([seed, 11])
    boot = [risk_measure(values[rng.integers(0, values.size, values.size)], mode, alpha)
            for _ in range(n_boot)]
    low, high = np.quantile(boot, [0.025, 0.975])
    return Estimate(value, (float(low), float(high)), values.size)


def mean_estimate(values: np.ndarray) -> Estimate:
    return estimate(values, "mean", 1.0, 0)


@dataclass(frozen=True)
class ScenarioPool:
    """The valid draws of a posterior split once, seeded, into scenarios (nested in S) and a
    held-out set (the last ``held_out_size`` of the permutation), each a NEW cage:
    scenarios and replication batches draw their cage effects on stream 1, the held-out set
    on stream 3 (evaluation uses stream 2).

    ``held_out`` new cages are asked for; when the posterior has few draws the set shrinks
    to leave room for ``largest`` scenarios (never below 50 or what was asked), with a note.
    """

    draws: ParameterDraws
    params: ParameterSet
    cage: Cage
    seed: int
    held_out: int
    largest: int = 0
    order: np.ndarray = field(init=False)
    held_out_size: int = field(init=False)
    notes: tuple[str, ...] = field(init=False)

    def __post_init__(self):
        valid = np.flatnonzero(self.draws.valid(self.params))
        size = min(self.held_out, valid.size - self.largest)
        if size < min(self.held_out, 50):
            raise InputError(f"{valid.size} usable draws: too few for {self.largest} "
                             f"scenarios and {min(self.held_out, 50)} held-out new cages "
                             "(sample more draws or lower --scenarios)")
        notes = () if size == self.held_out else (
            f"held-out set reduced to {size} new cages (the posterior has {valid.size} "
            f"usable draws, {self.largest} go to the scenarios)",)
        object.__setattr__(self, "order", np.random.default_rng(self.seed).permutation(valid))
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

    @cached_property
    def held_out_theta(self) -> np.ndarray:
        """theta of the held-out new cages (computed once: every plan is judged on them)."""
        index = np.sort(self.order[self.order.size - self.held_out_size:])
        return self.draws.new_cages(self.seed, stream=3).theta(self.params, self.cage, index)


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
        chance_out = mean_estimate((eggs_out >= settings.min_egg_mass_mg).astype(float))
    return Validation(len(in_sample), risk_measure(obj_in, settings.mode, settings.alpha),
                      float(eggs_in.mean()),
                      estimate(obj_out, settings.mode, settings.alpha, seed),
                      mean_estimate(eggs_out),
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
        if scenarios is None:
            warnings.append(f"--scenarios auto stopped at the cap S = {sizes[-1]} with the "
                            "in-sample value outside the held-out 95 % CI: the plan may be "
                            "fitted to its scenarios (raise --max-scenarios)")
    return Plan(previous.result, previous.used, previous.validation, tuple(growth),
                tuple(warnings))


def optimality_gap(pool: ScenarioPool, settings: OCPSettings, candidate: Plan,
                   replications: int,
                   box: ControlBox = MODEL_BOX) -> dict | None:
    """Multiple-replication estimate of the candidate's optimality gap: ``replications``
    batches of S fresh new cages (drawn after the candidate's scenarios), each solved from
    the candidate; ``G_k = f_k(candidate) - z_k*`` >= 0 up to solver tolerance. Returns the
    mean, the one-sided 95 % upper bound (Student t) and each G_k, or None when the pool is
    too small for one batch."""
    size = len(candidate.used)
    k_max = (pool.available - size) // size
    k = min(replications, k_max)
    if k < 2:
        return None
    optimizer = ScheduleOptimizer(settings, size)
    run = BatchSimulator(settings.n_days).run
    gaps = []
    for r in range(k):
        theta = pool.scenarios(pool.scenario_index(size, size * (r + 1)))
        value = risk_measure(settings.judge(candidate.result.schedule, theta, run)[0],
                             settings.mode, settings.alpha)
        best = optimizer.solve(theta, candidate.result.schedule, box)
        gaps.append(value - min(best.objective, value))
    gaps = np.array(gaps)
    upper = gaps.mean() + stats.t.ppf(0.95, k - 1) * gaps.std(ddof=1) / np.sqrt(k)
    return {"estimate": float(gaps.mean()), "ci_high": float(upper), "replications": k,
            "scenarios_per_replication": size, "per_replication": gaps.tolist()}


def nominal_starts(n_days: int, nominal: Schedule) -> tuple[Schedule, ...]:
    """The warm starts of a scenario plan: the defaults and the nominal optimum (so a robust
    plan never loses to it in sample)."""
    return (*default_starts(n_days), nominal)
