"""The design loop in the reference world (issue 22, SPEC section 10): which experiment, what
it is worth, and what it does once run.

Run: `.venv/bin/python benchmarks/design_loop.py --posterior runs/all/calibrate
[--outcomes 32 --workers 2] [--draws 500 --chains 2]`. Steps, in one run:

1. ``bsf-robust design`` on the shipped census's posterior (default candidates and settings):
   the time, EVSI per candidate and the recommendation (``--design DIR`` reads a finished
   run's folder instead).
2. For the recommended experiment and two naive ones (another cage at 25 C; one at the data's
   hottest temperature): the cage synthesised in the TRUTH (data/worlds/reference.toml, its
   cage sd and noise, the project's generator), appended to the census, the model
   recalibrated (``--chains`` x (``--draws`` + ``--draws``)) and the CVaR(0.1) plan over 100
   new cages made; judged on 2,000 new cages of the truth against the world's best plan
   (mean mode over 100 of its own new cages) and the benchmark, with the plan's own
   prediction (held-out mean of its posterior's new cages) against the truth.
3. The same for the posterior without any experiment (the before).

Writes benchmarks/design_loop.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bsf_robust.core.io import current_source
from bsf_robust.core.parallel import Execution
from bsf_robust.core.settings import from_dict
from bsf_robust.decisions.closedloop import Truths
from bsf_robust.decisions.control import EGG, OCPSettings, optimize
from bsf_robust.decisions.design import DesignSettings, default_candidates
from bsf_robust.decisions.planning import level_draws
from bsf_robust.decisions.replan import census_of, load_posterior
from bsf_robust.inference.calibrate import calibrate
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.inference.priors import CAGE_EFFECT_ON, CalibrationSettings
from bsf_robust.model.census import CensusData, ExperimentDesign, World, synthesize
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.model.parameters import Cage, paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import BatchSimulator
from bsf_robust.workflow.stages import OptimizeSettings, run_design, run_optimize
from bsf_robust.workflow.stages.design import DesignArtefact

ROOT = Path(__file__).resolve().parents[1]
WORLD = ROOT / "data" / "worlds" / "reference.toml"


def truth_cages(world: World, n: int, seed: int) -> np.ndarray:
    """n new cages of the world's truth (closed-loop's :class:`Truths`)."""
    return Truths.of_world(world, n, seed, Cage()).theta


def population_means(draws: ParameterDraws, schedule: Schedule, n: int = 400,
                     nodes: int = 10) -> np.ndarray:
    """The mean egg mass of a new cage under the plan for ``n`` draws spread over the whole
    posterior (the tool's :func:`level_draws` on 10 nodes; its summaries' interval takes the
    held-out draws): what the posterior leaves open about the population mean the truth is
    (a few of the 400 may be among the plan's 100 scenario draws; the prediction beside it
    is on held-out ones)."""
    rows = np.linspace(0, len(draws) - 1, n).round().astype(int)
    return level_draws(draws, paper_parameters(), Cage(), schedule,
                       OCPSettings(n_days=schedule.n_days), rows, nodes)


def population_truth(world: World, schedule: Schedule, nodes: int = 24) -> float:
    """The truth's mean egg mass over all its new cages (its cage effect integrated out on
    ``nodes`` Gauss-Hermite points): what a prediction is judged against. The judge's 2,000
    cages estimate it with their own sampling error (for seed 1's set, 0.5 % low)."""
    k_ovi = world.params.theta(Cage())[THETA_INDEX[CAGE_EFFECT_ON]]
    truth = ParameterDraws((CAGE_EFFECT_ON,), np.array([[k_ovi]]), "truth",
                           cage_sd=np.array([world.cage_sd]))
    return float(level_draws(truth, world.params, Cage(), schedule,
                             OCPSettings(n_days=schedule.n_days), np.array([0]), nodes)[0])


def references(world: World) -> tuple[np.ndarray, float, float]:
    """The judge's 2,000 new cages of the truth, and on them the mean egg mass of the world's
    best plan (mean mode over 100 other new cages of it) and of the benchmark."""
    judge_theta = truth_cages(world, 2000, 1)
    best_plan = optimize(truth_cages(world, 100, 2), OCPSettings(mode="mean")).schedule
    best = float(BatchSimulator(14).run(judge_theta, best_plan)[:, -1, EGG].mean())
    bench = float(BatchSimulator(14).run(judge_theta, Schedule.benchmark())[:, -1, EGG].mean())
    return judge_theta, best, bench


def plan_and_judge(draws: ParameterDraws, judge_theta: np.ndarray, best: float,
                   world: World) -> dict:
    """CVaR(0.1) plan over 100 new cages of ``draws``: its mean on the judge's cages of the
    truth (and its ratio to the world's ``best`` on the same cages, paired) and its own
    prediction against the truth's population mean (:func:`population_truth`; against the
    judge's cages beside it), with the posterior's 90 % interval of the population mean
    (:func:`population_means`) and where the truth falls in it."""
    plan = run_optimize(OptimizeSettings(OCPSettings(mode="cvar", alpha=0.1), "100",
                                         held_out=1000), paper_parameters(), draws, {})
    judged = float(BatchSimulator(14).run(judge_theta, plan.schedule)[:, -1, EGG].mean())
    truth = population_truth(world, plan.schedule)
    means = population_means(draws, plan.schedule)
    predicted = plan.summary["held_out"]["egg_mass_mg"]
    return {"truth_mg": judged, "ratio_to_best": judged / best, "predicted_mg": predicted,
            "truth_population_mg": truth, "prediction_error": predicted / truth - 1,
            "prediction_error_judge": predicted / judged - 1,
            "predicted_90_interval_mg": np.quantile(means, [0.05, 0.95]).tolist(),
            "truth_quantile": float(np.mean(means < truth)),
            "temperature_c": [round(float(t), 2) for t in plan.schedule.temperature_c],
            "light_h": [round(float(h), 2) for h in plan.schedule.light_h]}


def this_tree() -> None:
    """Refuse to measure code other than this tree's: a benchmark run from another worktree
    with this one's virtual environment imports the editable install's package."""
    import bsf_robust

    here = Path(bsf_robust.__file__).resolve().parents[1]
    if here != ROOT:
        raise SystemExit(f"bsf_robust is imported from {here}, not {ROOT}: use that tree's "
                         "own .venv (make .venv/.installed-test there)")


def experiment_log_effect(world: World, k: int, census_seed: int | None) -> np.ndarray:
    """The log fecundity effect of :func:`after_experiment`'s cage (one element)."""
    stream = [7, k] if census_seed is None else [census_seed, 7, k]
    return world.cage_sd * np.random.default_rng(stream).standard_normal(1)


def after_experiment(world: World, census: CensusData, cage: ExperimentDesign, k: int,
                     calibration: CalibrationSettings, judge_theta: np.ndarray,
                     best: float, census_seed: int | None = None) -> dict:
    """The loop's second half for one experiment: the cage synthesised in the TRUTH (its own
    cage effect and noise, seeded by ``k`` and, for a study over censuses, the census's
    seed), appended to the census, recalibrated, and the CVaR plan judged
    (:func:`plan_and_judge`) against the world's ``best``."""
    effect = np.exp(experiment_log_effect(world, k, census_seed))
    new = synthesize((cage,), world.params, seed=100 + k if census_seed is None else
                     [census_seed, 100, k], observation=world.noise, cage_effects=effect)
    grown = CensusData((*census.experiments, *new.experiments), census.provenance,
                       f"census + {cage.name}")
    clock = time.perf_counter()
    idata, diag, _, _ = calibrate(grown, calibration, progressbar=False)
    result = plan_and_judge(ParameterDraws.from_idata(idata), judge_theta, best, world)
    return result | {"calibration_seconds": round(time.perf_counter() - clock, 1),
                     "divergences": diag.divergences, "max_r_hat": diag.max_r_hat}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--posterior", default="runs/all/calibrate")
    parser.add_argument("--outcomes", type=int, default=32)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--draws", type=int, default=500)
    parser.add_argument("--chains", type=int, default=2)
    parser.add_argument("--design", help="the folder of a `bsf-robust design` run on "
                        "--posterior with default settings (step 1 is then read, not run)")
    parser.add_argument("--out", default="benchmarks/design_loop.json")
    args = parser.parse_args()
    this_tree()
    world, params = World.load(WORLD), paper_parameters()
    settings = DesignSettings(outcomes=args.outcomes, execution=Execution(workers=args.workers))
    if args.design:
        design = DesignArtefact.load(Path(args.design))
        seconds = design.manifest.seconds
        settings = from_dict(DesignSettings, design.manifest.settings)
    else:
        clock = time.perf_counter()
        design = run_design(settings, Path(args.posterior), params, None, {}, progress=print)
        seconds = time.perf_counter() - clock
    summary = design.summary
    print(f"design: {seconds:.0f} s, recommended {summary['recommended']}")
    draws, _, idata = load_posterior(Path(args.posterior))
    census = census_of(idata)
    judge_theta, best, bench = references(world)
    out = {"source": current_source(), "posterior": args.posterior,
           "recalibration": {"draws": args.draws, "tune": args.draws, "chains": args.chains},
           "design_seconds": round(seconds, 1), "recommended": summary["recommended"],
           "evsi": {r["name"]: {"egg_mass_mg": r["evsi_egg_mass_mg"],
                                "objective": r["evsi_objective"],
                                "net_value_objective": r["net_value_objective"],
                                "cost_objective": r["cost_objective"], "refits": r["refits"],
                                "untrusted": r["untrusted"],
                                "max_khat": r["max_khat"], "min_ess": r["min_ess"],
                                "information_gain": r["information_gain"]}
                    for r in summary["candidates"]},
           "world_best_mg": best, "benchmark_mg": bench,
           "benchmark_population_mg": population_truth(world, Schedule.benchmark()),
           "plans": {}}
    before = plan_and_judge(draws, judge_theta, best, world)
    out["plans"]["no experiment"] = before
    print(f"before: {before}, best {best:.1f}, benchmark {bench:.1f}", flush=True)
    hottest = draws.data_temperature_range_c[1]
    designs = {d.name: d for d in default_candidates(settings, draws.data_temperature_range_c)}
    chosen = [summary["recommended"], "constant_25C", f"constant_{hottest:g}C"]
    for k, name in enumerate(dict.fromkeys(n for n in chosen if n)):
        result = after_experiment(world, census, designs[name], k, CalibrationSettings(
            draws=args.draws, tune=args.draws, chains=args.chains), judge_theta, best)
        out["plans"][name] = result
        print(f"{name}: {result}", flush=True)
        Path(args.out).write_text(json.dumps(out, indent=1) + "\n")
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
