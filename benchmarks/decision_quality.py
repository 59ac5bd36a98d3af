"""Decision quality in worlds with a known truth: calibrate on a census of the world, plan,
and judge the plans on new cages of the WORLD.

Run: `.venv/bin/python benchmarks/decision_quality.py [--draws 150]`. Two worlds: one whose
egg and energy curves fall off lower than the paper's (census up to 32 C) and the paper's
own (cage sd 0.1). For each: the benchmark, the paper's nominal plan and the CVaR (alpha 0.2)
plan from the calibrated posterior, simulated on 500 new cages of the world (mean, p05),
with the plan's own 5-95 % predictive band for its egg mass, and the share of new cages on
which the plan lays at least 13 % more than the benchmark. `tests/test_decisions.py` checks
the first world's targets at quick settings through the same judge
(:func:`bsf_robust.workflow.worlds.calibrate_plan_and_judge`).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.model.census import World
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.workflow.worlds import calibrate_plan_and_judge, low_limbs_world


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=150)
    args = parser.parse_args()
    settings = CalibrationSettings(draws=args.draws, tune=args.draws, chains=2, seed=3)
    paper = paper_parameters()
    worlds = (("low limbs", low_limbs_world(), 41),
              ("paper", World(paper, cage_sd=0.1, label="paper"), 43))
    for label, world, seed in worlds:
        start = time.perf_counter()
        out = calibrate_plan_and_judge(world, seed, settings)
        f = out["finals"]
        print(f"world '{label}' ({time.perf_counter() - start:.0f} s; calibration R-hat "
              f"{out['diag'].max_r_hat:.3f}, {out['diag'].divergences} divergences):")
        for name, values in f.items():
            share = np.mean(values >= 1.13 * f["benchmark"])
            print(f"  {name:<10} mean {values.mean():6.1f} mg  p05 "
                  f"{np.percentile(values, 5):6.1f}  mean / benchmark's "
                  f"{values.mean() / f['benchmark'].mean():.3f}, cages >= 1.13 x benchmark "
                  f"{share:.2f}")
        print(f"  the CVaR plan's own 5-95 % predictive band {out['band'][0]:.1f} .. "
              f"{out['band'][1]:.1f} mg; the world's mean {f['cvar'].mean():.1f} mg; CVaR plan / "
              f"nominal plan {f['cvar'].mean() / f['nominal'].mean():.2f}")


if __name__ == "__main__":
    main()
