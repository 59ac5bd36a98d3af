"""Global sensitivity analysis with SALib (Sobol and Morris) on the batched simulator.

A :class:`FactorSpace` names the factors and their ranges as a SALib ``ProblemSpec``; factors
are model parameters (entries of theta), the constant climate (``temperature_c``, ``light_h``)
or the feed (categorical: a uniform factor on [0, 4) picks none/water/agar/milk). All samples
are simulated in one call of :class:`bsf_robust.model.simulate.BatchSimulator` (no Python loop).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from SALib import ProblemSpec

from ..core.errors import InputError
from ..core.io import read_toml
from ..model.equations import (
    DYNAMIC_PARAMETER_NAMES,
    LIGHT_BOUNDS_H,
    STATE_INDEX,
    TEMPERATURE_BOUNDS_C,
    THETA_INDEX,
)
from ..model.parameters import FEEDS, Cage, ParameterSet
from ..model.simulate import BatchSimulator, live_flies
from .posterior import ParameterDraws

CLIMATE_FACTORS = ("temperature_c", "light_h", "feed")
#: Half-width of the default parameter space, relative to each value (+-30 %).
PARAMETER_SPREAD = 0.3
SCALAR_OUTPUTS = ("egg_mass_mg_final", "day_egg_mass_90pct", "sum_temperature_cd",
                  "sum_light_h", "females_alive_final")


@dataclass(frozen=True)
class FactorSpace:
    """Factors with uniform ranges; anything not a factor stays at the base climate/set."""

    names: tuple[str, ...]
    bounds: tuple[tuple[float, float], ...]
    temperature_c: float = 25.0
    light_h: float = 16.0
    feed: str = "water"
    n_days: int = 14
    label: str = "custom"

    def __post_init__(self):
        for name, (lo, hi) in zip(self.names, self.bounds, strict=True):
            if name not in THETA_INDEX and name not in CLIMATE_FACTORS:
                raise InputError(f"unknown factor '{name}' (a parameter name, temperature_c, "
                                 "light_h or feed)")
            if not lo < hi:
                raise InputError(f"factor {name}: lower bound {lo} must be below upper {hi}")

    def problem(self) -> ProblemSpec:
        return ProblemSpec({"names": list(self.names), "bounds": [list(b) for b in self.bounds]})

    @classmethod
    def parameters(cls, base: ParameterSet, spread: float = PARAMETER_SPREAD) -> FactorSpace:
        """(a) default: the 12 dynamic parameters, uniform on +-spread of the paper value."""
        values = base.dynamic()
        return cls(DYNAMIC_PARAMETER_NAMES,
                   tuple((values[n] * (1 - spread), values[n] * (1 + spread))
                         for n in DYNAMIC_PARAMETER_NAMES), label=f"parameters +-{spread:.0%}")

    @classmethod
    def posterior(cls, draws: ParameterDraws, low: float = 0.05,
                  high: float = 0.95) -> FactorSpace:
        """(b) around the posterior: each parameter uniform between its quantiles in
        ``draws`` (give new-cage draws to include the cage-to-cage variation)."""
        q = np.quantile(draws.values, [low, high], axis=0)
        bounds = tuple((float(q[0, j]), float(q[1, j])) for j in range(len(draws.names)))
        return cls(draws.names, bounds, label=f"posterior {low:.0%}-{high:.0%} quantiles")

    @classmethod
    def climate(cls) -> FactorSpace:
        """(c) constant temperature, light and feed, parameters fixed."""
        return cls(CLIMATE_FACTORS, (TEMPERATURE_BOUNDS_C, LIGHT_BOUNDS_H, (0.0, len(FEEDS))),
                   label="climate")

    @classmethod
    def load(cls, path: str | Path) -> FactorSpace:
        """A user factor space: ``[factors.NAME] lower = .. upper = ..`` and optional
        ``[baseline] temperature_c, light_h, feed, days``."""
        path = Path(path)
        doc = read_toml(path)
        factors = doc.get("factors")
        if not isinstance(factors, dict) or not factors:
            raise InputError("needs a [factors.NAME] table with lower and upper", str(path))
        try:
            bounds = tuple((float(f["lower"]), float(f["upper"])) for f in factors.values())
        except (KeyError, TypeError, ValueError):
            raise InputError("every [factors.NAME] needs numeric lower and upper", str(path)) \
                from None
        base = doc.get("baseline", {})
        try:
            return cls(tuple(factors), bounds, float(base.get("temperature_c", 25.0)),
                       float(base.get("light_h", 16.0)), str(base.get("feed", "water")),
                       int(base.get("days", 14)), label=path.stem)
        except InputError as err:
            raise InputError(err.problem, str(path)) from None


@dataclass
class SensitivityResult:
    """Indices per output (SALib result dicts), the time-resolved egg mass indices and the
    convergence check (indices at N and 2N)."""

    method: str
    space: FactorSpace
    n: int
    indices: dict[str, dict[str, np.ndarray]]
    time_resolved: dict[str, np.ndarray]  # key -> (n_days, n_factors); days 1..n_days
    convergence: dict[str, float]
    n_simulations: int
    seconds: float
    constant_outputs: tuple[str, ...] = ()  # outputs the factors do not move at all

    def table(self) -> list[dict]:
        rows = []
        for output, res in self.indices.items():
            for j, name in enumerate(self.space.names):
                if self.method == "sobol":
                    rows.append({"output": output, "parameter": name,
                                 "S1": res["S1"][j], "S1_conf": res["S1_conf"][j],
                                 "ST": res["ST"][j], "ST_conf": res["ST_conf"][j]})
                else:
                    rows.append({"output": output, "parameter": name,
                                 "mu_star": res["mu_star"][j],
                                 "mu_star_conf": res["mu_star_conf"][j],
                                 "sigma": res["sigma"][j]})
        return rows

    def to_csv_text(self) -> str:
        rows = self.table()
        columns = list(rows[0])
        lines = [",".join(columns)]
        lines += [",".join(f"{r[c]:.6g}" if isinstance(r[c], float | np.floating) else str(r[c])
                           for c in columns) for r in rows]
        return "\n".join(lines) + "\n"


class ModelOutputs:
    """Evaluates the scalar outputs and daily egg mass for a matrix of factor samples."""

    def __init__(self, space: FactorSpace, base: ParameterSet):
        self.space = space
        self.base = base
        self.sim = BatchSimulator(space.n_days)

    def __call__(self, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(scalar outputs (B, 5) as SCALAR_OUTPUTS, egg mass (B, n_days + 1))."""
        space, b = self.space, samples.shape[0]
        col = {n: samples[:, j] for j, n in enumerate(space.names)}
        feed_index = (np.clip(np.floor(col["feed"]), 0, len(FEEDS) - 1).astype(int)
                      if "feed" in col else np.full(b, FEEDS.index(space.feed)))
        by_feed = np.stack([self.base.theta(Cage(feed=f)) for f in FEEDS])
        theta = by_feed[feed_index].copy()
        for name, values in col.items():
            if name in THETA_INDEX:
                theta[:, THETA_INDEX[name]] = values
        temp = col.get("temperature_c", np.full(b, space.temperature_c))
        light = col.get("light_h", np.full(b, space.light_h))
        controls = np.stack([np.repeat(temp[:, None], space.n_days, 1),
                             np.repeat(light[:, None], space.n_days, 1)], axis=1)
        states = self.sim.run(theta, controls)
        eggs = states[:, :, STATE_INDEX["egg_mass_mg"]]
        females = live_flies(states[:, -1])[0]
        scalars = np.column_stack([eggs[:, -1], _day_reaching(eggs, 0.9),
                                   temp * space.n_days, light * space.n_days, females])
        return scalars, eggs


