"""Optimal control: the paper's nominal OCP and a scenario OCP over parameter draws.

ONE daily schedule (temperature T_k, light tau_k, piecewise constant) is optimised with
CasADi + IPOPT. The nominal problem has one parameter set; the scenario problem has S, each with
its own dynamics (the same horizon function, mapped over scenarios), and one of three risk
measures of the egg-related loss: expected value (``mean``), CVaR at level alpha
(``cvar``, Rockafellar-Uryasev) or worst case (``worst``, epigraph form). The CVaR forms (the
``cvar`` objective and the chance constraint) are smoothed by default
(:func:`smoothed_cvar`), or exact in epigraph form (``cvar_form="epigraph"``).

Objective (paper section III, SPEC section 2), egg mass in grams:
``J = -S m_e(t_f) + sum_k [-Q m_e(t_k) + R11 (T_k - T_amb)^2 + R22 tau_k^2]``,
or, with ``objective="profit"``, minus the profit of :class:`Economics`.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, replace
from functools import lru_cache

import casadi as ca
import numpy as np

from ..core.errors import InputError, NumericalError
from ..core.parallel import Execution
from ..core.settings import Settings, group, option
from ..model.compiled import compiled
from ..model.equations import (
    LIGHT_BOUNDS_H,
    N_STATES,
    N_THETA,
    STATE_INDEX,
    TEMPERATURE_BOUNDS_C,
    THETA_INDEX,
    initial_state,
)
from ..model.schedule import Schedule
from ..model.simulate import (
    DEFAULT_INTEGRATOR,
    DEFAULT_THREADS,
    Integrator,
    day_step,
    horizon_function,
)

MODES: tuple[str, ...] = ("nominal", "mean", "cvar", "worst")
#: Box for the CVaR/epigraph variables, in units of the warm start's mean loss (losses are
#: about -1 there). Without it the quasi-Newton steps in these zero-curvature directions can
#: run away; a solution on this box is reported as a failure.
AUX_BOUND = 50.0
EGG = STATE_INDEX["egg_mass_mg"]
#: Climate of the days past a cage's own horizon in the compiled scenario function (a cycle
#: shorter than the function, a room's later-stocked cages): their eggs weigh nothing, and
#: the benchmark climate keeps their states, and so the gradient's zeros, finite.
PAD_CLIMATE = (25.0, 16.0)
#: Status of a warm start under which some scenario's states are not finite: cages whose
#: energy curve falls off below the climate lose their reserves faster than the fixed-step
#: integrator can follow (the exact solution has the flies dead within hours).
NON_FINITE_START = "Non_Finite_States_At_Warm_Start"
#: Status of a solve whose returned schedule violates the chance constraint's exact CVaR form
#: by more than :data:`CHANCE_TOLERANCE` (in units of :func:`chance_units`).
CHANCE_VIOLATED = "Chance_Constraint_Violated"
CHANCE_TOLERANCE = 1e-4  # IPOPT's acceptable level leaves ~1e-6 per constraint, x 1/(1-P)


def chance_units(min_egg_mass_mg: float, final_mg: np.ndarray) -> float:
    """The unit of the chance constraint's shortfall ``M - m_e``: the larger of M and the
    warm start's mean final egg mass (at least 1 mg), so the shortfall and its CVaR
    variable stay of order one (and inside :data:`AUX_BOUND`) for any M."""
    mean = float(np.mean(final_mg)) if np.all(np.isfinite(final_mg)) else 0.0
    return max(min_egg_mass_mg, mean, 1.0)


def chance_shortfall(settings: OCPSettings, final_mg, unit):
    """The chance constraint's shortfall ``(M - m_e) / unit`` per scenario (numpy, or the
    NLP's CasADi row with a symbolic unit)."""
    return (settings.min_egg_mass_mg - final_mg) / unit


def chance_excess(settings: OCPSettings, final_mg: np.ndarray, unit: float) -> float:
    """The exact conservative form of the chance constraint, ``CVaR_{1-P}((M - m_e) /
    unit)``: <= 0 where it holds (it implies P(m_e >= M) >= P)."""
    shortfall = chance_shortfall(settings, np.asarray(final_mg, dtype=float), unit)
    return risk_measure(shortfall, "cvar", 1 - settings.confidence)


@dataclass(frozen=True)
class ObjectiveWeights(Settings):
    """Weights of the paper's objective (section III); egg mass enters in grams."""

    Q: float = option(1e4, "weight Q of the running egg mass, per g and day", minimum=0.0,
                      flag="--weight-q")
    S: float = option(1e5, "weight S of the final egg mass, per g", minimum=0.0,
                      flag="--weight-s")
    R11: float = option(1.0, "weight R11 of the temperature effort, per C^2 and day",
                        minimum=0.0, flag="--weight-r11")
    R22: float = option(1.0, "weight R22 of the light effort, per h^2 and day", minimum=0.0,
                        flag="--weight-r22")
    T_amb: float = option(20.0, "ambient temperature: holding it costs nothing", unit="C",
                          flag="--ambient-c")

    def effort(self, temperature_c, light_h):
        """Input cost ``sum_k R11 (T_k - T_amb)^2 + R22 tau_k^2`` (numpy or CasADi rows)."""
        terms = self.R11 * (temperature_c - self.T_amb) ** 2 + self.R22 * light_h ** 2
        return ca.sum2(terms) if isinstance(terms, (ca.SX, ca.MX)) else np.sum(terms, axis=-1)


