"""The default calibration (SPEC section 7 model) on the shipped census, against its targets.

Run: `.venv/bin/python benchmarks/calibration_default.py [--data CSV] [--compare-draws 150]`.
First the default `bsf-robust calibrate` settings (4 chains x 1000 + 1000, rate constants,
curve upper limbs, cage effects, `init=laplace`) with wall time, worst R-hat, smallest bulk
ESS and divergences against the targets (under 5 minutes on 2 cores, R-hat <= 1.01, bulk ESS
>= 400, divergences < 0.5 %), and the posterior of the limbs and cage_sd against the world the
census came from. Then, side by side on one chain of --compare-draws tuning and draws each,
the initialisations: leapfrog steps per draw, step size, seconds and the smallest bulk ESS per
second of `laplace` against PyMC's `jitter+adapt_diag` and `jitter+adapt_full`.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bsf_robust.inference.calibrate import calibrate
from bsf_robust.inference.priors import CAGE_SD_NAME, LIMB_NAMES, CalibrationSettings
from bsf_robust.model.census import CensusData, World
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.workflow.worlds import REFERENCE_WORLD


def run(census: CensusData, settings: CalibrationSettings) -> tuple:
    start = time.perf_counter()
    idata, diag, summary, _ = calibrate(census, settings, progressbar=False)
    return idata, diag, summary, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/synthetic/census.csv")
    parser.add_argument("--compare-draws", type=int, default=150)
    parser.add_argument("--skip-default", action="store_true")
    args = parser.parse_args()
    census = CensusData.load(args.data)
    if not args.skip_default:
        settings = CalibrationSettings()
        idata, diag, _, seconds = run(census, settings)
        n = settings.chains * settings.draws
        print(f"default calibration ({settings.chains} x {settings.draws} + {settings.tune}, "
              f"{len(settings.parameter_names())} model parameters + cage effects): "
              f"{seconds:.0f} s in all ({diag.sampling_seconds:.0f} s sampling; target < 300)")
        print(f"  worst R-hat {diag.max_r_hat:.4f} (<= 1.01), smallest bulk ESS "
              f"{diag.min_ess_bulk:.0f} (>= 400), divergences {diag.divergences} of {n} "
              f"({diag.divergences / n:.2%}; < 0.5 %), leapfrog steps per draw "
              f"{float(idata.sample_stats['n_steps'].mean()):.1f}")
        print(f"  {'parameter':<14}{'truth':>8}{'mean':>9}{'sd':>8}{'5 %':>9}{'95 %':>9}")
        world = World.load(REFERENCE_WORLD)  # the shipped census's truth
        truth = {n: world.params.theta()[THETA_INDEX[n]] for n in LIMB_NAMES} | {
            CAGE_SD_NAME: world.cage_sd}
        for name in (*LIMB_NAMES, CAGE_SD_NAME):
            values = idata.posterior[name].values.ravel()
            lo, hi = np.quantile(values, [0.05, 0.95])
            print(f"  {name:<14}{truth[name]:>8g}{values.mean():>9.3f}{values.std():>8.3f}"
                  f"{lo:>9.3f}{hi:>9.3f}")
    k = args.compare_draws
    print(f"initialisations side by side (1 chain, {k} + {k}):")
    for init in ("laplace", "jitter+adapt_diag", "jitter+adapt_full"):
        settings = CalibrationSettings(draws=k, tune=k, chains=1, cores=1, init=init)
        idata, diag, _, seconds = run(census, settings)
        stats = idata.sample_stats
        print(f"  {init:<18} {seconds:6.0f} s  steps/draw {float(stats['n_steps'].mean()):6.1f}"
              f"  step size {float(stats['step_size'].mean()):.3f}  min bulk ESS "
              f"{diag.min_ess_bulk:5.0f} ({diag.min_ess_bulk / seconds:.2f}/s)  divergences "
              f"{diag.divergences}")


if __name__ == "__main__":
    main()
