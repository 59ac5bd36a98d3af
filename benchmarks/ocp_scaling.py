"""Scenario OCP scaling: solve time and iterations vs number of scenarios, per mode, solver
variant and transcription, and against a naive scipy baseline at equal S.

Run: `.venv/bin/python benchmarks/ocp_scaling.py [--posterior runs/posterior.nc]`.
Scenarios are new cages of a posterior (or, without one, prior draws, sigma_log 0.3). For each
S in 10, 50, 100, 200, 1000 the single-shooting OCP is solved once from the benchmark warm
start, variants side by side on the same scenarios: mean (the tool's quasi-Newton memory of
60 pairs, and IPOPT's default 6 up to S = 200), CVaR at alpha 0.1 in the smooth form (the
default) and the exact epigraph form (the previous default), and the worst case. Then the
full ``control.optimize`` of the CVaR plan (every warm start, continued from the mean
solution), as ``optimize`` runs it. Multiple shooting is timed at the small sizes only (its
time grows much faster). The baseline is scipy's L-BFGS-B over the 28 controls with a
solve_ivp Monte Carlo objective (finite-difference gradient), at S = 10 with a time budget
(`--baseline-budget 0` skips it).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import minimize

from bsf_robust.decisions.control import OCPSettings, ScheduleOptimizer, optimize, paper_objective
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.model.equations import build_rhs, initial_state
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.model.schedule import Schedule


def scipy_baseline(theta: np.ndarray, budget_s: float) -> tuple[float, float, int]:
    """(mean paper objective reached, seconds, objective evaluations)."""
    rhs = build_rhs()
    count = [0]
    start = time.perf_counter()

    def mean_objective(z):
        count[0] += 1
        schedule = Schedule(15 + 25 * z[:14], 2 + 22 * z[14:])
        values = []
        for th in theta:
            x = np.array(initial_state(th), dtype=float).ravel()
            eggs = [0.0]
            for u in schedule.controls().T:
                sol = solve_ivp(lambda _t, y, u=u, th=th: np.array(rhs(y, u, th)).ravel(),
                                (0, 1), x, rtol=1e-8, atol=1e-6)
                x = sol.y[:, -1]
                eggs.append(x[-1])
            values.append(paper_objective(np.array(eggs), schedule))
        if time.perf_counter() - start > budget_s:
            raise TimeoutError
        return float(np.mean(values))

    z0 = np.r_[np.full(14, 10 / 25), np.full(14, 14 / 22)]
    best = [mean_objective(z0)]

    def tracked(z):
        value = mean_objective(z)
        best[0] = min(best[0], value)
        return value

    try:
        minimize(tracked, z0, method="L-BFGS-B", bounds=[(0, 1)] * 28,
                 options={"maxiter": 200})
    except TimeoutError:
        pass
    return best[0], time.perf_counter() - start, count[0]


VARIANTS = (("mean", {}), ("mean", {"hessian_memory": 6}), ("cvar", {}),
            ("cvar", {"cvar_form": "epigraph"}), ("worst", {}))


def label(mode: str, options: dict) -> str:
    return "/".join([mode, *(f"{v}" if k == "cvar_form" else f"memory {v}"
                             for k, v in options.items())])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--posterior")
    parser.add_argument("--sizes", default="10,50,100,200,1000")
    parser.add_argument("--multiple-sizes", default="10,50")
    parser.add_argument("--baseline-budget", type=float, default=600.0)
    args = parser.parse_args()
    base = paper_parameters()
    draws = (ParameterDraws.load(args.posterior).new_cages(0, stream=1) if args.posterior
             else ParameterDraws.from_prior(base, 1000, seed=1))
    rng = np.random.default_rng(0)
    print(f"scenarios from {draws.source}")
    print(f"{'S':>4} {'variant':>16} {'transcription':>13} {'status':>28} {'iter':>5} "
          f"{'build s':>8} {'solve s':>8} {'objective':>12}")
    for transcription, sizes in (("single", args.sizes), ("multiple", args.multiple_sizes)):
        for size in (int(s) for s in sizes.split(",") if s):
            theta = draws.theta(base, index=rng.choice(len(draws), size, replace=False))
            for mode, options in VARIANTS:
                if options.get("hessian_memory") == 6 and (size > 200 or
                                                           transcription == "multiple"):
                    continue  # hundreds of iterations: minutes at S = 1000
                clock = time.perf_counter()
                opt = ScheduleOptimizer(OCPSettings(mode=mode, transcription=transcription,
                                                    **options), size)
                build = time.perf_counter() - clock
                r = opt.solve(theta)
                print(f"{size:>4} {label(mode, options):>16} {transcription:>13} "
                      f"{r.status:>28} {r.iterations:>5} {build:>8.2f} "
                      f"{r.solve_seconds:>8.2f} {r.objective:>12.1f}", flush=True)
            if transcription == "single" and size >= 100:
                clock = time.perf_counter()
                r = optimize(theta, OCPSettings(mode="cvar"))
                print(f"{size:>4} {'cvar optimize()':>16} {transcription:>13} "
                      f"{r.status:>28} {'':>5} {'':>8} {time.perf_counter() - clock:>8.2f} "
                      f"{r.objective:>12.1f}", flush=True)
    if args.baseline_budget <= 0:
        return
    theta10 = draws.theta(base, index=rng.choice(len(draws), 10, replace=False))
    ours = ScheduleOptimizer(OCPSettings(mode="mean"), 10).solve(theta10)
    value, seconds, evaluations = scipy_baseline(theta10, args.baseline_budget)
    print(f"\nS = 10, mean mode: bsf-robust {ours.solve_seconds:.2f} s, objective "
          f"{ours.objective:.1f}; scipy L-BFGS-B + solve_ivp {seconds:.0f} s "
          f"({evaluations} objective evaluations, budget {args.baseline_budget:.0f} s), best "
          f"objective {value:.1f}; time ratio {seconds / ours.solve_seconds:.0f}x")


if __name__ == "__main__":
    main()