def day_weights(n_days: int, q: float, s: float, horizon: int | None = None) -> np.ndarray:
    """The weights of :func:`egg_loss` on the egg mass of days 0..horizon: Q on the days
    before ``n_days``, S on day ``n_days`` and none after (``horizon`` >= ``n_days``)."""
    weights = np.zeros((horizon or n_days) + 1)
    weights[:n_days] = q
    weights[n_days] = s
    return weights


def cage_schedule(schedule: Schedule, start: int) -> Schedule:
    """The climate a cage stocked on day ``start`` of a room's schedule lives under, from
    its own day 0, padded to the room's length with :data:`PAD_CLIMATE` (days it does not
    live)."""
    pad = np.ones(start)
    return Schedule(np.r_[schedule.temperature_c[start:], PAD_CLIMATE[0] * pad],
                    np.r_[schedule.light_h[start:], PAD_CLIMATE[1] * pad])


def egg_loss(eggs_mg, q: float, s: float):
    """Egg part of the objective, the one loss of every transcription and of evaluation:
    ``-(S m_e(t_N) + Q sum_{k=0}^{N-1} m_e(t_k)) / 1000`` (egg mass in grams, SPEC section 2).

    eggs_mg: egg mass at days 0..N, one row per scenario (numpy (..., N+1) or CasADi (m, N+1));
    returns one loss per row.
    """
    if isinstance(eggs_mg, (ca.SX, ca.MX)):
        n = eggs_mg.size2() - 1
        return -(s * eggs_mg[:, n] + q * ca.sum2(eggs_mg[:, :n])) / 1000
    eggs_mg = np.asarray(eggs_mg)
    n = eggs_mg.shape[-1] - 1
    return -(s * eggs_mg[..., n] + q * eggs_mg[..., :n].sum(axis=-1)) / 1000


@dataclass(frozen=True)
class Economics(Settings):
    """Energy and value of one cage (documented defaults; set your own).

    Heating power ``ua_w_per_k * (T - T_amb)`` above ambient, cooling the same divided by
    ``cop_cooling`` below it, for 24 h a day; lighting ``light_w`` for tau hours a day.
    """

    ua_w_per_k: float = option(1.5, "thermal conductance of the cage (an insulated 1 m^3 "
                               "cage)", minimum=0.0, unit="W/K")
    cop_cooling: float = option(3.0, "coefficient of performance of the cooler", above=0.0)
    light_w: float = option(40.0, "power of the LED panel over the cage", minimum=0.0,
                            unit="W")
    price_eur_per_kwh: float = option(0.30, "electricity price", minimum=0.0,
                                      unit="EUR/kWh")
    egg_value_eur_per_g: float = option(2.0, "value of the eggs (assumption: about 40,000 "
                                        "eggs per gram)", minimum=0.0, unit="EUR/g")
    T_amb: float = option(20.0, "ambient temperature of the room: neither heating nor "
                          "cooling", unit="C", flag="--economics-ambient-c")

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

    def symbolic_cost_eur(self, temperature_c, light_h):
        """Energy cost as a smooth CasADi expression of the daily controls (column vectors)."""
        delta = temperature_c - self.T_amb
        # Smooth |.|-like split so IPOPT sees a differentiable cost.
        heat = ca.sqrt(delta ** 2 + 1e-4)
        power = self.ua_w_per_k * (heat * (1 + 1 / self.cop_cooling) / 2
                                   + delta * (1 - 1 / self.cop_cooling) / 2)
        kwh = ca.sum1(power) * 24 / 1000 + ca.sum1(self.light_w * light_h) / 1000
        return kwh * self.price_eur_per_kwh


