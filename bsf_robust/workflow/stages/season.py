"""The season stages (SPEC section 13): ``season next``, the next cycle's K production cages
of a running season, and ``season simulate``, whole seasons of each policy in known worlds
(:mod:`bsf_robust.decisions.season`)."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ...core.errors import InputError
from ...core.parallel import Execution, discard_partial, partial_store, run_units, study_key
from ...core.progress import Progress, say
from ...core.settings import group, option, to_dict
from ...decisions.season import (
    POLICIES,
    Belief,
    SeasonDecision,
    decide,
    next_cycle_census,
    run_season,
    season_worlds,
    summarise,
)
from ...inference.posterior import Posterior
from ...inference.priors import CalibrationSettings
from ...model.census import CensusData, World
from ...model.observation import ObservationNoise
from ...model.parameters import ParameterSet
from ...model.schedule import Schedule
from ..artefacts import Artefact, Manifest
from ..plots import plot_season_next, plot_season_study, png
from ..registry import Stage, open_posterior, params_of, provenance_of

#: The folder option of ``season next``: the previous call's output, whose posterior it
#: updates.
FROM_DIR = ("--from", {"metavar": "DIR", "dest": "previous", "default": None,
                       "help": "the previous call's --out folder: its posterior is updated "
                       "with the census's new cages (without it, the first cycle)"})


@dataclass(frozen=True)
class SeasonNextSettings(SeasonDecision):
    """The next cycle of a running season."""

    policy: str = option("dual", "how the cycle's cages are chosen (SPEC section 13)",
                         choices=POLICIES)
    cycles_left: int = option(10, "cycles left in the season, this one included",
                              minimum=1, metavar="N")


@dataclass(frozen=True)
class SeasonStudySettings(SeasonDecision):
    """Whole seasons of each policy in worlds around a world file."""

    policies: tuple[str, ...] = option(POLICIES, "the policies compared (same worlds, same "
                                       "cages: common random numbers)", metavar="P")
    cycles: int = option(10, "cycles per season", minimum=1, metavar="C")
    worlds: int = option(20, "truths drawn around the world file", minimum=2, metavar="M")
    spread: float = option(2.0, "the truths' spread around the world file, in multiples of "
                           "the first posterior's", above=0.0)
    wide_share: float = option(0.2, "share of the worlds drawn --wide-spread times the "
                               "first posterior's spread (far outside what it expects)",
                               minimum=0.0, maximum=1.0)
    wide_spread: float = option(4.0, "the wide worlds' spread", above=0.0)
    oracle_cages: int = option(100, "new cages of each truth its oracle (the world's best "
                               "plan, mean mode) is optimised over", minimum=10)
    execution: Execution = group(Execution, "execution")

    def __post_init__(self):
        super().__post_init__()
        bad = [p for p in self.policies if p not in POLICIES]
        if bad or not self.policies:
            raise InputError(f"--policies must name some of {', '.join(POLICIES)}, got "
                             f"{', '.join(self.policies) or 'none'}")


def _schedule_json(schedule: Schedule) -> dict:
    return {"temperature_c": schedule.temperature_c.tolist(), "light_h": schedule.light_h.tolist()}


def _schedule_of(doc: dict) -> Schedule:
    return Schedule(np.asarray(doc["temperature_c"]), np.asarray(doc["light_h"]))


@dataclass(frozen=True, eq=False)
class SeasonNextArtefact(Artefact):
    """``season.json`` (the cycle: per cage its schedule, expected egg mass, information and
    value for the cycles left, the reason; the posterior and its update), ``next_cycle.csv``
    (the cages' census sheets), ``belief.csv`` (the season's posterior, which ``--from``
    updates) and ``season.png``."""

    STAGE = "season next"
    FILES = (("summary", "season.json"), ("sheet", "next_cycle.csv"), ("belief", "belief.csv"))
    summary: dict
    sheet: str
    belief: str


def first_belief(census: CensusData, posterior: Posterior | None, settings: SeasonDecision,
                 params: ParameterSet, progress: Progress = None) -> tuple[Belief, dict]:
    """The season's first posterior: ``posterior``'s draws where given, else the refit
    engine's posterior of ``census`` (Laplace corrected by importance weights)."""
    if posterior is not None:
        if posterior.census is None:
            # Which cages its draws have seen decides which the season's updates count.
            raise InputError("the posterior holds no census (a season updates it with the "
                             "cages it has not seen): calibrate with bsf-robust calibrate",
                             posterior.source)
        belief = Belief.of_draws(posterior.draws, posterior.calibrated_noise("a season"),
                                 tuple(e.name for e in posterior.census), params,
                                 settings.particles, settings.seed)
        return belief, {"method": "posterior", "source": posterior.source}
    say(progress, f"no --posterior: the census's posterior by the refit engine "
        f"({settings.particles} Laplace draws corrected by importance weights)")
    return Belief.refitted(census, CalibrationSettings(), params, settings.particles,
                           settings.seed, settings.max_khat)


