"""Scenario OCP on heavy-tailed scenario sets: why the mean mode stalled, and what breaks it.

Run: `.venv/bin/python benchmarks/ocp_heavy_tails.py [--sizes 100,150,200] [--prior]`.

Part 1, the issue's failing case: new cages whose egg curve falls off anywhere from about
36 C (``T_let_egg ~ N(40, 1.75)``, ``dT_egg`` lognormal around 2 C, rate constants lognormal
0.25, cage effects sd 0.25): the losses of one schedule spread over a factor of 5. Mean and
CVaR (alpha 0.1) are solved from both default warm starts with IPOPT's default quasi-Newton
memory (6 pairs) and with the tool's (60, more than the 28 controls). Measured 2026-12-13 at
S = 150: memory 6 ends at the iteration limit (500 iterations, 23 s) from both starts; memory
60 converges in 108 / 86 iterations (4.0 / 3.6 s), CVaR in 61 / 50. With 6 pairs the
Hessian model forgets the directions in which the tail scenarios curve the objective, and the
steps zig-zag along the flat late-day temperatures.

Part 2 (``--prior``): new cages from the section 7 PRIOR. 2-8 % of them have an energy curve
that falls off at 20-29 C (``T_let_energy``) with ``dT_energy`` about 4 C; above 30-33 C
their reserves collapse, the ageing rate ``1 - E_f / E_f0`` of Eq. (6) feeds back through the
reserve drain of Eq. (9) and grows at tens to thousands per day, faster than 12 explicit steps
a day can follow, and the states overflow to NaN within a day. The exact solution is finite
(a stiff solver, scipy's Radau, has all flies dead within the day and the eggs below 0.02 mg;
the benchmark prints it). IPOPT rejects every step into that region, so a plan whose optimum
lies at its edge (CVaR, whose tail is those cages) can end at the iteration limit; a warm
start inside it is reported as ``Non_Finite_States_At_Warm_Start``. Measured 2026-12-13
(seed 5): at 35 C 13 of 400 cages overflow; mean converges at S = 100 / 200 (71 / 66
iterations), CVaR ends at the iteration limit at both. With seed 1 (17 of 400 at 35 C) both
modes converge at S = 150. Bounding the integrator's stages (counts >= 0, reserves above a
cap) removes the NaN and matches Radau, but costs 50 % more time in every simulation and
gradient; bounding once per step is cheap but gives wrong eggs (59 mg where Radau has 0).
A calibrated posterior excludes such cages (the energy limb is identified near 38 C); the
trust region (``--max-extrapolation``) keeps a plan out of that region; a narrower energy-limb
prior (adults are kept and mate at 27-30 C) would remove them from the prior.
"""

from __future__ import annotations

import argparse
import warnings

import numpy as np
from scipy.integrate import solve_ivp

from bsf_robust.decisions.control import EGG, OCPSettings, ScheduleOptimizer, default_starts
from bsf_robust.inference.calibrate import Calibration
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.inference.priors import CAGE_SD_NAME, CalibrationSettings
from bsf_robust.model.census import default_designs, synthesize
from bsf_robust.model.equations import STATE_INDEX, THETA_INDEX, build_rhs, initial_state
from bsf_robust.model.parameters import ParameterSet, paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.workflow.worlds import egg_tail_scenarios


def prior_scenarios(paper: ParameterSet, n: int, seed: int) -> np.ndarray:
    """Theta of new cages drawn from the section 7 prior (the valid ones)."""
    cal = Calibration(synthesize(default_designs()[:2], paper, seed=1), CalibrationSettings(),
                      paper)
    prior = cal.prior_draws(n, seed=seed)
    names = cal.settings.parameter_names()
    draws = ParameterDraws(names, np.column_stack([prior[k] for k in names]),
                           "section 7 prior", prior[CAGE_SD_NAME]).new_cages(seed, 1)
    return draws.theta(paper, index=np.flatnonzero(draws.valid(paper)))


def stiff_solution(theta: np.ndarray, temperature_c: float, light_h: float) -> np.ndarray:
    """States at days 0..14 under a constant climate by scipy's implicit Radau method."""
    rhs = build_rhs()
    x0 = np.array(initial_state(theta), dtype=float).ravel()
    sol = solve_ivp(lambda _t, x: np.array(rhs(x, [temperature_c, light_h], theta)).ravel(),
                    (0.0, 14.0), x0, method="Radau", rtol=1e-8, atol=1e-8,
                    t_eval=np.arange(15.0))
    return sol.y.T


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,150,200")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--prior", action="store_true", help="also part 2 (prior cages)")
    args = parser.parse_args()
    warnings.filterwarnings("ignore")
    paper = paper_parameters()
    print("Part 1: egg-tail scenarios; IPOPT quasi-Newton memory 6 (IPOPT's default) vs 60")
    print(f"{'S':>4} {'mode':>5} {'memory':>6} {'start':>5} {'status':>28} {'iter':>5} "
          f"{'s':>7} {'objective':>10}")
    for size in (int(s) for s in args.sizes.split(",")):
        theta = egg_tail_scenarios(paper, size, args.seed)
        for mode in ("mean", "cvar"):
            for memory in (6, 60):
                optimizer = ScheduleOptimizer(OCPSettings(mode=mode, hessian_memory=memory),
                                              len(theta))
                for k, start in enumerate(default_starts(14)):
                    r = optimizer.solve(theta, start)
                    print(f"{len(theta):>4} {mode:>5} {memory:>6} {k + 1:>5} {r.status:>28} "
                          f"{r.iterations:>5} {r.solve_seconds:>7.2f} {r.objective:>10.1f}",
                          flush=True)
    if not args.prior:
        return
    theta = prior_scenarios(paper, 400, args.seed)
    horizon = ScheduleOptimizer(OCPSettings(), 1)
    print(f"\nPart 2: {len(theta)} new cages from the section 7 prior, constant climate, 8 h")
    for temperature_c in (30.0, 33.0, 35.0, 37.0, 40.0):
        states = horizon._simulate(theta, Schedule.constant(temperature_c, 8.0, 14))
        broken = ~np.isfinite(states).all(axis=(1, 2))
        reserve = states[:, :, STATE_INDEX["E_f"]].min(axis=1) / theta[:, THETA_INDEX[
            "n_female_0"]]
        print(f"{temperature_c:.0f} C: NaN states in {broken.sum()} cages (T_let_energy "
              f"{np.round(theta[broken, THETA_INDEX['T_let_energy']], 1).tolist()[:6]} ...); "
              f"median lowest E_f / E_f0 {np.nanmedian(reserve):.2f}")
        for i in np.flatnonzero(broken)[:2]:
            exact = stiff_solution(theta[i], temperature_c, 8.0)
            print(f"    cage {i}, Radau: eggs {exact[-1, EGG]:.4f} mg, live flies "
                  f"{exact[-1, :STATE_INDEX['E_f']].sum():.2g} at day 14")
    for size in (int(s) for s in args.sizes.split(",")):
        for mode in ("mean", "cvar"):
            r = ScheduleOptimizer(OCPSettings(mode=mode), size).solve(theta[:size])
            print(f"S = {size} {mode}: {r.status}, {r.iterations} iterations, "
                  f"{r.solve_seconds:.1f} s")


if __name__ == "__main__":
    main()
