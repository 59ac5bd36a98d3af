"""Optimal control: the paper's nominal OCP and a scenario OCP over parameter draws.

ONE daily schedule (temperature T_k, light tau_k, piecewise constant) is optimised with
CasADi + IPOPT. The nominal problem has one parameter set; the scenario problem has S, each with
its own dynamics (the same horizon function, mapped over scenarios), and one of three risk
measures of the egg-related loss: expected value (``mean``), CVaR at level alpha
(``cvar``, Rockafellar-Uryasev) or worst case (``worst``, epigraph form).

Objective (paper section III, SPEC section 2), egg mass in grams:
``J = -S m_e(t_f) + sum_k [-Q m_e(t_k) + R11 (T_k - T_amb)^2 + R22 tau_k^2]``,
or, with ``objective="profit"``, minus the profit of :class:`Economics`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import casadi as ca
import numpy as np

from .errors import InputError, NumericalError
from .model import LIGHT_BOUNDS_H, N_THETA, STATE_INDEX, TEMPERATURE_BOUNDS_C
from .schedule import Schedule
from .simulate import DEFAULT_INTEGRATOR, Integrator, day_step, horizon_function

MODES: tuple[str, ...] = ("nominal", "mean", "cvar", "worst")
EGG = STATE_INDEX["egg_mass_mg"]


@dataclass(frozen=True)
class ObjectiveWeights:
    """Weights of the paper's objective (section III); egg mass enters in grams."""

    Q: float = 1e4  # running egg mass, per g and day
    S: float = 1e5  # final egg mass, per g
    R11: float = 1.0  # temperature effort, per (C)^2 and day
    R22: float = 1.0  # light effort, per h^2 and day
    T_amb: float = 20.0  # ambient temperature: holding it costs nothing


@dataclass(frozen=True)
class Economics:
    """Energy and value of one cage (documented defaults; set your own).

    Heating power ``ua_w_per_k * (T - T_amb)`` above ambient, cooling the same divided by
    ``cop_cooling`` below it, for 24 h a day; lighting ``light_w`` for tau hours a day.
    """

    ua_w_per_k: float = 1.5  # thermal conductance of an insulated 1 m^3 cage
    cop_cooling: float = 3.0  # coefficient of performance of the cooler
    light_w: float = 40.0  # LED panel over the cage
    price_eur_per_kwh: float = 0.30
    egg_value_eur_per_g: float = 2.0  # assumption: ~40,000 eggs per gram
    T_amb: float = 20.0

    def heating_kwh(self, temperature_c):
        delta = np.asarray(temperature_c, dtype=float) - self.T_amb
        power = np.where(delta > 0, delta, -delta / self.cop_cooling) * self.ua_w_per_k
        return power * 24 / 1000

    def lighting_kwh(self, light_h):
        return self.light_w * np.asarray(light_h, dtype=float) / 1000

    def report(self, schedule: Schedule, egg_mass_mg: float) -> dict[str, float]:
        heat = float(self.heating_kwh(schedule.temperature_c).sum())
        light = float(self.lighting_kwh(schedule.light_h).sum())
        cost = (heat + light) * self.price_eur_per_kwh
        value = egg_mass_mg / 1000 * self.egg_value_eur_per_g
        return {"heating_cooling_kwh": heat, "lighting_kwh": light, "energy_cost_eur": cost,
                "egg_value_eur": value, "profit_eur": value - cost}

    def _symbolic_cost_eur(self, temperature_c, light_h):
        delta = temperature_c - self.T_amb
        # Smooth |.|-like split so IPOPT sees a differentiable cost.
        heat = ca.sqrt(delta ** 2 + 1e-4)
        power = self.ua_w_per_k * (heat * (1 + 1 / self.cop_cooling) / 2
                                   + delta * (1 - 1 / self.cop_cooling) / 2)
        kwh = ca.sum1(power) * 24 / 1000 + ca.sum1(self.light_w * light_h) / 1000
        return kwh * self.price_eur_per_kwh


