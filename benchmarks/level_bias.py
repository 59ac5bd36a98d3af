"""Where a posterior's egg-mass level comes from (issue 22's loop: the prediction stays about
5 % high): the benchmark schedule's mean final egg mass over new cages of the posterior,
against the same over new cages of the reference world's truth, and again with one parameter
(or curve limb) of every draw set to its truth, the cage effects kept.

Run: `.venv/bin/python benchmarks/level_bias.py --posterior runs/ship/calibrate`. Writes
benchmarks/level_bias.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from bsf_robust.core.io import current_source
from bsf_robust.decisions.closedloop import Truths
from bsf_robust.decisions.control import EGG
from bsf_robust.decisions.replan import load_posterior
from bsf_robust.inference.priors import CAGE_EFFECT_ON
from bsf_robust.model.census import World
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.model.parameters import Cage
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import BatchSimulator

ROOT = Path(__file__).resolve().parents[1]
WORLD = ROOT / "data" / "worlds" / "reference.toml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--posterior", default="runs/ship/calibrate")
    parser.add_argument("--out", default="benchmarks/level_bias.json")
    args = parser.parse_args()
    world = World.load(WORLD)
    draws = load_posterior(Path(args.posterior))[0].new_cages(seed=3)
    simulator, schedule = BatchSimulator(14), Schedule.benchmark()
    truth = world.params.theta(Cage())
    theta = draws.theta(world.params, Cage())

    def mean_egg_mass(th: np.ndarray) -> float:
        return round(float(simulator.run(th, schedule)[:, -1, EGG].mean()), 1)

    out = {"source": current_source(), "posterior": args.posterior,
           "truth_mg": mean_egg_mass(Truths.of_world(world, 2000, 1, Cage()).theta),
           "posterior_mg": mean_egg_mass(theta), "with_truth_of": {}}
    groups = [[n] for n in draws.names if not n.startswith(("T_let_", "dT_"))]
    for names in [*groups, ["T_let_energy", "dT_energy"], ["T_let_egg", "dT_egg"]]:
        th = theta.copy()
        for name in names:
            j = THETA_INDEX[name]
            # k_ovi carries each new cage's effect: replace the parameter, keep the effect.
            scale = (th[:, j] / draws.values[:, draws.names.index(name)]
                     if name == CAGE_EFFECT_ON else 1.0)
            th[:, j] = truth[j] * scale
        means = {n: [round(float(draws.values[:, draws.names.index(n)].mean()), 4),
                     round(float(truth[THETA_INDEX[n]]), 4)] for n in names}
        out["with_truth_of"]["+".join(names)] = {"mg": mean_egg_mass(th),
                                                 "posterior_mean_and_truth": means}
        print(names, out["with_truth_of"]["+".join(names)], flush=True)
    print(f"posterior {out['posterior_mg']} mg, truth {out['truth_mg']} mg")
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
