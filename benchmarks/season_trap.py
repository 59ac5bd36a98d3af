"""Is there a world where passive learning stops short of the truth, and is dual stuck there
too (SPEC section 13, issue 39's passive trap)?

A world built so that the decision lives where the plan never goes: the season's first
posterior holds two hypotheses about the egg curve's upper limb (T_let_egg at
``--limbs``, half the draws each, fecundity spread ``--spread`` on the log scale); the
truth has the higher one. Under both hypotheses the CVaR plan keeps below the lower limb's
fall-off, where the two curves agree, so the plan cages' censuses cannot tell them apart
and passive replans the same cautious schedule every cycle; a probe a few degrees warmer
sees which limb holds. Every policy's season runs in this one world on the same cages
(common random numbers, :func:`bsf_robust.decisions.season.run_season`), each cycle's eggs
against the world's best plan (the oracle), with the cycles' mean temperatures and probes.

Run: ``.venv/bin/python benchmarks/season_trap.py [--cycles 6 --cages 4 --particles 300]``.
Writes benchmarks/season_trap.json.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
from _common import ROOT, this_tree, write_json

from bsf_robust.decisions.control import default_starts, optimize
from bsf_robust.decisions.season import (
    POLICIES,
    Belief,
    SeasonDecision,
    SeasonWorld,
    decide,
    run_season,
)
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.inference.priors import CAGE_EFFECT_ON, CalibrationSettings
from bsf_robust.model.census import CensusData
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.model.observation import NoiseDraws, ObservationNoise
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.workflow.worlds import SHIPPED_CENSUS

CAGE_SD, EGG_SIGMA = 0.15, 0.1


def first_belief(paper, limbs, n, spread, seen) -> Belief:
    draws = ParameterDraws.from_prior(paper, n, sigma_log=spread, seed=0,
                                      names=("k_ovi", "gamma_f", "T_let_egg"))
    values = draws.values.copy()
    values[:, 2] = np.where(np.arange(n) % 2 == 0, *limbs)
    draws = replace(draws, values=values, cage_sd=np.full(n, CAGE_SD))
    return Belief(draws, NoiseDraws(np.full(n, EGG_SIGMA)), np.zeros(n), seen)


def trap_world(paper, t_let_egg, settings, first) -> SeasonWorld:
    theta = paper.theta(settings.cage.cage())
    theta[THETA_INDEX["T_let_egg"]] = t_let_egg
    cages = np.tile(theta, (500, 1))
    cages[:, THETA_INDEX[CAGE_EFFECT_ON]] *= np.exp(
        CAGE_SD * np.random.default_rng([0, 35]).standard_normal(500))
    first_plan = decide("passive", first, settings, paper, 0, 2, None, None).plan
    oracle = optimize(cages[:100], replace(settings.ocp, mode="mean"),
                      (first_plan, *default_starts(settings.ocp.n_days))).schedule
    return SeasonWorld(0, theta, CAGE_SD, ObservationNoise(missing_fraction=0.0), oracle,
                       cages[100:], False)


def main() -> None:
    this_tree()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--limbs", default="37.0,41.0")
    parser.add_argument("--spread", type=float, default=0.05)
    parser.add_argument("--cycles", type=int, default=6)
    parser.add_argument("--cages", type=int, default=4)
    parser.add_argument("--particles", type=int, default=300)
    parser.add_argument("--scenarios", type=int, default=20)
    parser.add_argument("--outcomes", type=int, default=16)
    parser.add_argument("--policies", default=",".join(POLICIES))
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "season_trap.json"))
    args = parser.parse_args()
    paper = paper_parameters()
    limbs = tuple(float(v) for v in args.limbs.split(","))
    census = CensusData.load(SHIPPED_CENSUS)
    # The trap's belief is the whole first posterior: the shipped cages count as seen, and
    # no refit (which would forget the two hypotheses for the census's own posterior).
    settings = SeasonDecision(cages=args.cages, particles=args.particles,
                              scenarios=args.scenarios, outcomes=args.outcomes, refit=False,
                              min_ess=1.0, max_khat=1e9)
    first = first_belief(paper, limbs, args.particles, args.spread,
                         tuple(e.name for e in census))
    clock = time.perf_counter()
    world = trap_world(paper, max(limbs), settings, first)
    oracle_t = world.oracle.temperature_c
    print(f"oracle: {oracle_t.min():.1f}-{oracle_t.max():.1f} C, "
          f"{world.judged(world.oracle):.1f} mg")
    truth_limb = first.draws.values[:, 2] == max(limbs)
    results = {}
    for policy in args.policies.split(","):
        start = time.perf_counter()
        season = run_season(world, policy, first, census, settings, paper,
                            CalibrationSettings(), args.cycles)
        rows = season["cycles"]
        results[policy] = {
            "share_of_oracle": season["share_of_oracle"],
            "ratio_to_oracle_per_cycle": [r["ratio_to_oracle"] for r in rows],
            "probes_per_cycle": [r["probes"] for r in rows],
            "mean_temperature_c_per_cycle": [float(np.mean([s["temperature_c"]
                                                            for s in r["schedules"]]))
                                             for r in rows],
            "seconds": time.perf_counter() - start}
        r = results[policy]
        print(f"{policy:>16}: share {r['share_of_oracle']:.3f}; x oracle "
              + " ".join(f"{v:.3f}" for v in r["ratio_to_oracle_per_cycle"])
              + "; probes " + " ".join(str(v) for v in r["probes_per_cycle"])
              + "; mean C " + " ".join(f"{v:.1f}" for v in r["mean_temperature_c_per_cycle"])
              + f"; {r['seconds']:.0f} s", flush=True)
    write_json(args.out, {"oracle_egg_mass_mg": world.judged(world.oracle),
                          "prior_weight_on_truth_limb": float(first.weights[truth_limb].sum()),
                          "policies": results,
                          "seconds": time.perf_counter() - clock}, vars(args))


if __name__ == "__main__":
    main()
