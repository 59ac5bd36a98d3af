"""Parameter recovery of the least-squares fit at a known truth, at two noise levels.

Run: `.venv/bin/python benchmarks/fit_recovery.py`. The truth is the paper set with each of the
12 dynamic parameters scaled by a fixed factor (0.8-1.2); census data come from the shipped
design (8 experiments) with the generator's observation model, once with very low noise
(N0 = 10^7 per sex, egg noise 0.001, nothing missing) and once as shipped (N0 = 300-500, egg
noise 0.1, 3 % missing). Prints estimate, relative error and standard error per parameter, and
the fit's wall time.
"""

from __future__ import annotations

import time

from bsf_robust.inference.fit import fit_census
from bsf_robust.model.census import ExperimentDesign, default_designs, synthesize
from bsf_robust.model.equations import DYNAMIC_PARAMETER_NAMES
from bsf_robust.model.observation import ObservationNoise
from bsf_robust.model.parameters import Cage, paper_parameters

FACTORS = (1.2, 0.85, 1.1, 0.9, 1.15, 0.95, 1.1, 0.9, 1.2, 0.8, 1.1, 0.9)


def main() -> None:
    paper = paper_parameters()
    truth = paper.with_dynamic(**{n: paper.dynamic()[n] * f
                                  for n, f in zip(DYNAMIC_PARAMETER_NAMES, FACTORS, strict=True)})
    low = tuple(ExperimentDesign(d.name, Cage(d.cage.feed, 1e7, 1e7), d.schedule)
                for d in default_designs())
    settings = {
        "low noise (N0 1e7, egg sd 0.001)": synthesize(low, truth, seed=3,
                                                       observation=ObservationNoise(0.001, 0.0)),
        "as shipped (N0 300-500, egg sd 0.1)": synthesize(seed=3, params=truth),
    }
    for label, census in settings.items():
        start = time.perf_counter()
        fit = fit_census(census, starts=4)
        seconds = time.perf_counter() - start
        print(f"\n{label}: 12 parameters, 4 starts, {seconds:.1f} s")
        print(f"{'parameter':>10} {'truth':>10} {'estimate':>10} {'error':>8} {'rel.se':>8}")
        for n, e, s in zip(fit.names, fit.estimates, fit.standard_errors, strict=True):
            t = truth.dynamic()[n]
            print(f"{n:>10} {t:>10.4g} {e:>10.4g} {e / t - 1:>+8.1%} {s / e:>8.1%}")


if __name__ == "__main__":
    main()
