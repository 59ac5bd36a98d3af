"""Closed-loop studies: virtual cages run day by day, counted, and replanned (issue 13).

K virtual cages are drawn from a truth (a world TOML, or the posterior's own new-cage
predictive). Each is run under three policies on the same truth: the benchmark climate, the
open-loop robust plan (optimised once over new cages of the posterior) and replanning: every
R days the census the cage would have produced so far (the observation model, drawn day by
day: :meth:`bsf_robust.model.observation.ObservationNoise.extend`) updates the posterior
(:func:`bsf_robust.decisions.replan.importance_update`) and the remaining days are
re-optimised with the days run so far fixed (:class:`bsf_robust.decisions.control.ControlBox`).
The value of replanning is the paired difference of the truth's paper objective, open loop
minus replanned (positive: replanning is better), with a 95 % CI over the cages (Student's
t: K is small).

A truth drawn from the posterior is never a draw the planner holds (its updates and
scenarios): a cage whose exact parameters are among the planner's draws flatters both plans,
and the replanned one most (its update can find the truth itself).

Cages are independent units (:func:`bsf_robust.core.parallel.run_units`): serial, ``--workers N``
local processes or ``--scheduler ADDRESS`` (Dask); each finished cage is kept in
``<out>.partial/`` until the study is written, so an interrupted study resumes.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.estimates import mean_ci
from ..core.parallel import Execution, run_units, study_key
from ..core.progress import say
from ..core.settings import Settings, group, option
from ..inference.posterior import ParameterDraws
from ..inference.priors import CAGE_EFFECT_ON
from ..model.census import Experiment, World
from ..model.equations import THETA_INDEX
from ..model.observation import NoiseDraws, ObservationNoise, measure
from ..model.parameters import Cage, CageOptions, ParameterSet
from ..model.schedule import Schedule
from ..model.simulate import Simulator
from .control import EGG, MODES, ControlBox, OCPSettings, optimize
from .replan import importance_update

POLICIES: tuple[str, ...] = ("benchmark", "open_loop", "replanned")

#: The fewest draws the planner may hold beside the truths: fewer leave its updates nothing
#: to weigh.
MIN_PLANNER_DRAWS = 10


@dataclass(frozen=True)
class StudyOCPSettings(OCPSettings):
    """The OCP of a closed-loop study: a scenario mode over the posterior's new cages (the
    open-loop plan and every replan; never the parameter set). The mean by default: the
    study's figure, the value of replanning, is a mean over its cages, and the CVaR plan's
    multistart is not bit-identical across processes (1.6e-14 between a loky worker and
    the main process), which a study on joblib or Dask must be."""

    mode: str = option("mean", "mean, cvar or worst: one schedule over S new cages",
                       choices=MODES[1:])


@dataclass(frozen=True)
class ClosedLoopSettings(Settings):
    """A closed-loop study of K virtual cages (benchmark / open-loop plan / replanning)."""

    ocp: StudyOCPSettings = group(StudyOCPSettings, "problem")
    cages: int = option(20, "virtual cages in the study", minimum=1, metavar="K")
    replan_every: int = option(1, "days between replans (the first after R days)",
                               minimum=1, metavar="R")
    scenarios: int = option(50, "new cages the open-loop plan and every replan optimise over",
                            minimum=1, metavar="S")
    draws: int = option(1000, "posterior draws the updates weigh (a seeded subset)",
                        minimum=10, metavar="D")
    effect_nodes: int = option(15, "cage effects simulated per draw in each update, between "
                               "which the cage's likelihood is interpolated", minimum=5)
    seed: int = option(0, "seed of the cages, their censuses and the updates")
    cage: CageOptions = group(CageOptions, "cage")
    execution: Execution = group(Execution, "execution")

    def __post_init__(self):
        super().__post_init__()
        self.ocp.single_cage("a closed-loop study")

    def unit_key(self, *inputs: str) -> str:
        """Hash of what a cage's result depends on (not where it runs): these settings and
        the ``inputs`` (the hashes of the posterior, parameter set and world)."""
        return study_key(self, *inputs)


@dataclass(frozen=True)
class Truths:
    """The virtual cages: theta per cage, their observation noise and where they came from.

    ``origins[k]`` is the posterior draw cage k was made from (an index into the draws given
    to :func:`closed_loop`, which keeps them from the planner); None for cages of a world.
    """

    theta: np.ndarray
    noise: ObservationNoise
    label: str
    origins: np.ndarray | None = None

    @classmethod
    def of_world(cls, world: World, n: int, seed: int, cage: Cage) -> Truths:
        z = np.random.default_rng([seed, 12]).standard_normal(n)
        theta = np.tile(world.params.theta(cage), (n, 1))
        theta[:, THETA_INDEX[CAGE_EFFECT_ON]] *= np.exp(world.cage_sd * z)
        return cls(theta, world.noise, f"world {world.label} (cage sd {world.cage_sd:g})")

    @classmethod
    def of_posterior(cls, draws: ParameterDraws, params: ParameterSet, n: int, seed: int,
                     cage: Cage, noise: NoiseDraws) -> Truths:
        """n new cages of the posterior, each on a draw of its own while that leaves the
        planner :data:`MIN_PLANNER_DRAWS` others; a short posterior's cages share the draws
        the planner does not need (each of them used, each cage with its own effect). Their
        censuses are drawn with the posterior's observation ``noise`` at its median over the
        usable draws: the egg noise, and the deaths beta-binomial at the median dispersion
        where the posterior has one (one noise for all cages, as a world's)."""
        valid = np.flatnonzero(draws.valid(params))
        distinct = min(n, valid.size - MIN_PLANNER_DRAWS)
        if distinct < 1:
            raise InputError(f"{valid.size} usable posterior draws: too few for virtual cages "
                             f"beside the planner's {MIN_PLANNER_DRAWS} (calibrate with more "
                             "--draws, or give --world)", draws.source)
        rng = np.random.default_rng([seed, 13])
        pool = rng.choice(valid, distinct, replace=False)
        pick = np.concatenate([pool, rng.choice(pool, n - distinct)])
        cages = draws.subset(pick).new_cages(seed, stream=7).theta(params, cage)
        usable = noise.subset(valid)
        sigma = float(np.median(usable.egg_sigma_log))
        if usable.death_dispersion is None:
            observation, deaths = ObservationNoise(egg_sigma_log=sigma), "binomial"
        else:
            rho = float(np.median(usable.death_dispersion))
            observation = ObservationNoise(egg_sigma_log=sigma, likelihood="beta-binomial",
                                           death_dispersion=rho)
            deaths = f"beta-binomial, dispersion {rho:.3g}"
        return cls(cages, observation, f"new cages of {draws.source} (egg noise {sigma:.3g}, "
                                       f"deaths {deaths})", pick)


def run_cage(k: int, truth: np.ndarray, truth_noise: ObservationNoise,
             settings: ClosedLoopSettings, open_loop: Schedule, draws: ParameterDraws,
             planner_noise: NoiseDraws, params: ParameterSet) -> dict:
    """One virtual cage under the three policies; the replanned one day by day (its census
    drawn with ``truth_noise``, weighed with the planner draws' ``planner_noise``)."""
    ocp, n, cage = settings.ocp, settings.ocp.n_days, settings.cage.cage()
    sim = Simulator()
    rng = np.random.default_rng([settings.seed, 11, k])
    schedule, observed, ess = open_loop, np.zeros((0, 3)), []
    for day in range(settings.replan_every, n, settings.replan_every):
        applied = Schedule(schedule.temperature_c[:day], schedule.light_h[:day])
        observed = truth_noise.extend(observed, measure(sim.run(applied, truth).states), rng)
        exp = Experiment(f"cage_{k}", cage, applied, *observed.T)
        update = importance_update(exp, draws, planner_noise, params, settings.effect_nodes,
                                   settings.seed * 1009 + k, ocp.threads)
        ess.append(update.effective_sample_size)
        theta = update.draws.theta(params, cage)[: settings.scenarios]
        schedule = optimize(theta, ocp, (schedule, Schedule.benchmark(n)),
                            box=ControlBox(applied=applied)).schedule
    out = {"cage": k, "k_ovi": float(truth[THETA_INDEX[CAGE_EFFECT_ON]]),
           "replans": len(ess), "effective_sample_sizes": ess,
           "replanned_schedule": {"temperature_c": schedule.temperature_c.tolist(),
                                  "light_h": schedule.light_h.tolist()}}
    for policy, plan in zip(POLICIES, (Schedule.benchmark(n), open_loop, schedule),
                            strict=True):
        eggs = sim.run(plan, truth).states[:, EGG]
        out[policy] = {"egg_mass_mg": float(eggs[-1]),
                       "objective": float(ocp.objectives(plan, eggs[None, :])[0])}
    return out


def planner_draws(valid: np.ndarray, truths: Truths, wanted: int, seed: int) -> np.ndarray:
    """The draws the planner holds (sorted indices): a seeded subset of ``wanted`` of the
    ``valid`` draws that are no cage's truth (all of them when fewer are left)."""
    rest = valid if truths.origins is None else np.setdiff1d(valid, truths.origins)
    if rest.size < MIN_PLANNER_DRAWS:
        raise InputError(f"{rest.size} usable posterior draws are no virtual cage's truth: "
                         f"the planner needs {MIN_PLANNER_DRAWS} (calibrate with more --draws, "
                         "or use fewer --cages)")
    rng = np.random.default_rng([seed, 14])
    return np.sort(rng.choice(rest, min(wanted, rest.size), replace=False))


def open_loop_scenarios(n: int, size: int, seed: int) -> np.ndarray:
    """Which of the planner's n draws the open-loop plan optimises over: a seeded sample of
    ``size`` across the posterior, as the draws are chain by chain (the first ones are one
    chain's, and a chain's consecutive draws are correlated)."""
    return np.random.default_rng([seed, 15]).choice(n, min(size, n), replace=False)


def study(settings: ClosedLoopSettings, draws: ParameterDraws, planner_noise: NoiseDraws,
          params: ParameterSet, truths: Truths, store: Path | None = None,
          progress=None) -> tuple[dict, list[dict]]:
    """Run the study (see the module docstring): its summary (``closed_loop.json``) and one
    record per cage; ``store`` keeps finished cages."""
    cage = settings.cage.cage()
    valid = np.flatnonzero(draws.valid(params))
    keep = planner_draws(valid, truths, settings.draws, settings.seed)
    notes = _notes(truths, keep.size, valid.size, settings)
    for note in notes:
        say(progress, f"note: {note}")
    draws, planner_noise = draws.subset(keep), planner_noise.subset(keep)
    scenarios = draws.new_cages(settings.seed, stream=1).theta(params, cage)
    scenarios = scenarios[open_loop_scenarios(len(scenarios), settings.scenarios,
                                              settings.seed)]
    say(progress, f"open-loop {settings.ocp.mode} plan over {len(scenarios)} new cages")
    open_loop = optimize(scenarios, settings.ocp).schedule
    per_cage = replace(settings, ocp=settings.ocp.for_units(settings.execution))
    units = [(f"cage_{k:04d}", (k, truths.theta[k], truths.noise, per_cage, open_loop, draws,
                                planner_noise, params)) for k in range(settings.cages)]
    results = list(run_units(run_cage, units, settings.execution, store,
                             progress).values())
    value = np.array([c["open_loop"]["objective"] - c["replanned"]["objective"]
                      for c in results])
    gain = np.array([c["replanned"]["egg_mass_mg"] - c["open_loop"]["egg_mass_mg"]
                     for c in results])
    summary = {
        "truth": truths.label, "posterior": draws.source, "cages": len(results),
        "replan_every_days": settings.replan_every, "mode": settings.ocp.mode,
        "planner_draws": int(keep.size),
        "truth_draws_held_by_planner": None if truths.origins is None else
        int(np.isin(truths.origins, keep).sum()),
        "notes": notes,
        "open_loop_schedule": {"temperature_c": open_loop.temperature_c.tolist(),
                               "light_h": open_loop.light_h.tolist()},
        "final_egg_mass_mg": {p: _distribution([c[p]["egg_mass_mg"] for c in results])
                              for p in POLICIES},
        "objective": {p: _distribution([c[p]["objective"] for c in results])
                      for p in POLICIES},
        "value_of_replanning": _paired(value),
        "egg_mass_gain_of_replanning_mg": _paired(gain),
        "effective_sample_size_min": float(min((e for c in results
                                                for e in c["effective_sample_sizes"]),
                                               default=float("nan"))),
    }
    return summary, results


def _notes(truths: Truths, kept: int, valid: int, settings: ClosedLoopSettings) -> list[str]:
    """What a short posterior cost the study: fewer draws for the planner, shared truths."""
    notes = []
    held = 0 if truths.origins is None else np.unique(truths.origins).size
    if kept < settings.draws:
        notes.append(f"the planner holds {kept} of the {settings.draws} draws asked for: the "
                     f"posterior has {valid} usable draws"
                     + (f", {held} of them the truths'" if held else ""))
    if held and held < truths.origins.size:
        notes.append(f"{truths.origins.size} virtual cages share {held} posterior draws (each "
                     "cage its own cage effect): too few draws for a truth each beside the "
                     "planner's")
    return notes


def _distribution(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {"mean": float(v.mean()), "p05": float(np.quantile(v, 0.05)),
            "p50": float(np.median(v)), "p95": float(np.quantile(v, 0.95))}


def _paired(values: np.ndarray) -> dict:
    """Mean of a paired difference over the cages with its 95 % CI: Student's t, as K is
    often a few tens or fewer, where the normal interval is too narrow."""
    return mean_ci(values).as_dict()