def season_next(settings: SeasonNextSettings, census: CensusData, params: ParameterSet,
                posterior: Posterior | None, previous: Path | None,
                provenance: dict[str, str], progress: Progress = None) -> SeasonNextArtefact:
    """The next cycle (module docstring): the season's posterior (the first, or the previous
    call's updated with the census's new cages), the policy's K schedules, their sheets."""
    calibration = posterior.calibration if posterior is not None else CalibrationSettings()
    if previous is None:
        belief, update = first_belief(census, posterior, settings, params, progress)
        cycle, plan, first_plan = 0, None, None
    else:
        before = SeasonNextArtefact.load(previous)
        state = before.summary
        if state["policy"] != settings.policy:
            raise InputError(f"the season ran policy {state['policy']}, not {settings.policy}",
                             str(previous))
        belief = Belief.from_csv_text(before.belief, str(previous / "belief.csv"))
        expected = [c["name"] for c in state["cages"]]
        missing = [n for n in expected if n not in {e.name for e in census}]
        if missing:
            raise InputError(f"the census lacks the last cycle's cages {', '.join(missing)}: "
                             "append their records first", census.source)
        cycle = state["cycle"] + 1
        plan, first_plan = _schedule_of(state["plan"]), _schedule_of(state["first_plan"])
        if settings.policy == "plan-once":
            update = {"method": "none", "reason": "plan-once never updates"}
            belief = replace(belief, seen=tuple(e.name for e in census))
        else:
            say(progress, f"updating the season's posterior with "
                f"{sum(e.name not in belief.seen for e in census)} new cages")
            belief, update = belief.updated(census, settings, params, calibration,
                                            settings.seed * 1000 + cycle - 1)
    say(progress, f"cycle {cycle}: {settings.cages} cages by {settings.policy}, "
        f"{settings.cycles_left} cycles left")
    decision = decide(settings.policy, belief, settings, params, cycle, settings.cycles_left,
                      plan, first_plan)
    sheet = next_cycle_census(decision, settings, cycle, census)
    cages = [{"name": e.name, **_schedule_json(u), **c}
             for e, u, c in zip(sheet, decision.schedules, decision.cages, strict=True)]
    summary = {
        "cycle": cycle, "policy": settings.policy, "cycles_left": settings.cycles_left,
        "cages": cages, "plan": _schedule_json(decision.plan),
        "first_plan": _schedule_json(decision.plan if first_plan is None else first_plan),
        "probes": list(decision.probes),
        "posterior": {"draws": len(belief.draws), "effective_sample_size": belief.ess,
                      "refits": belief.refits, "updates": belief.updates,
                      "cages_seen": len(belief.seen), "source": belief.draws.source},
        "update": update,
    }
    figure = png(plot_season_next, summary)
    return SeasonNextArtefact(Manifest("season next", to_dict(settings), provenance),
                              {"season.png": figure}, summary, sheet.to_csv_text(),
                              belief.to_csv_text())