@dataclass(frozen=True)
class OCPSettings:
    """Problem and solver settings."""

    n_days: int = 14
    mode: str = "nominal"
    alpha: float = 0.1  # CVaR tail fraction (alpha = 1 is the mean)
    objective: str = "paper"  # or "profit"
    weights: ObjectiveWeights = field(default_factory=ObjectiveWeights)
    economics: Economics = field(default_factory=Economics)
    integrator: Integrator = DEFAULT_INTEGRATOR
    transcription: str = "single"  # single shooting, or "multiple" shooting
    tol: float = 1e-8
    max_iter: int = 500
    threads: int = 2

    def __post_init__(self):
        if self.mode not in MODES:
            raise InputError(f"unknown mode '{self.mode}' ({', '.join(MODES)})")
        if self.objective not in ("paper", "profit"):
            raise InputError(f"unknown objective '{self.objective}' (paper, profit)")
        if not 0 < self.alpha <= 1:
            raise InputError(f"alpha must be in (0, 1], got {self.alpha}")
        if self.transcription not in ("single", "multiple"):
            raise InputError(f"unknown transcription '{self.transcription}'")
        if self.n_days < 1:
            raise InputError(f"days must be >= 1, got {self.n_days}")


@dataclass(frozen=True)
class OCPResult:
    """The optimal schedule with its solver record."""

    schedule: Schedule
    settings: OCPSettings
    status: str
    success: bool
    objective: float
    iterations: int
    solve_seconds: float
    egg_mass_mg: np.ndarray  # final egg mass per scenario under the schedule
    scenario_objectives: np.ndarray  # the paper/profit objective per scenario
    kkt: dict[str, float]

    def summary(self, scenarios_used: list[int] | None = None, source: str = "") -> dict:
        """``summary.json`` of SPEC section 4."""
        return {
            "mode": self.settings.mode,
            "objective_kind": self.settings.objective,
            "alpha": self.settings.alpha if self.settings.mode == "cvar" else None,
            "solver_status": self.status,
            "success": self.success,
            "objective": self.objective,
            "iterations": self.iterations,
            "sum_temperature_cd": self.schedule.sum_temperature_cd,
            "sum_light_h": self.schedule.sum_light_h,
            "egg_mass_mg": float(np.mean(self.egg_mass_mg)),
            "egg_mass_mg_per_scenario": self.egg_mass_mg.tolist(),
            "n_scenarios": int(self.egg_mass_mg.size),
            "scenarios_used": scenarios_used,
            "scenario_source": source,
            "solve_seconds": self.solve_seconds,
            "kkt": self.kkt,
            "weights": asdict(self.settings.weights),
            "economics": asdict(self.settings.economics),
            "transcription": self.settings.transcription,
        }