def _day_reaching(eggs: np.ndarray, fraction: float) -> np.ndarray:
    """Fractional day (linear between daily values) egg mass first reaches fraction*final."""
    target = fraction * eggs[:, -1:]
    above = eggs >= target
    k = np.argmax(above, axis=1)  # first day at or above
    prev = np.maximum(k - 1, 0)
    rows = np.arange(eggs.shape[0])
    lo, hi = eggs[rows, prev], eggs[rows, k]
    frac = np.where(hi > lo, (target[:, 0] - lo) / np.where(hi > lo, hi - lo, 1.0), 0.0)
    return np.where(k > 0, prev + frac, 0.0)


def _bootstrap_seed(seed: int) -> int:
    """SALib's Sobol analysis seeds its bootstrap only ``if seed:``, so seed 0 would draw
    unseeded confidence intervals: derive a nonzero seed from the user's."""
    return int(np.random.SeedSequence([seed, 1]).generate_state(1)[0]) | 1


def _day_outputs(n_days: int) -> list[str]:
    return [f"egg_mass_mg_day_{day}" for day in range(1, n_days + 1)]


def _analyze(problem_factory, samples: np.ndarray, results: np.ndarray, outputs, method: str,
             seed: int) -> tuple[dict[str, dict[str, np.ndarray]], set[str]]:
    """Indices of every named output from one SALib ``ProblemSpec`` with ``outputs``.

    An exactly constant output has nothing to explain (its variance is 0 and SALib would
    divide by it): its indices are 0, and it is returned among the constant outputs.
    """
    keys = ("S1", "S1_conf", "ST", "ST_conf") if method == "sobol" else (
        "mu_star", "mu_star_conf", "sigma")
    scale = np.maximum(1.0, np.abs(results).max(axis=0))
    constant = {o for o, span, sc in zip(outputs, np.ptp(results, axis=0), scale, strict=True)
                if span <= 1e-12 * sc}
    varying = [j for j, o in enumerate(outputs) if o not in constant]
    d = samples.shape[1]
    indices = {o: {k: np.zeros(d) for k in keys} for o in constant}
    if varying:
        sp = problem_factory()
        sp["outputs"] = [outputs[j] for j in varying]
        sp.set_samples(samples)
        sp.set_results(results[:, varying] if len(varying) > 1 else results[:, varying[0]])
        if method == "sobol":
            sp.analyze_sobol(calc_second_order=False, conf_level=0.95,
                             seed=_bootstrap_seed(seed), print_to_console=False)
        else:
            sp.analyze_morris(num_levels=4, seed=seed, print_to_console=False,
                              conf_level=0.95)
        analysis = sp.analysis if len(varying) > 1 else {outputs[varying[0]]: sp.analysis}
        for output, res in analysis.items():
            indices[output] = {k: np.asarray(res[k], dtype=float) for k in keys}
    return {o: indices[o] for o in outputs}, constant