def _next_command(settings: SeasonNextSettings, args, say) -> None:
    clock = time.perf_counter()
    census = CensusData.load(args.data)
    posterior = open_posterior(args.posterior, say) if args.posterior else None
    previous = Path(args.previous) if args.previous else None
    names = ["data", "params", *(["posterior"] if args.posterior else [])]
    artefact = season_next(settings, census, params_of(args), posterior, previous,
                           provenance_of(args, *names), say)
    artefact.save(args.out, time.perf_counter() - clock)
    s = artefact.summary
    for c in s["cages"]:
        eggs = c["expected_egg_mass_mg"]
        print(f"{c['name']}: {np.mean(c['temperature_c']):.1f} C mean, expected "
              f"{eggs['mean']:.1f} mg (90 % {eggs['p05']:.1f} .. {eggs['p95']:.1f}); "
              f"{c['reason']}")
    print(f"cycle {s['cycle']} ({s['policy']}); posterior update: {s['update']['method']}; "
          f"wrote {args.out}/ (next_cycle.csv: fill in and append to the census)")


@dataclass(frozen=True, eq=False)
class SeasonStudyArtefact(Artefact):
    """``season.json`` (the regret per policy with paired CIs over worlds, eggs per cycle x
    the oracle's, the cycles to within 2 %, dual against the others; every world's season)
    and ``season.png`` (the regret curves)."""

    STAGE = "season simulate"
    FILES = (("summary", "season.json"),)
    summary: dict


def season_study(settings: SeasonStudySettings, world: World, params: ParameterSet,
                 posterior: Posterior | None, provenance: dict[str, str],
                 store: Path | None = None, progress: Progress = None) -> SeasonStudyArtefact:
    """Seasons of each policy in ``settings.worlds`` truths around ``world`` (module
    docstring of :mod:`bsf_robust.decisions.season`); the first posterior is ``posterior``'s
    (with its census) or the refit engine's of the world's census (seed ``settings.seed``).
    Units (world x policy) run on ``settings.execution``; ``store`` keeps finished ones."""
    census = posterior.census if posterior is not None and posterior.census else \
        world.synthesize(settings.seed)
    first, origin = first_belief(census, posterior, settings, params, progress)
    calibration = posterior.calibration if posterior is not None else CalibrationSettings()
    say(progress, f"{settings.worlds} worlds around {world.label} (their oracles)")
    worlds = season_worlds(world.params, world.cage_sd, world.noise, first, params,
                           settings.worlds, settings.spread, settings.wide_share,
                           settings.wide_spread, settings, settings.seed,
                           settings.oracle_cages)
    units = [(f"world_{w.index:03d}_{policy}", (w, policy, first, census, settings, params,
                                                calibration, settings.cycles))
             for w in worlds for policy in settings.policies]
    results = list(run_units(run_season, units, settings.execution, store, progress).values())
    summary = summarise(results, settings.policies, settings.cycles) | {
        "world": world.label, "first_posterior": origin,
        "truths": f"{settings.worlds} truths: the parameters of {world.label} moved by "
                  f"{settings.spread:g}x a draw's deviation from the first posterior's mean "
                  f"(temperatures in degrees, rates by factors), the last "
                  f"{settings.wide_share:.0%} by {settings.wide_spread:g}x; each cage's "
                  f"fecundity effect sd {world.cage_sd:g}; oracle: the mean-mode plan over "
                  "100 new cages of the truth; judged on 400 others",
        "seasons": results}
    figure = png(plot_season_study, summary)
    return SeasonStudyArtefact(Manifest("season simulate", to_dict(settings), provenance),
                               {"season.png": figure}, summary)