class ScheduleOptimizer:
    """Builds and solves the OCP for a set of scenarios (parameter vectors theta).

    The NLP is built once per (settings, number of scenarios); scenario parameters are NLP
    parameters, so new draws re-use the same solver.
    """

    def __init__(self, settings: OCPSettings = OCPSettings(), n_scenarios: int = 1):
        self.settings = settings
        self.n_scenarios = n_scenarios
        self._build()

    # Scaled controls in [0, 1]: T = T_lo + 25 v, tau = tau_lo + 22 w.
    def _unscale(self, v):
        (t_lo, t_hi), (l_lo, l_hi) = TEMPERATURE_BOUNDS_C, LIGHT_BOUNDS_H
        return t_lo + (t_hi - t_lo) * v[0, :], l_lo + (l_hi - l_lo) * v[1, :]

    def _build(self) -> None:
        s, n, m = self.settings, self.settings.n_days, self.n_scenarios
        step = day_step(integrator=s.integrator)
        horizon = horizon_function(step, n)
        v = ca.MX.sym("v", 2, n)
        theta = ca.MX.sym("theta", N_THETA, m)
        temperature_c, light_h = self._unscale(v)
        controls = ca.vertcat(temperature_c, light_h)
        g_parts, lbg, ubg = [], [], []
        extra = []  # further decision variables: (symbol, lower, upper, start)
        if s.transcription == "single":
            mapped = horizon.map(m, "thread", s.threads) if m > 1 else horizon
            states = mapped(ca.repmat(controls, 1, m), theta)  # 11 x m(n+1)
            eggs = ca.reshape(states[EGG, :], n + 1, m)  # (n+1) x m
        else:
            # Multiple shooting: every scenario's states at each day are variables.
            x = ca.MX.sym("x", 11 * n, m)
            extra.append((ca.vec(x), 0.0, np.inf, None))
            stepper = step.map(m * n, "thread", s.threads)
            from .model import initial_state

            x0 = ca.horzcat(*[initial_state(theta[:, j]) for j in range(m)])
            starts = ca.horzcat(*[ca.horzcat(x0[:, j], ca.reshape(x[:11 * (n - 1), j], 11,
                                                                   n - 1)) for j in range(m)])
            nxt = stepper(starts, ca.repmat(controls, 1, m), ca.repelem(theta, 1, n))
            ends = ca.horzcat(*[ca.reshape(x[:, j], 11, n) for j in range(m)])
            scale = ca.repmat(ca.repelem(theta[N_THETA - 2, :], 1, n), 11, 1)
            g_parts.append(ca.vec((nxt - ends) / scale))
            lbg.append(np.zeros(11 * n * m))
            ubg.append(np.zeros(11 * n * m))
            egg_end = ca.reshape(x[EGG::11, :], n, m)
            eggs = ca.vertcat(ca.DM.zeros(1, m), egg_end)
        egg_g = eggs / 1000.0
        w = s.weights
        if s.objective == "paper":
            loss = -w.S * egg_g[n, :] - w.Q * ca.sum1(egg_g[1:, :])  # 1 x m
            effort = ca.sum2(w.R11 * (temperature_c - w.T_amb) ** 2 + w.R22 * light_h ** 2)
        else:
            econ = s.economics
            loss = -econ.egg_value_eur_per_g * egg_g[n, :]
            effort = econ._symbolic_cost_eur(temperature_c.T, light_h.T)
        if s.mode in ("nominal", "mean"):
            risk = ca.sum2(loss) / m
        elif s.mode == "cvar":
            eta = ca.MX.sym("eta")
            z = ca.MX.sym("z", 1, m)
            extra += [(eta, -np.inf, np.inf, None), (z.T, 0.0, np.inf, None)]
            risk = eta + ca.sum2(z) / (s.alpha * m)
            g_parts.append((z - (loss - eta)).T)  # z_s >= L_s - eta
            lbg.append(np.zeros(m))
            ubg.append(np.full(m, np.inf))
        else:
            t = ca.MX.sym("t")
            extra.append((t, -np.inf, np.inf, None))
            risk = t
            g_parts.append((t - loss).T)  # t >= L_s
            lbg.append(np.zeros(m))
            ubg.append(np.full(m, np.inf))
        objective = risk + effort
        variables = ca.vertcat(ca.vec(v), *[e[0] for e in extra])
        nlp = {"x": variables, "p": ca.vec(theta), "f": objective,
               "g": ca.vertcat(*g_parts) if g_parts else ca.MX(0, 1)}
        options = {"ipopt.tol": s.tol, "ipopt.max_iter": s.max_iter, "ipopt.print_level": 0,
                   "print_time": False, "ipopt.hessian_approximation": "limited-memory",
                   "ipopt.acceptable_tol": 1e-6}
        self.solver = ca.nlpsol("ocp", "ipopt", nlp, options)
        self._lbg = np.concatenate(lbg) if lbg else np.zeros(0)
        self._ubg = np.concatenate(ubg) if ubg else np.zeros(0)
        self._n_v = 2 * n
        self._extra = [(int(e[0].numel()), e[1], e[2]) for e in extra]
        self._loss_fn = ca.Function("loss", [ca.vec(v), ca.vec(theta)] + (
            [ca.vec(x)] if s.transcription == "multiple" else []), [loss, effort, eggs[n, :]])
        self._horizon = horizon

    def solve(self, theta: np.ndarray, start: Schedule | None = None) -> OCPResult:
        """Optimise one schedule for the scenarios ``theta`` (m x N_THETA)."""
        s, n, m = self.settings, self.settings.n_days, self.n_scenarios
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        if theta.shape != (m, N_THETA):
            raise InputError(f"expected {m} scenarios of {N_THETA} parameters, got {theta.shape}")
        start = start or Schedule.benchmark(n)
        if start.n_days != n:
            raise InputError(f"warm start has {start.n_days} days, the problem {n}")
        (t_lo, t_hi), (l_lo, l_hi) = TEMPERATURE_BOUNDS_C, LIGHT_BOUNDS_H
        v0 = np.vstack([(start.temperature_c - t_lo) / (t_hi - t_lo),
                        (start.light_h - l_lo) / (l_hi - l_lo)])
        x0 = [v0.ravel(order="F")]
        lbx, ubx = [np.zeros(self._n_v)], [np.ones(self._n_v)]
        x_states = None
        if s.transcription == "multiple":
            states = self._simulate(v0, theta)  # m x (n+1) x 11
            x_states = states[:, 1:, :].reshape(m, -1).T  # (11 n) x m, day-major
            x0.append(x_states.ravel(order="F"))
        loss0, effort0, _ = self._loss_fn(x0[0], theta.T.ravel(order="F"),
                                          *([x0[1]] if x_states is not None else []))
        loss0 = np.array(loss0).ravel()
        for size, lo, hi in self._extra[(1 if s.transcription == "multiple" else 0):]:
            lbx.append(np.full(size, lo))
            ubx.append(np.full(size, hi))
            # eta / t start at the worst loss, z at the excess over it: a feasible start.
            x0.append(np.full(size, loss0.max()) if size == 1 else np.zeros(size))
        if s.transcription == "multiple":
            lbx.insert(1, np.full(11 * n * m, -1e-9))
            ubx.insert(1, np.full(11 * n * m, np.inf))
        clock = time.perf_counter()
        sol = self.solver(x0=np.concatenate(x0), lbx=np.concatenate(lbx),
                          ubx=np.concatenate(ubx), lbg=self._lbg, ubg=self._ubg,
                          p=theta.T.ravel(order="F"))
        seconds = time.perf_counter() - clock
        stats = self.solver.stats()
        status = str(stats.get("return_status", "unknown"))
        v_opt = np.array(sol["x"]).ravel()[: self._n_v].reshape(2, n, order="F")
        temperature_c, light_h = self._unscale(v_opt)
        schedule = Schedule(np.clip(np.array(temperature_c).ravel(), t_lo, t_hi),
                            np.clip(np.array(light_h).ravel(), l_lo, l_hi))
        states = self._simulate(v_opt, theta)
        loss, effort, _ = self._loss_fn(
            v_opt.ravel(order="F"), theta.T.ravel(order="F"),
            *([states[:, 1:, :].reshape(m, -1).T.ravel(order="F")]
              if s.transcription == "multiple" else []))
        per_scenario = np.array(loss).ravel() + float(effort)
        iterations = stats.get("iter_count", -1)
        kkt = {"dual_infeasibility": _final(stats, "inf_du"),
               "primal_infeasibility": _final(stats, "inf_pr")}
        return OCPResult(schedule, s, status, bool(stats.get("success", False)),
                         float(sol["f"]), int(iterations), seconds, states[:, -1, EGG],
                         per_scenario, kkt)

    def _simulate(self, v: np.ndarray, theta: np.ndarray) -> np.ndarray:
        temperature_c, light_h = self._unscale(ca.DM(v))
        controls = np.vstack([np.array(temperature_c).ravel(), np.array(light_h).ravel()])
        out = [np.array(self._horizon(controls, th), dtype=float).T for th in theta]
        return np.stack(out)