def _sample_and_analyze(problem_factory, evaluate, method: str, n: int, seed: int):
    sp = problem_factory()
    if method == "sobol":
        sp.sample_sobol(n, calc_second_order=False, seed=seed)
    else:
        sp.sample_morris(n, num_levels=4, seed=seed)
    scalars, eggs = evaluate(sp.samples)
    indices, constant = _analyze(problem_factory, sp.samples, scalars, SCALAR_OUTPUTS, method,
                                 seed)
    days = _day_outputs(eggs.shape[1] - 1)
    by_day, _ = _analyze(problem_factory, sp.samples, eggs[:, 1:], days, method, seed)
    keys = next(iter(by_day.values())).keys()
    time_resolved = {k: np.array([by_day[day][k] for day in days]) for k in keys}
    return indices, time_resolved, sp.samples.shape[0], constant


def run_sensitivity(space: FactorSpace, base: ParameterSet, method: str = "sobol",
                    n: int = 1024, seed: int = 0, check_convergence: bool = True,
                    problem_factory=None, evaluate=None) -> SensitivityResult:
    """Sobol (first/total order with 95 % CIs; N a power of 2) or Morris over ``space``.

    Outputs are the named outputs of one SALib ``ProblemSpec`` each: :data:`SCALAR_OUTPUTS`,
    and the egg mass of each day for the time-resolved indices. Same seed, same indices and
    confidence intervals.
    """
    import time

    if method not in ("sobol", "morris"):
        raise InputError(f"unknown method '{method}' (sobol, morris)")
    if method == "sobol" and (n < 2 or n & (n - 1)):
        raise InputError(f"--n must be a power of 2 for Sobol sampling, got {n}")
    problem_factory = problem_factory or space.problem
    evaluate = evaluate or ModelOutputs(space, base)
    clock = time.perf_counter()
    indices, time_resolved, count, constant = _sample_and_analyze(problem_factory, evaluate,
                                                                  method, n, seed)
    convergence = {}
    if method == "sobol" and check_convergence:
        doubled, _, count2, _ = _sample_and_analyze(problem_factory, evaluate, method, 2 * n,
                                                    seed)
        count += count2
        convergence = {o: float(np.max(np.abs(doubled[o]["ST"] - indices[o]["ST"])))
                       for o in indices if o not in constant}
    return SensitivityResult(method, space, n, indices, time_resolved, convergence, count,
                             time.perf_counter() - clock, tuple(sorted(constant)))
