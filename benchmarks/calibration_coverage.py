"""Calibration check of the posterior: how often do 90 % intervals contain the truth?

Run: `.venv/bin/python benchmarks/calibration_coverage.py [--replicates 10]`. Each replicate
draws a true parameter set from the prior (lognormal, sigma_log 0.3, around the paper),
simulates the shipped census design from it with the generator's observation model, calibrates
(2 chains x 300 draws, 300 tuning) and records, per parameter, whether the central 90 %
posterior interval contains the truth. A calibrated posterior covers ~90 % of the time;
with R replicates x 12 parameters the binomial standard error of the overall rate is
sqrt(0.09 / (12 R)) if parameters were independent.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from bsf_robust.calibrate import CalibrationSettings, calibrate
from bsf_robust.data import synthesize
from bsf_robust.parameters import paper_parameters
from bsf_robust.posterior import ParameterDraws


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replicates", type=int, default=10)
    parser.add_argument("--draws", type=int, default=300)
    args = parser.parse_args()
    paper = paper_parameters()
    truths = ParameterDraws.from_prior(paper, args.replicates, seed=123)
    hits = []
    start = time.perf_counter()
    for r in range(args.replicates):
        truth = paper.with_dynamic(**dict(zip(truths.names, truths.values[r], strict=True)))
        census = synthesize(params=truth, seed=1000 + r)
        settings = CalibrationSettings(draws=args.draws, tune=args.draws, chains=2, cores=2,
                                       seed=r)
        idata, diag, _, _ = calibrate(census, settings, paper, progressbar=False)
        post = ParameterDraws.from_idata(idata)
        lo, hi = np.quantile(post.values, [0.05, 0.95], axis=0)
        hit = (lo <= truths.values[r]) & (truths.values[r] <= hi)
        hits.append(hit)
        print(f"replicate {r + 1}: covered {hit.sum()}/12, worst R-hat {diag.max_r_hat:.3f}, "
              f"{diag.divergences} divergences", flush=True)
    hits = np.array(hits)
    print(f"\n90 % interval coverage over {args.replicates} replicates "
          f"({time.perf_counter() - start:.0f} s):")
    for j, name in enumerate(truths.names):
        print(f"{name:>8}: {hits[:, j].mean():.0%}")
    print(f"overall: {hits.mean():.1%} of {hits.size} intervals")


if __name__ == "__main__":
    main()
