"""Decision quality in worlds with a known truth: calibrate on a census of the world, plan,
and judge the plans on new cages of the WORLD.

Run: `.venv/bin/python benchmarks/decision_quality.py [--draws 150]`. Two worlds: one whose
egg and energy curves fall off lower than the paper's (census up to 32 C) and the paper's
own (cage sd 0.1). For each: the benchmark, the paper's nominal plan and the CVaR (alpha 0.2)
plan from the calibrated posterior, simulated on 500 new cages of the world (mean, p05),
with the plan's own 5-95 % predictive band for its egg mass, and the share of new cages on
which the plan lays at least 13 % more than the benchmark. `tests/test_decisions.py` checks
the first world's targets at quick settings.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bsf_robust.decisions.control import EGG, OCPSettings
from bsf_robust.inference.calibrate import calibrate
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.model.census import World
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.model.observation import ObservationNoise
from bsf_robust.model.parameters import Cage, paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import BatchSimulator
from bsf_robust.workflow.stages import OptimizeSettings, run_optimize

LOW_LIMBS = {"T_let_egg": 36.5, "dT_egg": 1.8, "T_let_energy": 37.0, "dT_energy": 9.0}


def low_limbs_world() -> World:
    """Egg and energy curves falling off lower than the paper's; cage sd 0.2."""
    return World(paper_parameters().with_values(LOW_LIMBS), cage_sd=0.2,
                 noise=ObservationNoise(), label="low limbs")


def judge(world: World, census_seed: int, settings: CalibrationSettings) -> dict:
    """Calibrate, plan (nominal and CVaR 0.2) and simulate on 500 new cages of the world."""
    census = world.synthesize(census_seed)
    idata, diag, _, _ = calibrate(census, settings, progressbar=False)
    paper = paper_parameters()
    draws = ParameterDraws.from_idata(idata)
    robust = run_optimize(OptimizeSettings(OCPSettings(mode="cvar", alpha=0.2), scenarios=40,
                                           held_out=min(1000, len(draws) - 60)),
                          paper, draws, {})
    nominal = run_optimize(OptimizeSettings(), paper, None, {})
    theta = np.tile(world.params.theta(Cage()), (500, 1))
    theta[:, THETA_INDEX["k_ovi"]] *= np.exp(world.cage_sd * np.random.default_rng(
        census_seed + 1).standard_normal(500))
    sim = BatchSimulator(14)
    finals = {name: sim.run(theta, schedule)[:, -1, EGG] for name, schedule in (
        ("benchmark", Schedule.benchmark()), ("nominal", nominal.schedule),
        ("cvar", robust.schedule))}
    return {"finals": finals, "band": robust.summary["held_out"]["egg_mass_mg_band"],
            "diag": diag, "robust": robust}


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
        out = judge(world, seed, settings)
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