def posterior_world(posterior: Posterior, params: ParameterSet) -> World:
    """A world at the centre of ``posterior``: each calibrated parameter, the cage sd and
    the egg noise at their posterior medians (``all``'s season study: its truths are drawn
    around what the run's own census says, whatever census that is)."""
    draws = posterior.draws
    values = {name: float(np.median(draws.values[:, j])) for j, name in enumerate(draws.names)}
    noise = posterior.calibrated_noise("a season")
    return World(params.with_values(values, posterior.source),
                 float(np.median(draws.cage_sd)) if draws.cage_sd is not None else 0.0,
                 ObservationNoise(egg_sigma_log=float(np.median(noise.egg_sigma_log))),
                 label="the posterior's medians")


def _study_step(settings: SeasonStudySettings, inputs, progress: Progress
                ) -> SeasonStudyArtefact:
    """``all``'s season study: worlds around the run's posterior (:func:`posterior_world`)."""
    posterior = inputs.posterior
    return season_study(settings, posterior_world(posterior, inputs.params), inputs.params,
                        posterior, inputs.provenance, None, progress)


def _simulate_command(settings: SeasonStudySettings, args, say) -> None:
    clock = time.perf_counter()
    world = World.load(args.world)
    posterior = open_posterior(args.posterior, say) if args.posterior else None
    names = ["world", "params", *(["posterior"] if args.posterior else [])]
    provenance = provenance_of(args, *names)
    store = partial_store(Path(args.out)) / study_key(settings, json.dumps(provenance,
                                                                           sort_keys=True))
    artefact = season_study(settings, world, params_of(args), posterior, provenance, store,
                            say)
    artefact.save(args.out, time.perf_counter() - clock)
    discard_partial(Path(args.out))
    for policy, row in artefact.summary["policies"].items():
        regret = row["cumulative_regret"]
        ci = "" if regret["ci"] is None else f" (95 % CI {regret['ci'][0]:.2%} .. " \
            f"{regret['ci'][1]:.2%})"
        print(f"{policy:>16}: cumulative regret {regret['mean']:.2%}{ci} of the oracle's eggs")
    print(f"wrote {args.out}/")


STAGES = (
    Stage("season next", "the next cycle of a season: K production cages that also learn",
          "The next cycle's K production cages (SPEC section 13): the season's posterior "
          "(--posterior's draws, or the census's by the refit engine; with --from the "
          "previous call's, updated with the census's new cages: exact reweighting where "
          "it can be trusted, a refit of the whole census where not), the policy's K "
          "schedules (dual: probes where what their censuses teach the cages of the cycles "
          "left is worth more than the eggs they cost). Writes next_cycle.csv (the cages' "
          "census sheets), season.json, season.png and belief.csv.",
          SeasonNextSettings, _next_command,
          {"data": True, "posterior": False, "params": False},
          outputs=(("--out", {"metavar": "DIR", "required": True,
                              "help": "output folder (written atomically)"}), FROM_DIR),
          artefact=SeasonNextArtefact,
          epilog="Example:\n  bsf-robust season next --data data/synthetic/census.csv "
          "--posterior runs/posterior --cages 4 --cycles-left 10 --out runs/season/c00\n"
          "  then fill in next_cycle.csv, append it to the census and\n  bsf-robust season "
          "next --data census.csv --cages 4 --cycles-left 9 --from runs/season/c00 --out "
          "runs/season/c01"),
    Stage("season simulate", "whole seasons of each policy in known worlds (regret)",
          "Seasons of C cycles of K cages under each policy in M truths around --world "
          "(wider than the first posterior; a share far outside it), the same cages and "
          "noise for every policy, each judged against its world's best plan: cumulative "
          "regret with paired CIs, eggs per cycle x the oracle's, cycles to within 2 %. "
          "Units (world x policy) run serially, on --workers or on --scheduler; finished "
          "ones wait in <out>.partial/ so an interrupted study resumes.",
          SeasonStudySettings, _simulate_command,
          {"world": True, "posterior": False, "params": False}, artefact=SeasonStudyArtefact,
          step=_study_step,
          epilog="Example:\n  bsf-robust season simulate --world data/worlds/reference.toml "
          "--posterior runs/posterior --cycles 10 --cages 4 --worlds 20 --workers 2 --out "
          "runs/season-study"),
)
