"""Scenario OCP on heavy-tailed scenarios: new cages drawn from the section 7 PRIOR.

Run: `.venv/bin/python benchmarks/ocp_heavy_tails.py [--sizes 100,150,200]`. The prior's
rate constants, curve upper limbs (T_let_egg anywhere from about 35 C up) and cage effects
make the egg losses of one schedule spread over an order of magnitude: the case in which a
prototype's mean mode stalled. For each S, mean and CVaR (alpha 0.1) are solved once from the
benchmark warm start (IPOPT status, iterations, seconds, objective, Sum T). Measured
2026-12-13: at S = 100 mean converges (71 iterations, 1.7 s) and CVaR ends in
Maximum_Iterations_Exceeded (500 iterations, 23 s); on another draw of 400 prior cages mean
took 56-111 iterations at S = 100-200 and CVaR failed at 100 and 200, needing 279 at 150.
The open convergence issue: the epigraph form with a limited-memory Hessian over S + 29
variables. Through `control.optimize` (all warm starts, CVaR continued from the mean
solution) every start fails at S = 100; the warm dim start (35 C / 8 h) is Invalid_Number
at iteration 0 because 2 of the 100 prior cages have T_let_energy 25-28 C with dT_energy
about 4 C: the energy curve stays positive but its rate explodes near 35 C and the states
diverge (NaN). Such worlds are what the energy limb's wide prior admits (5-95 % 28.7-51.4
C); a calibrated posterior excludes them.
"""

from __future__ import annotations

import argparse

import numpy as np

from bsf_robust.calibrate import Calibration
from bsf_robust.control import OCPSettings, ScheduleOptimizer
from bsf_robust.data import default_designs, synthesize
from bsf_robust.parameters import paper_parameters
from bsf_robust.posterior import ParameterDraws
from bsf_robust.priors import CAGE_SD_NAME, CalibrationSettings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,150,200")
    parser.add_argument("--seed", type=int, default=5)
    args = parser.parse_args()
    paper = paper_parameters()
    sizes = [int(s) for s in args.sizes.split(",")]
    cal = Calibration(synthesize(default_designs()[:2], paper, seed=1), CalibrationSettings(),
                      paper)
    prior = cal.prior_draws(2 * max(sizes), seed=args.seed)
    names = cal.settings.parameter_names()
    draws = ParameterDraws(names, np.column_stack([prior[n] for n in names]),
                           "section 7 prior", prior[CAGE_SD_NAME]).new_cages(args.seed, 1)
    valid = np.flatnonzero(draws.valid(paper))
    print(f"{'S':>4} {'mode':>5} {'status':>28} {'iter':>5} {'s':>7} {'objective':>10} "
          f"{'Sum T':>7}")
    for size in sizes:
        theta = draws.theta(paper, index=valid[:size])
        for mode in ("mean", "cvar"):
            r = ScheduleOptimizer(OCPSettings(mode=mode), size).solve(theta)
            print(f"{size:>4} {mode:>5} {r.status:>28} {r.iterations:>5} {r.solve_seconds:>7.2f} "
                  f"{r.objective:>10.1f} {r.schedule.sum_temperature_cd:>7.1f}", flush=True)


if __name__ == "__main__":
    main()