@dataclass(frozen=True)
class OCPSettings(Settings):
    """The optimal control problem and its solver (paper section III, SPEC section 2)."""

    n_days: int = option(14, "horizon in days", minimum=1, maximum=366, flag="--days",
                         metavar="N")
    mode: str = option("nominal", "nominal: one parameter set (the paper's OCP); mean, cvar, "
                       "worst: one schedule over S scenarios", choices=MODES)
    alpha: float = option(0.1, "CVaR tail share (the mean of the worst alpha share of "
                          "losses; 1 is the mean)", above=0.0, maximum=1.0)
    objective: str = option("paper", "paper: the weighted egg/effort objective; profit: egg "
                            "value minus energy cost (control.Economics)",
                            choices=("paper", "profit"))
    transcription: str = option("single", "single shooting (faster) or multiple shooting",
                                choices=("single", "multiple"))
    max_ramp_c: float | None = option(None, "largest change of the temperature from one day "
                                      "to the next (off: none)", minimum=0.0,
                                      unit="C per day", flag="--max-ramp", metavar="C")
    min_egg_mass_mg: float | None = option(None, "chance constraint: final egg mass at least "
                                           "M with probability --confidence, in the "
                                           "conservative CVaR form over the scenarios",
                                           minimum=0.0, unit="mg", flag="--min-egg-mass",
                                           metavar="M")
    confidence: float = option(0.9, "probability P of the chance constraint", above=0.0,
                               below=1.0, metavar="P")
    cvar_form: str = option("smooth", "the CVaR forms in the NLP: smooth (softplus, one extra "
                            "variable; faster) or epigraph (exact: S extra variables and "
                            "constraints)", choices=("smooth", "epigraph"))
    smoothing: float = option(1e-3, "width of the softplus of the smooth CVaR forms, in units "
                              "of the warm start's mean loss (objective) or egg mass (chance "
                              "constraint; smaller: closer to the exact CVaR)", above=0.0,
                              maximum=0.1, metavar="W")
    hessian_memory: int = option(60, "IPOPT's limited-memory Hessian: number of gradient "
                                 "pairs kept (IPOPT's default 6 stalls on heavy-tailed "
                                 "scenario sets)", minimum=1, metavar="K")
    cage_starts: tuple[int, ...] = option((0,), "a room: one climate for cages stocked on "
                                          "these days of the horizon, each laying until "
                                          "its end; the objective sums the cages' eggs",
                                          flag="--cage-starts", metavar="DAYS")
    tol: float = option(1e-8, "IPOPT tolerance", above=0.0)
    max_iter: int = option(500, "IPOPT iteration limit", minimum=1)
    weights: ObjectiveWeights = group(ObjectiveWeights, "paper objective weights")
    economics: Economics = group(Economics, "economics (--objective profit, the energy report)")
    integrator: Integrator = DEFAULT_INTEGRATOR
    threads: int = option(DEFAULT_THREADS, "threads the compiled scenario function is mapped "
                          "over (units on several workers: at most the cores each is left)",
                          minimum=1)

    def __post_init__(self):
        super().__post_init__()
        try:
            starts = tuple(int(day) for day in self.cage_starts)
        except (TypeError, ValueError):
            raise InputError(f"--cage-starts must be whole days, got "
                             f"{','.join(map(str, self.cage_starts))}") from None
        bad = [day for day in starts if not 0 <= day < self.n_days]
        if not starts or bad or len(set(starts)) < len(starts):
            raise InputError(f"--cage-starts must be distinct days 0..{self.n_days - 1} of "
                             f"the {self.n_days}-day horizon, got {','.join(map(str, starts))}")
        object.__setattr__(self, "cage_starts", starts)

    def for_units(self, execution: Execution) -> OCPSettings:
        """These settings as the units of a study on ``execution`` run them: on as many
        threads as it leaves each (:meth:`Execution.unit_threads`; results do not depend on
        it)."""
        return replace(self, threads=execution.unit_threads(self.threads))

    def single_cage(self, study: str) -> None:
        """Refuse a room (``--cage-starts``) for a study of single cages."""
        if self.cage_starts != (0,):
            raise InputError(f"{study} runs single cages: leave out --cage-starts")

    def egg_weights(self) -> tuple[float, float]:
        """(Q, S) of :func:`egg_loss`: the paper's weights, or (0, value per g) for profit."""
        if self.objective == "paper":
            return self.weights.Q, self.weights.S
        return 0.0, self.economics.egg_value_eur_per_g

    def input_cost(self, temperature_c, light_h):
        """The objective's input part for daily controls (CasADi rows, or numpy arrays): the
        paper's effort, or the energy cost (smoothed as IPOPT sees it)."""
        if self.objective == "paper":
            return self.weights.effort(temperature_c, light_h)
        if isinstance(temperature_c, (ca.SX, ca.MX)):
            return self.economics.symbolic_cost_eur(temperature_c.T, light_h.T)
        return float(self.economics.symbolic_cost_eur(ca.DM(temperature_c), ca.DM(light_h)))

    def objectives(self, schedule: Schedule, eggs_mg: np.ndarray) -> np.ndarray:
        """The OCP objective per scenario from egg trajectories (scenarios x N+1) under a
        schedule: egg loss plus input cost, as the NLP computes it."""
        return (egg_loss(eggs_mg, *self.egg_weights())
                + self.input_cost(schedule.temperature_c, schedule.light_h))

    def cage_eggs(self, schedule: Schedule, theta: np.ndarray, run) -> list[np.ndarray]:
        """Egg mass of each of the room's cages (``cage_starts``; one cage by default) on
        its own days 0..N - start, per scenario (row of ``theta``): (scenarios, days + 1)
        each. ``run(theta, schedule)`` simulates: states (scenarios, n_days + 1, 11)."""
        return [run(theta, cage_schedule(schedule, start))[:, :schedule.n_days - start + 1, EGG]
                for start in self.cage_starts]

    def egg_outcomes(self, schedule: Schedule, theta: np.ndarray, run
                     ) -> tuple[np.ndarray, np.ndarray]:
        """Per scenario: the egg part of the objective and the final egg mass, each summed
        over the room's cages (:meth:`cage_eggs`)."""
        eggs = self.cage_eggs(schedule, theta, run)
        return (sum(egg_loss(e, *self.egg_weights()) for e in eggs),
                sum(e[:, -1] for e in eggs))

    def judge(self, schedule: Schedule, theta: np.ndarray, run
              ) -> tuple[np.ndarray, np.ndarray]:
        """Per scenario: the OCP objective (the room's eggs plus the one climate's input
        cost) and the room's final egg mass, as the NLP computes them."""
        loss, final = self.egg_outcomes(schedule, theta, run)
        return loss + self.input_cost(schedule.temperature_c, schedule.light_h), final


