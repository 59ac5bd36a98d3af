"""Batch simulation of 10,000 parameter sets for 14 days: CasADi map vs a solve_ivp loop.

Run: `.venv/bin/python benchmarks/batch_simulation.py [--sets 10000] [--ivp-sets 10000]`.
All variants run in this one process, one after the other, on the same parameter sets (the
machine is shared, so only ratios measured side by side mean much). The solve_ivp loop calls
the same CasADi model function for its right-hand side, so only the integration differs.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from scipy.integrate import solve_ivp

from bsf_robust.model.equations import DYNAMIC_PARAMETER_NAMES, build_rhs, initial_state
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import DEFAULT_INTEGRATOR, BatchSimulator


def parameter_sets(n: int, seed: int) -> np.ndarray:
    """Lognormal (sigma 0.3) perturbations of the 12 dynamic parameters around the paper."""
    rng = np.random.default_rng(seed)
    theta = np.tile(paper_parameters().theta(), (n, 1))
    theta[:, : len(DYNAMIC_PARAMETER_NAMES)] *= np.exp(0.3 * rng.standard_normal((n, 12)))
    return theta


def solve_ivp_loop(theta: np.ndarray, schedule: Schedule, rtol: float) -> np.ndarray:
    rhs = build_rhs()
    u = schedule.controls()[:, 0]  # constant climate: one solve over the whole horizon
    days = np.arange(schedule.n_days + 1.0)
    out = np.empty((theta.shape[0], days.size, 11))
    for b, th in enumerate(theta):
        x0 = np.array(initial_state(th), dtype=float).ravel()
        sol = solve_ivp(lambda _t, x, th=th: np.array(rhs(x, u, th)).ravel(), (0, days[-1]), x0,
                        method="RK45", t_eval=days, rtol=rtol, atol=rtol * 500)
        out[b] = sol.y.T
    return out


def timed(fn, *args):
    start = time.perf_counter()
    result = fn(*args)
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sets", type=int, default=10_000)
    parser.add_argument("--ivp-sets", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    schedule = Schedule.benchmark()
    theta = parameter_sets(args.sets, args.seed)

    jit, compile_s = timed(lambda: BatchSimulator(14, jit=True))
    vm = BatchSimulator(14, jit=False)
    # Cold: the first call in a process (thread pool, work memory); warm: best of 3 after it.
    x_jit, t_jit_cold = timed(jit.run, theta, schedule)
    x_vm, t_vm_cold = timed(vm.run, theta, schedule)
    t_jit = min(timed(jit.run, theta, schedule)[1] for _ in range(3))
    t_vm = min(timed(vm.run, theta, schedule)[1] for _ in range(3))
    n_ivp = min(args.ivp_sets, args.sets)
    x_ivp, t_ivp = timed(solve_ivp_loop, theta[:n_ivp], schedule, 1e-8)
    t_ivp_per_set = t_ivp / n_ivp

    span = np.ptp(x_ivp, axis=1, keepdims=True)
    span[span == 0] = 1.0
    err = np.max(np.abs(x_jit[:n_ivp] - x_ivp) / span)
    egg = x_jit[:, -1, -1]
    print(f"parameter sets: {args.sets}, days: 14, {DEFAULT_INTEGRATOR.method} "
          f"{DEFAULT_INTEGRATOR.steps_per_day} steps/day, 2 threads")
    print(f"JIT compile (once per process):     {compile_s:8.2f} s")
    print(f"CasADi map, JIT-compiled C:         {t_jit:8.3f} s warm, {t_jit_cold:.3f} s cold")
    print(f"CasADi map, virtual machine:        {t_vm:8.3f} s warm, {t_vm_cold:.3f} s cold")
    print(f"solve_ivp loop (RK45, rtol 1e-8):   {t_ivp:8.3f} s for {n_ivp} sets "
          f"({1e3 * t_ivp_per_set:.2f} ms/set -> {t_ivp_per_set * args.sets:.1f} s "
          f"for {args.sets})")
    print(f"ratio solve_ivp / JIT map:          {t_ivp_per_set * args.sets / t_jit:8.0f}x")
    print(f"ratio solve_ivp / JIT map, cold:    {t_ivp_per_set * args.sets / t_jit_cold:8.0f}x")
    print(f"ratio solve_ivp / VM map:           {t_ivp_per_set * args.sets / t_vm:8.0f}x")
    print(f"max range-relative difference map vs solve_ivp: {err:.1e}")
    print(f"JIT == VM: {np.allclose(x_jit, x_vm, rtol=1e-12, atol=1e-10)}; egg mass over sets: "
          f"p05 {np.percentile(egg, 5):.0f}, p50 {np.median(egg):.0f}, "
          f"p95 {np.percentile(egg, 95):.0f} mg")


if __name__ == "__main__":
    main()
