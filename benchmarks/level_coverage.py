"""How well a census of the reference world's design tells the level of a new cage (issue
22's loop: is a 5 % prediction error luck or bias?): K censuses of the world (its generator:
the shipped one, seed 20261213, and seeds 1..K-1), each calibrated, and per census the posterior's
prediction of the benchmark schedule's mean egg mass over new cages, its 90 % interval
(:func:`bsf_robust.workflow.worlds.population_means`) and where the truth falls in it.
A posterior that is right about its own uncertainty puts the truth's quantiles uniform and
inside its 90 % intervals 9 times in 10.

Run: `.venv/bin/python benchmarks/level_coverage.py [--censuses 8 --draws 500 --chains 2]`.
Writes benchmarks/level_coverage.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _common import this_tree, write_json

from bsf_robust.inference.calibrate import calibrate
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.model.census import World
from bsf_robust.model.schedule import Schedule
from bsf_robust.workflow.worlds import (
    REFERENCE_WORLD,
    SHIPPED_SEED,
    judge_cages,
    mean_egg_mass,
    population_means,
    population_truth,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--censuses", type=int, default=8)
    parser.add_argument("--draws", type=int, default=500)
    parser.add_argument("--chains", type=int, default=2)
    parser.add_argument("--out", default="benchmarks/level_coverage.json")
    args = parser.parse_args()
    this_tree()
    world, schedule = World.load(REFERENCE_WORLD), Schedule.benchmark()
    judged = mean_egg_mass(judge_cages(world), schedule)
    truth = population_truth(world, schedule)
    settings = CalibrationSettings(draws=args.draws, tune=args.draws, chains=args.chains)
    rows = []
    for seed in (SHIPPED_SEED, *range(1, args.censuses)):
        clock = time.perf_counter()
        idata, diag, _, _ = calibrate(world.synthesize(seed), settings, progressbar=False)
        means = population_means(ParameterDraws.from_idata(idata), schedule)
        lo, hi = np.quantile(means, [0.05, 0.95])
        rows.append({"seed": seed, "predicted_mg": float(means.mean()),
                     "interval_90_mg": [float(lo), float(hi)],
                     "error": float(means.mean() / truth - 1),
                     "truth_quantile": float(np.mean(means < truth)),
                     "max_r_hat": diag.max_r_hat, "divergences": diag.divergences,
                     "seconds": round(time.perf_counter() - clock, 1)})
        print(rows[-1], flush=True)
    errors = np.array([r["error"] for r in rows])
    out = {"truth_mg": truth, "judge_mg": judged, "mean_error": float(errors.mean()),
           "sd_error": float(errors.std(ddof=1)),
           "within_5_percent": int(np.sum(np.abs(errors) <= 0.05)),
           "inside_90_interval": int(sum(r["interval_90_mg"][0] <= truth
                                         <= r["interval_90_mg"][1] for r in rows)),
           "censuses": rows}
    print({k: v for k, v in out.items() if k != "censuses"})
    write_json(args.out, out, vars(args) | {"world": REFERENCE_WORLD.name})


if __name__ == "__main__":
    main()
