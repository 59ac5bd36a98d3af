"""Simulation of daily schedules: one parameter set, or thousands at once.

The integrator is an explicit Runge-Kutta method with a fixed number of steps per day
(default Dormand-Prince 5th order, 12 steps), built symbolically around the one model function
:func:`bsf_robust.model.equations.build_rhs`. Controls are constant within a day, so one day is one
CasADi function ``day_step(x, u, theta)``; a horizon is its ``mapaccum`` and a
batch of parameter sets is a threaded ``map`` of that.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np

from ..core.errors import InputError, NumericalError
from ..core.settings import Settings, option
from .compiled import compiled, compiler
from .equations import (
    N_STATES,
    N_THETA,
    STATE_INDEX,
    STATE_NAMES,
    ModelOptions,
    build_rhs,
    initial_state,
)
from .observation import live_flies
from .parameters import Cage, ParameterSet, paper_parameters
from .schedule import Schedule

#: Explicit Runge-Kutta tableaus (A, b) for the fixed-step day integrator.
TABLEAUS: dict[str, tuple[tuple[tuple[float, ...], ...], tuple[float, ...]]] = {
    "rk4": (((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1 / 6, 1 / 3, 1 / 3, 1 / 6)),
    # Dormand-Prince, 5th-order weights (used at a fixed step, no error control).
    "dp5": (((), (1 / 5,), (3 / 40, 9 / 40), (44 / 45, -56 / 15, 32 / 9),
             (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
             (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656)),
            (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84)),
}


@dataclass(frozen=True)
class Integrator(Settings):
    """Fixed-step explicit Runge-Kutta settings for one day of constant climate.

    Worst error relative to each state's range, over 14 days of 15/40 C and 2/24 h extremes
    with the 12 dynamic parameters at +-30 % (against CVODES at rtol 1e-12): RK4 at 20
    steps/day 8.7e-5 (SPEC section 2's 20 steps are not enough at the corners), RK4 at 40
    steps 5.9e-6; DP5 at 12 steps 5.2e-6 with 34 % fewer operations than RK4 at 40.
    """

    method: str = option("dp5", "fixed-step Runge-Kutta method (dp5: Dormand-Prince 5th "
                         "order)", choices=tuple(TABLEAUS))
    steps_per_day: int = option(12, "integrator steps per day (12 with dp5: error < 1e-5 of "
                                "each state's range)", minimum=1, metavar="M")


DEFAULT_INTEGRATOR = Integrator()

@lru_cache(maxsize=8)
def day_step(options: ModelOptions = ModelOptions(),
             integrator: Integrator = DEFAULT_INTEGRATOR) -> ca.Function:
    """One day of fixed-step Runge-Kutta, ``(x, u, theta) -> x(t + 1 d)``, as an SX function.

    Common subexpressions are merged so the climate factors, which only depend on (u, theta),
    are computed once per day rather than at every stage.
    """
    rhs = build_rhs(options)
    a, b = TABLEAUS[integrator.method]
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", 2)
    theta = ca.SX.sym("theta", N_THETA)
    h = 1.0 / integrator.steps_per_day
    xk = x
    for _ in range(integrator.steps_per_day):
        stages: list[ca.SX] = []
        for row in a:
            increment = sum((aij * kj for aij, kj in zip(row, stages, strict=True) if aij),
                            ca.SX.zeros(N_STATES))
            stages.append(rhs(xk + h * increment, u, theta))
        xk = xk + h * sum(bi * ki for bi, ki in zip(b, stages, strict=True) if bi)
    return ca.Function("day_step", [x, u, theta], [ca.cse(xk)], ["x", "u", "theta"], ["x_next"])


def horizon_function(step: ca.Function, n_days: int) -> ca.Function:
    """``(U (2 x n_days), theta) -> X (11 x n_days+1)`` starting from the initial state."""
    controls = ca.MX.sym("U", 2, n_days)
    theta = ca.MX.sym("theta", N_THETA)
    x0 = initial_state(theta)
    states = step.mapaccum("days", n_days)(x0, controls, ca.repmat(theta, 1, n_days))
    return ca.Function("horizon", [controls, theta], [ca.horzcat(x0, states)], ["U", "theta"],
                       ["X"])


@dataclass(frozen=True, eq=False)
class Trajectory:
    """States at day 0..n_days under one schedule, with the figures the paper reports."""

    schedule: Schedule = field(repr=False)
    states: np.ndarray = field(repr=False)  # (n_days + 1, 11), columns as STATE_NAMES

    @property
    def days(self) -> np.ndarray:
        return np.arange(self.schedule.n_days + 1)

    def state(self, name: str) -> np.ndarray:
        return self.states[:, STATE_INDEX[name]]

    @property
    def egg_mass_mg(self) -> np.ndarray:
        return self.state("egg_mass_mg")

    @property
    def egg_mass_mg_final(self) -> float:
        return float(self.egg_mass_mg[-1])

    @property
    def females_alive(self) -> np.ndarray:
        return live_flies(self.states)[0]

    @property
    def males_alive(self) -> np.ndarray:
        return live_flies(self.states)[1]

    def day_egg_mass_reaches(self, egg_mass_mg: float) -> int | None:
        """First day whose cumulative egg mass is at least ``egg_mass_mg`` (None if never)."""
        hit = np.flatnonzero(self.egg_mass_mg >= egg_mass_mg)
        return int(hit[0]) if hit.size else None

    def day_female_young_below(self, fraction: float = 0.2) -> int | None:
        """N_fy,20% of Table III: first day with young females below ``fraction`` of N_f0."""
        young = self.state("N_f_young")
        hit = np.flatnonzero(young < fraction * young[0])
        return int(hit[0]) if hit.size else None

    def summary(self, egg_target_mg: float = 400.0) -> dict[str, float | int | None]:
        """The Table III figures for this trajectory."""
        return {
            "sum_temperature_cd": self.schedule.sum_temperature_cd,
            "sum_light_h": self.schedule.sum_light_h,
            "egg_mass_mg": self.egg_mass_mg_final,
            f"day_egg_mass_{egg_target_mg:g}_mg": self.day_egg_mass_reaches(egg_target_mg),
            "day_female_young_below_20pct": self.day_female_young_below(0.2),
        }

    def table(self) -> tuple[list[str], list[list[float | str]]]:
        """Header and rows of the simulate CSV (SPEC section 5); the last day has no climate."""
        header = ["day", "temperature_c", "light_h", *STATE_NAMES, "females_alive",
                  "males_alive"]
        females, males = self.females_alive, self.males_alive
        rows = []
        for day in self.days:
            climate = ([self.schedule.temperature_c[day], self.schedule.light_h[day]]
                       if day < self.schedule.n_days else ["", ""])
            rows.append([int(day), *climate, *self.states[day], females[day], males[day]])
        return header, rows


class Simulator:
    """Simulates one parameter set under a schedule with the fixed-step integrator."""

    def __init__(self, options: ModelOptions = ModelOptions(),
                 integrator: Integrator = DEFAULT_INTEGRATOR):
        self.options = options
        self.integrator = integrator
        self.step = day_step(options, integrator)

    def run(self, schedule: Schedule, theta: np.ndarray) -> Trajectory:
        """Simulate parameter vector ``theta`` (ordered as THETA_NAMES)."""
        theta = np.asarray(theta, dtype=float)
        x = np.array(initial_state(theta), dtype=float).ravel()
        states = [x]
        for u in schedule.controls().T:
            x = np.array(self.step(x, u, theta), dtype=float).ravel()
            states.append(x)
        states = np.array(states)
        if not np.all(np.isfinite(states)):
            raise NumericalError("simulation produced non-finite states (check the parameters)")
        return Trajectory(schedule, states)

    def simulate(self, schedule: Schedule, params: ParameterSet | None = None,
                 cage: Cage = Cage()) -> Trajectory:
        """Simulate a parameter set (default: the paper's) for one cage."""
        return self.run(schedule, (params or paper_parameters()).theta(cage))


def simulate(schedule: Schedule | None = None, params: ParameterSet | None = None,
             cage: Cage = Cage()) -> Trajectory:
    """Convenience: simulate a schedule (default: the benchmark) with the default integrator."""
    return Simulator().simulate(schedule or Schedule.benchmark(), params, cage)


def reference_trajectory(schedule: Schedule, theta: np.ndarray,
                         options: ModelOptions = ModelOptions(), rtol: float = 1e-12,
                         atol: float = 1e-10) -> Trajectory:
    """Tight adaptive reference (CVODES, BDF) of the same model, restarted at each day."""
    rhs = build_rhs(options)
    x = ca.MX.sym("x", N_STATES)
    u = ca.MX.sym("u", 2)
    theta_sym = ca.MX.sym("theta", N_THETA)
    dae = {"x": x, "p": ca.vertcat(u, theta_sym), "ode": rhs(x, u, theta_sym)}
    solver = ca.integrator("reference", "cvodes", dae, 0.0, 1.0,
                           {"reltol": rtol, "abstol": atol, "max_num_steps": 100000})
    theta = np.asarray(theta, dtype=float)
    xk = np.array(initial_state(theta), dtype=float).ravel()
    states = [xk]
    for uk in schedule.controls().T:
        xk = np.array(solver(x0=xk, p=np.concatenate([uk, theta]))["xf"], dtype=float).ravel()
        states.append(xk)
    return Trajectory(schedule, np.array(states))


#: Threads compiled maps run over unless told otherwise (this machine's 2 cores; units on
#: several workers get fewer: :meth:`bsf_robust.core.parallel.Execution.unit_threads`).
DEFAULT_THREADS = 2


class BatchSimulator:
    """Simulates many parameter sets (and, optionally, schedules) at once.

    The horizon function is mapped over chunks of columns with CasADi threads (a map's set-up
    time grows with its width, so one chunk-wide map is reused), and by default its day step
    runs as compiled C when a compiler is present (several times faster than CasADi's virtual
    machine; compiled once per machine, see :mod:`bsf_robust.model.compiled`).
    """

    chunk_size = 1024

    def __init__(self, n_days: int, options: ModelOptions = ModelOptions(),
                 integrator: Integrator = DEFAULT_INTEGRATOR, threads: int = DEFAULT_THREADS,
                 jit: bool | None = None):
        self.n_days = n_days
        self.threads = threads
        self.jit = compiler() is not None if jit is None else jit
        step = _compiled_step(options, integrator) if self.jit else day_step(options, integrator)
        self.horizon = horizon_function(step, n_days)
        self._maps: dict[int, ca.Function] = {}

    def run(self, theta: np.ndarray, controls: np.ndarray | Schedule) -> np.ndarray:
        """States for each parameter set: (B, n_days + 1, 11).

        theta: (B, N_THETA). controls: a Schedule shared by all sets, or (B, 2, n_days).
        """
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        batch = theta.shape[0]
        if theta.shape[1] != N_THETA:
            raise InputError(f"theta needs {N_THETA} columns, got {theta.shape[1]}")
        if isinstance(controls, Schedule):
            if controls.n_days != self.n_days:
                raise InputError(f"schedule has {controls.n_days} days, simulator {self.n_days}")
            u = np.tile(controls.controls(), (1, batch))
        else:
            controls = np.asarray(controls, dtype=float)
            if controls.shape != (batch, 2, self.n_days):
                raise InputError(f"controls need shape {(batch, 2, self.n_days)}, "
                                 f"got {controls.shape}")
            u = controls.transpose(1, 0, 2).reshape(2, batch * self.n_days)
        chunk = min(batch, self.chunk_size)
        if chunk not in self._maps:
            self._maps[chunk] = self.horizon.map(chunk, "thread", self.threads)
        mapped = self._maps[chunk]
        out = np.empty((N_STATES, batch, self.n_days + 1))
        for start in range(0, batch, chunk):
            stop = min(start + chunk, batch)
            # Pad the last chunk by repeating its final set; the padding is discarded.
            cols = np.r_[start:stop, np.full(chunk - (stop - start), stop - 1)]
            u_chunk = u.reshape(2, batch, self.n_days)[:, cols].reshape(2, -1)
            x = np.array(mapped(u_chunk, theta[cols].T), dtype=float)
            out[:, start:stop] = x.reshape(N_STATES, chunk, self.n_days + 1)[:, : stop - start]
        return out.transpose(1, 2, 0)


@lru_cache(maxsize=4)
def _compiled_step(options: ModelOptions, integrator: Integrator) -> ca.Function:
    return compiled(day_step(options, integrator))