def _final(stats: dict, key: str) -> float:
    iterations = stats.get("iterations", {})
    values = iterations.get(key, []) if isinstance(iterations, dict) else []
    return float(values[-1]) if len(values) else float("nan")


def optimize(theta: np.ndarray, settings: OCPSettings = OCPSettings(),
             start: Schedule | None = None) -> OCPResult:
    """Solve the OCP for scenarios ``theta``; raise :class:`NumericalError` if IPOPT fails."""
    theta = np.atleast_2d(theta)
    result = ScheduleOptimizer(settings, theta.shape[0]).solve(theta, start)
    if result.status not in ("Solve_Succeeded", "Solved_To_Acceptable_Level"):
        raise NumericalError(f"IPOPT failed: {result.status} after {result.iterations} "
                             "iterations")
    return result


def paper_objective(egg_mass_mg: np.ndarray, schedule: Schedule,
                    weights: ObjectiveWeights = ObjectiveWeights()) -> np.ndarray:
    """The paper objective for egg-mass trajectories (..., n_days + 1) under a schedule."""
    egg_g = np.asarray(egg_mass_mg) / 1000
    effort = np.sum(weights.R11 * (schedule.temperature_c - weights.T_amb) ** 2
                    + weights.R22 * schedule.light_h ** 2)
    return -weights.S * egg_g[..., -1] - weights.Q * egg_g[..., 1:].sum(axis=-1) + effort