@dataclass(frozen=True)
class ControlBox:
    """Where a schedule's controls may go besides the model's box: the temperatures of the
    trust region (``--max-extrapolation``) and the first days already applied (replanning
    a running cage, SPEC section 9: the census climate, fixed as applied)."""

    temperature_c: tuple[float, float] | None = None
    applied: Schedule | None = None

    @property
    def fixed_days(self) -> int:
        return 0 if self.applied is None else self.applied.n_days

    def with_applied(self, schedule: Schedule) -> Schedule:
        """``schedule`` with its first days replaced by the applied ones."""
        d = self.fixed_days
        if d == 0:
            return schedule
        if d >= schedule.n_days:
            raise InputError(f"{d} days already applied leave nothing to plan in a "
                             f"{schedule.n_days}-day horizon")
        return Schedule(np.r_[self.applied.temperature_c, schedule.temperature_c[d:]],
                        np.r_[self.applied.light_h, schedule.light_h[d:]])


#: No limits besides the model's control box.
MODEL_BOX = ControlBox()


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
    scaled_controls: np.ndarray  # IPOPT's control variables in [0, 1], before any clipping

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
    parameters, so new draws re-use the same solver. ``horizon`` (>= the settings' days):
    the compiled scenario function to use, so a search over cycle lengths compiles one
    function (the days past a cycle are padded and weigh nothing).
    """

    def __init__(self, settings: OCPSettings = OCPSettings(), n_scenarios: int = 1,
                 horizon: int | None = None):
        self.settings = settings
        self.n_scenarios = n_scenarios
        self.horizon = horizon or settings.n_days
        if self.horizon < settings.n_days:
            raise InputError(f"a {self.horizon}-day scenario function cannot plan "
                             f"{settings.n_days} days")
        if settings.transcription == "multiple" and (self.horizon != settings.n_days
                                                     or len(settings.cage_starts) > 1):
            raise InputError("multiple shooting plans one cage over its own horizon: use "
                             "--transcription single for rooms and cycle searches")
        self._build()

    # Scaled controls in [0, 1]: T = T_lo + 25 v, tau = tau_lo + 22 w.
    def _unscale(self, v):
        (t_lo, t_hi), (l_lo, l_hi) = TEMPERATURE_BOUNDS_C, LIGHT_BOUNDS_H
        return t_lo + (t_hi - t_lo) * v[0, :], l_lo + (l_hi - l_lo) * v[1, :]

    def _build(self) -> None:
        s, n, m = self.settings, self.settings.n_days, self.n_scenarios
        v = ca.MX.sym("v", 2, n)
        theta = ca.MX.sym("theta", N_THETA, m)
        # Losses are ~1e5 (paper weights): IPOPT works in units of the warm start's loss.
        scale = ca.MX.sym("loss_scale")
        # The chance constraint's shortfall in units of the larger of M and the warm start's
        # mean egg mass: M alone makes it -50 and below for an M far under what cages lay.
        chance_scale = ca.MX.sym("chance_scale")
        temperature_c, light_h = self._unscale(v)
        controls = ca.vertcat(temperature_c, light_h)
        effort = s.input_cost(temperature_c, light_h)
        g_parts, lbg, ubg, extra = [], [], [], []
        if s.transcription == "single":
            loss, final_mg = self._single_shooting(controls, theta)
            loss = loss / scale
        else:
            loss, final_mg, states_var, g, bounds = self._multiple_shooting(controls, theta)
            loss = loss / scale
            extra.append(("states", states_var, 0.0, np.inf))
            g_parts.append(g)
            lbg.append(bounds)
            ubg.append(bounds)
        if s.mode in ("nominal", "mean"):
            risk = ca.sum2(loss) / m
        elif s.mode == "cvar":
            risk = self._cvar(loss, s.alpha, "", extra, g_parts, lbg, ubg)
        else:
            t = ca.MX.sym("t")
            extra.append(("t", t, -AUX_BOUND, AUX_BOUND))
            risk = t
            g_parts.append((ca.repmat(t, 1, m) - loss).T)  # t >= L_s
            lbg.append(np.zeros(m))
            ubg.append(np.full(m, np.inf))
        if s.min_egg_mass_mg is not None:
            # P(m_e >= M) >= P, conservatively: CVaR at 1 - P of the scaled shortfall
            # (M - m_e) / scale is <= 0 (Rockafellar-Uryasev, as the cvar mode; the smoothing
            # only over-estimates the CVaR, so the constraint stays conservative).
            shortfall = chance_shortfall(s, final_mg, chance_scale)
            cvar_c = self._cvar(shortfall, 1 - s.confidence, "_c", extra, g_parts, lbg, ubg)
            g_parts.append(cvar_c)
            lbg.append(np.full(1, -np.inf))
            ubg.append(np.zeros(1))
        if s.max_ramp_c is not None and n > 1:
            # Last, so that solve() can free the steps between days already applied.
            g_parts.append((temperature_c[1:] - temperature_c[:-1]).T)
            lbg.append(np.full(n - 1, -s.max_ramp_c))
            ubg.append(np.full(n - 1, s.max_ramp_c))
        variables = ca.vertcat(ca.vec(v), *[e[1] for e in extra])
        nlp = {"x": variables, "p": ca.vertcat(ca.vec(theta), scale, chance_scale),
               "f": risk + effort / scale,
               "g": ca.vertcat(*g_parts) if g_parts else ca.MX(0, 1)}
        options = {"ipopt.tol": s.tol, "ipopt.max_iter": s.max_iter, "ipopt.print_level": 0,
                   "ipopt.sb": "yes",  # no banner: it showed even with --quiet
                   "print_time": False, "ipopt.acceptable_tol": 1e-6,
                   # A scenario whose states overflow at a trial point is IPOPT's to back off
                   # from (it does); CasADi's line per such evaluation flooded the output.
                   "show_eval_warnings": False,
                   # 60 > the 28 controls: quasi-Newton with a full-rank memory (IPOPT's
                   # default of 6 needs three times the iterations, and on heavy-tailed
                   # scenario sets ends at the iteration limit: benchmarks/ocp_heavy_tails.py).
                   "ipopt.hessian_approximation": "limited-memory" if s.transcription
                   == "single" else "exact",
                   "ipopt.limited_memory_max_history": s.hessian_memory}
        self.solver = ca.nlpsol("ocp", "ipopt", nlp, options)
        self._lbg = np.concatenate(lbg) if lbg else np.zeros(0)
        self._ubg = np.concatenate(ubg) if ubg else np.zeros(0)
        self._extra = [(role, int(var.numel()), lo, hi) for role, var, lo, hi in extra]
        self._horizon = horizon_function(day_step(integrator=s.integrator), n)

    def _single_shooting(self, controls, theta):
        """Egg loss and final egg mass per scenario (1 x m rows), summed over the room's
        cages: one mapped call of the compiled scenario function over cages x scenarios,
        each cage under the room's climate from its stocking day, padded to the function's
        horizon with :data:`PAD_CLIMATE` and weighed only over its own days (Eq. 21's egg
        mass)."""
        s, n, m, h = self.settings, self.settings.n_days, self.n_scenarios, self.horizon
        starts = s.cage_starts
        q, s_w = s.egg_weights()
        fn = scenario_function(h, s.integrator)
        columns, weights, picks = [], [], []
        for start in starts:
            days = n - start
            pad = ca.repmat(ca.DM(PAD_CLIMATE), 1, h - days)
            columns.append(ca.repmat(ca.horzcat(controls[:, start:], pad), 1, m))
            weights.append(np.tile(day_weights(days, q, s_w, h), m))
            picks.append(np.tile(np.eye(h + 1)[days], m))
        width = m * len(starts)
        mapped = fn.map(width, "thread", s.threads) if width > 1 else fn
        loss, final_mg = mapped(ca.horzcat(*columns), ca.repmat(theta, 1, len(starts)),
                                ca.DM(np.concatenate(weights)).T,
                                ca.DM(np.concatenate(picks)).T)
        cages = range(len(starts))
        return (sum(loss[:, j * m:(j + 1) * m] for j in cages),
                sum(final_mg[:, j * m:(j + 1) * m] for j in cages))

    def _cvar(self, losses, alpha: float, suffix: str, extra, g_parts, lbg, ubg):
        """Rockafellar-Uryasev CVaR of a row of losses in the chosen form, its variables
        (``eta``, and for the epigraph ``z``, with ``suffix``) added to ``extra`` and the
        epigraph's constraints ``z_s >= L_s - eta`` to ``g_parts``."""
        m, s = losses.shape[1], self.settings
        eta = ca.MX.sym("eta" + suffix)
        extra.append(("eta" + suffix, eta, -AUX_BOUND, AUX_BOUND))
        if s.cvar_form == "smooth":
            return smoothed_cvar(losses, eta, alpha, s.smoothing)
        z = ca.MX.sym("z" + suffix, 1, m)
        extra.append(("z" + suffix, z.T, 0.0, AUX_BOUND))
        # repmat: MX does not broadcast a 1x1 symbol over a row here (only entry 0 got it).
        g_parts.append((z - losses + ca.repmat(eta, 1, m)).T)
        lbg.append(np.zeros(m))
        ubg.append(np.full(m, np.inf))
        return eta + ca.sum2(z) / (alpha * m)

    def _multiple_shooting(self, controls, theta):
        """States of every scenario and day as variables, continuity as constraints."""
        n, m = self.settings.n_days, self.n_scenarios
        step = day_step(integrator=self.settings.integrator).map(n * m, "thread",
                                                                 self.settings.threads)
        states = ca.MX.sym("x", N_STATES, n * m)  # scenario-major: columns j*n .. j*n+n-1
        x0 = ca.horzcat(*[initial_state(theta[:, j]) for j in range(m)])
        previous = ca.horzcat(*[ca.horzcat(x0[:, j], states[:, j * n:j * n + n - 1])
                                for j in range(m)])
        per_day = [j for j in range(m) for _ in range(n)]
        nxt = step(previous, ca.repmat(controls, 1, m), theta[:, per_day])
        n0 = theta[THETA_INDEX["n_female_0"], per_day]
        gap = (nxt - states) / ca.repmat(n0, N_STATES, 1)  # scaled by the cage size
        eggs = ca.vertcat(ca.MX.zeros(1, m), ca.reshape(states[EGG, :], n, m))  # day 0..n
        loss = egg_loss(eggs.T, *self.settings.egg_weights()).T
        return loss, eggs[n, :], ca.vec(states), ca.vec(gap), np.zeros(N_STATES * n * m)

    def warm_start(self, theta: np.ndarray, start: Schedule, box: ControlBox = MODEL_BOX
                   ) -> dict[str, np.ndarray]:
        """NLP start point and bounds from a schedule: each auxiliary variable by its role
        (multiple-shooting states, CVaR's eta and z, the epigraph t, the chance constraint's
        eta_c and z_c), never by its size. ``box`` narrows the temperatures (the trust
        region around the data) and fixes the days already applied."""
        s, n = self.settings, self.settings.n_days
        lower, upper = np.zeros((2, n)), np.ones((2, n))
        if box.temperature_c is not None:
            (t_lo, t_hi), (lo, hi) = TEMPERATURE_BOUNDS_C, box.temperature_c
            lower[0], upper[0] = (lo - t_lo) / (t_hi - t_lo), (hi - t_lo) / (t_hi - t_lo)
        v_applied = self._scale(box.with_applied(start))
        d = box.fixed_days  # as applied, even where outside the boxes (a census's dark days)
        lower[:, :d] = upper[:, :d] = v_applied[:, :d]
        # The start IPOPT gets is the clipped one: judge that one (a start outside the trust
        # region may overflow where the clipped one does not).
        v0 = np.clip(v_applied, lower, upper)
        start = box.with_applied(self._unscale_schedule(v0))
        losses0, final0 = s.egg_outcomes(start, theta, self._simulate)
        mean_loss = float(np.abs(losses0).mean())
        loss_scale = max(mean_loss, 1e-9) if np.isfinite(mean_loss) else float("nan")
        loss0 = losses0 / loss_scale
        var = np.quantile(loss0, 1 - s.alpha)
        short0, chance_scale = np.zeros(len(theta)), 1.0
        if s.min_egg_mass_mg is not None:
            chance_scale = chance_units(s.min_egg_mass_mg, final0)
            short0 = chance_shortfall(s, final0, chance_scale)
        var_c = np.quantile(short0, s.confidence)
        warm = {"eta": np.full(1, var),  # eta at the alpha-quantile of the losses (VaR)
                "z": np.maximum(loss0 - var, 0.0),  # excess over VaR: the tightest feasible z
                "t": np.full(1, loss0.max()),  # epigraph at the worst loss
                "eta_c": np.full(1, var_c), "z_c": np.maximum(short0 - var_c, 0.0)}
        if s.transcription == "multiple":  # the warm start's trajectories
            warm["states"] = self._simulate(theta, start)[:, 1:, :].reshape(-1)
        x0 = [v0.ravel(order="F")]
        lbx, ubx = [lower.ravel(order="F")], [upper.ravel(order="F")]
        for role, size, lo, hi in self._extra:
            lbx.append(np.full(size, lo))
            ubx.append(np.full(size, hi))
            x0.append(warm[role])
        return {"x0": np.concatenate(x0), "lbx": np.concatenate(lbx),
                "ubx": np.concatenate(ubx), "loss_scale": np.array(loss_scale),
                "chance_scale": np.array(chance_scale),
                "roles": np.concatenate([[role] * size for role, size, *_ in
                                         [("controls", 2 * n), *self._extra]])}

    def solve(self, theta: np.ndarray, start: Schedule | None = None,
              box: ControlBox = MODEL_BOX) -> OCPResult:
        """Optimise one schedule for the scenarios ``theta`` (m x N_THETA)."""
        s, n, m = self.settings, self.settings.n_days, self.n_scenarios
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        if theta.shape != (m, N_THETA):
            raise InputError(f"expected {m} scenarios of {N_THETA} parameters, got {theta.shape}")
        start = start or Schedule.benchmark(n)
        if start.n_days != n:
            raise InputError(f"warm start has {start.n_days} days, the problem {n}")
        warm = self.warm_start(theta, start, box)
        loss_scale = float(warm["loss_scale"])
        if not np.isfinite(loss_scale):
            # Some scenarios' states overflow under this start (benchmarks/ocp_heavy_tails.py):
            # IPOPT could only stop at its first evaluation.
            return OCPResult(start, s, NON_FINITE_START, False, float("nan"), 0, 0.0,
                             np.full(m, np.nan), np.full(m, np.nan),
                             {"dual_infeasibility": float("nan"),
                              "primal_infeasibility": float("nan")}, self._scale(start))
        lbg, ubg = self._lbg.copy(), self._ubg.copy()
        if s.max_ramp_c is not None and box.fixed_days > 1:
            # Steps between two applied days are history, not decisions: a census climate
            # that jumped would make the plan infeasible. The step from the last applied day
            # to the first free one stays limited.
            first = lbg.size - (n - 1)
            lbg[first:first + box.fixed_days - 1] = -np.inf
            ubg[first:first + box.fixed_days - 1] = np.inf
        clock = time.perf_counter()
        sol = self.solver(x0=warm["x0"], lbx=warm["lbx"], ubx=warm["ubx"], lbg=lbg, ubg=ubg,
                          p=np.r_[theta.T.ravel(order="F"), loss_scale, warm["chance_scale"]])
        seconds = time.perf_counter() - clock
        stats = self.solver.stats()
        status = str(stats.get("return_status", "unknown"))
        success = bool(stats.get("success", False))
        x_opt = np.array(sol["x"]).ravel()
        aux = x_opt[np.isin(warm["roles"], ("eta", "z", "t", "eta_c", "z_c"))]
        if np.any(np.abs(aux) > 0.99 * AUX_BOUND):
            status, success = "Auxiliary_Variable_At_Bound", False
        v_opt = x_opt[: 2 * n].reshape(2, n, order="F")
        schedule = box.with_applied(self._unscale_schedule(v_opt))
        per_scenario, final_mg = s.judge(schedule, theta, self._simulate)
        if success and s.min_egg_mass_mg is not None and chance_excess(
                s, final_mg, float(warm["chance_scale"])) > CHANCE_TOLERANCE:
            # IPOPT's acceptable level admits a violated constraint (and the returned
            # schedule is clipped): what counts is the exact CVaR form of what is returned.
            status, success = CHANCE_VIOLATED, False
        kkt = {"dual_infeasibility": _final(stats, "inf_du"),
               "primal_infeasibility": _final(stats, "inf_pr")}
        return OCPResult(schedule, s, status, success,
                         risk_measure(per_scenario, s.mode, s.alpha),
                         int(stats.get("iter_count", -1)), seconds, final_mg,
                         per_scenario, kkt, v_opt)

    @staticmethod
    def _unscale_schedule(v: np.ndarray) -> Schedule:
        """The schedule of scaled controls ``v`` (2 x n in [0, 1]), clipped to the box."""
        (t_lo, t_hi), (l_lo, l_hi) = TEMPERATURE_BOUNDS_C, LIGHT_BOUNDS_H
        return Schedule(np.clip(t_lo + (t_hi - t_lo) * v[0], t_lo, t_hi),
                        np.clip(l_lo + (l_hi - l_lo) * v[1], l_lo, l_hi))

    def _scale(self, schedule: Schedule) -> np.ndarray:
        (t_lo, t_hi), (l_lo, l_hi) = TEMPERATURE_BOUNDS_C, LIGHT_BOUNDS_H
        return np.vstack([(schedule.temperature_c - t_lo) / (t_hi - t_lo),
                          (schedule.light_h - l_lo) / (l_hi - l_lo)])

    def _simulate(self, theta: np.ndarray, schedule: Schedule) -> np.ndarray:
        controls = schedule.controls()
        return np.stack([np.array(self._horizon(controls, th), dtype=float).T for th in theta])


@lru_cache(maxsize=4)
def scenario_function(n_days: int, integrator: Integrator = DEFAULT_INTEGRATOR) -> ca.Function:
    """Egg-related loss of one scenario and one day's egg mass, ``(U, theta, w, pick) ->
    (-w . m_e / 1000, pick . m_e in mg)`` over the egg mass m_e of days 0..n_days (Eq. 21),
    compiled to C with its Jacobian (cached per machine). With ``w`` from
    :func:`day_weights` the loss is :func:`egg_loss` of any horizon up to ``n_days``, so one
    compiled function serves every cycle length and every cage of a room.

    Mapped over scenarios in the NLP; its first derivatives come from the compiled Jacobian,
    so IPOPT runs with a limited-memory Hessian.
    """
    controls = ca.MX.sym("U", 2, n_days)
    theta = ca.MX.sym("theta", N_THETA)
    weights = ca.MX.sym("day_weights", 1, n_days + 1)
    pick = ca.MX.sym("pick", 1, n_days + 1)
    eggs = horizon_function(day_step(integrator=integrator), n_days)(controls, theta)[EGG, :]
    fn = ca.Function(f"scenario_{n_days}d", [controls, theta, weights, pick],
                     [-ca.dot(weights, eggs) / 1000, ca.dot(pick, eggs)])
    return compiled(fn, ("-O1",), with_jacobian=True)


def smoothed_cvar(losses, eta, alpha: float, width: float):
    """Rockafellar-Uryasev's CVaR form ``eta + sum_s (L_s - eta)+ / (alpha S)`` of a row of
    losses with the kink smoothed: ``(x)+ ~ width * log(1 + exp(x / width))``.

    The smooth form keeps the NLP in the controls and one auxiliary variable, so IPOPT's
    quasi-Newton Hessian sees a mean-like objective; the exact epigraph form (S more variables
    and S constraints) took two to three times the iterations and twice the time per
    iteration. The softplus is above the kink, by at most ``width log 2`` per scenario and
    only for scenarios within a few widths of eta, so the minimum over eta is an upper bound
    on the exact CVaR, close to it (measured: 2e-6 of the objective at width 1e-3).
    """
    x = (losses - ca.repmat(eta, 1, losses.shape[1])) / width
    softplus = ca.fmax(x, 0) + ca.log1p(ca.exp(-ca.fabs(x)))  # without overflow
    return eta + width * ca.sum2(softplus) / (alpha * losses.shape[1])


def risk_measure(objectives, mode: str, alpha: float = 0.1, weights=None) -> float:
    """The OCP's risk measure of per-scenario objectives (lower is better): the mean
    (``nominal``, ``mean``), CVaR at ``alpha`` (``cvar``: the mean of the worst alpha share,
    the boundary scenario weighted by its fraction, which is the minimum of Rockafellar and
    Uryasev's ``eta + E[(L - eta)+] / alpha``) or the maximum (``worst``). ``weights``
    (normalised here): the same of a weighted sample, e.g. importance-weighted draws; the
    worst case is then the largest objective of positive weight."""
    if weights is not None:
        return _weighted_risk(np.asarray(objectives, dtype=float).ravel(),
                              np.asarray(weights, dtype=float).ravel(), mode, alpha)
    worst_first = np.sort(np.asarray(objectives, dtype=float).ravel())[::-1]
    if mode in ("nominal", "mean"):
        return float(worst_first.mean())
    if mode == "worst":
        return float(worst_first[0])
    k = alpha * worst_first.size
    full = int(np.floor(k))
    part = (k - full) * worst_first[full] if full < worst_first.size else 0.0
    return float((worst_first[:full].sum() + part) / k)


def _weighted_risk(values: np.ndarray, weights: np.ndarray, mode: str, alpha: float) -> float:
    """:func:`risk_measure` of a weighted sample: the worst scenarios until their weight
    reaches alpha, the boundary one by its fraction (equal weights give the same)."""
    order = np.argsort(-values, kind="stable")
    worst_first, w = values[order], weights[order] / weights.sum()
    if mode in ("nominal", "mean"):
        return float(w @ worst_first)
    if mode == "worst":
        return float(worst_first[w > 0][0])
    before = np.concatenate([[0.0], np.cumsum(w)[:-1]])
    return float(np.clip(alpha - before, 0.0, w) @ worst_first / alpha)


def _final(stats: dict, key: str) -> float:
    iterations = stats.get("iterations", {})
    values = iterations.get(key, []) if isinstance(iterations, dict) else []
    return float(values[-1]) if len(values) else float("nan")


def default_starts(n_days: int) -> tuple[Schedule, ...]:
    """Warm starts: the benchmark (as the paper) and a warm, dim constant climate.

    The OCP is non-convex; from these two IPOPT reaches the two local optima seen here.
    """
    return Schedule.benchmark(n_days), Schedule.constant(35.0, 8.0, n_days)


def optimize(theta: np.ndarray, settings: OCPSettings = OCPSettings(),
             starts: tuple[Schedule, ...] | None = None, progress=None,
             box: ControlBox = MODEL_BOX, horizon: int | None = None) -> OCPResult:
    """Solve the OCP for scenarios ``theta`` from each warm start; keep the best.

    ``cvar`` and ``worst`` continue from the ``mean`` solution over the same scenarios
    (solved first from the same starts): the risk-neutral optimum is where a risk-averse
    one usually lies close to, and the tail objectives are flatter far from it.
    ``horizon``: the compiled scenario function's (:class:`ScheduleOptimizer`).
    Raises :class:`NumericalError` with IPOPT's status if no start converges.
    """
    theta = np.atleast_2d(theta)
    starts = tuple(starts or default_starts(settings.n_days))
    if settings.mode in ("cvar", "worst"):
        mean = optimize(theta, replace(settings, mode="mean"), starts, progress, box, horizon)
        starts = (*starts, mean.schedule)
    optimizer = ScheduleOptimizer(settings, theta.shape[0], horizon)
    best, statuses = None, []
    for k, start in enumerate(starts):
        result = optimizer.solve(theta, start, box)
        statuses.append(result.status)
        if progress:
            progress(f"{settings.mode} start {k + 1}/{len(starts)}: {result.status}, objective "
                     f"{result.objective:.6g}, {result.iterations} iterations, "
                     f"{result.solve_seconds:.1f} s")
        ok = result.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
        if ok and (best is None or result.objective < best.objective):
            best = result
    if best is None:
        hint = ("; the chance constraint may be out of reach for these scenarios (lower "
                "--min-egg-mass or --confidence)" if settings.min_egg_mass_mg is not None
                else "")
        if NON_FINITE_START in statuses:
            hint += ("; some scenarios' states overflow (reserves collapsing at these "
                     "temperatures): keep the plan nearer the data with --max-extrapolation")
        raise NumericalError(f"IPOPT failed from every start: {', '.join(statuses)}{hint}")
    return best


def paper_objective(egg_mass_mg: np.ndarray, schedule: Schedule,
                    weights: ObjectiveWeights = ObjectiveWeights()) -> np.ndarray:
    """The paper objective for egg-mass trajectories (..., n_days + 1) under a schedule:
    ``-S m_e(t_N) + sum_{k=0}^{N-1} [-Q m_e(t_k) + R11 (T_k - T_amb)^2 + R22 tau_k^2]``."""
    return OCPSettings(weights=weights).objectives(schedule, egg_mass_mg)
