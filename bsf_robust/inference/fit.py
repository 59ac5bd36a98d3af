"""Least-squares identification (the paper's ``lsqcurvefit`` step) with exact CasADi Jacobians.

* :func:`fit_census`: a chosen subset of parameters (default the 12 of Table III) fitted to a
  census file, in log-scaled variables with bounds and multistart.
* :func:`fit_logan_curve` / :func:`fit_light_curve`: Logan-10 (Eqs. 1-2) and light (Eq. 3)
  curves fitted to response data, with the Logan positivity guard of SPEC section 2.
"""

from __future__ import annotations

import csv
import io
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields, replace
from functools import cached_property
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.optimize import least_squares

from ..core.errors import InputError, NumericalError
from ..core.io import read_text
from ..core.parallel import SERIAL, Execution, run_units
from ..model.census import CensusData
from ..model.equations import (
    DYNAMIC_PARAMETER_NAMES,
    LIGHT_DOMAIN_H,
    TEMPERATURE_BOUNDS_C,
    THETA_INDEX,
    light_factor,
    logan10,
)
from ..model.observation import ObservationPairs, measure
from ..model.parameters import LightCurve, LoganCurve, ParameterSet, paper_parameters
from ..model.simulate import day_step, horizon_function

#: Log-scale bounds of a fitted parameter around its initial value: a factor of 10 either way.
LOG_BOUND = math.log(10.0)


class CensusPredictor:
    """Model predictions of every census observation as one CasADi function of parameters.

    ``levels[e]`` is experiment e's symbolic (n_days + 1, 3) matrix of females_alive,
    males_alive and egg_mass_mg as functions of ``values`` (the parameters named in ``names``;
    all others stay at ``base``'s). ``predict(values)`` evaluates all of them stacked.
    """

    def __init__(self, census: CensusData, names: Sequence[str], base: ParameterSet):
        unknown = [n for n in names if n not in THETA_INDEX]
        if unknown:
            raise InputError(f"unknown parameter(s) to fit: {', '.join(unknown)}")
        self.names = tuple(names)
        self.census = census
        self.values = ca.MX.sym("values", len(self.names))
        step = day_step()
        horizons: dict[int, ca.Function] = {}
        self.levels: list[ca.MX] = []
        for exp in census:
            theta = [ca.MX(v) for v in base.theta(exp.cage)]
            for j, name in enumerate(self.names):
                theta[THETA_INDEX[name]] = self.values[j]
            if exp.n_days not in horizons:
                horizons[exp.n_days] = horizon_function(step, exp.n_days)
            states = horizons[exp.n_days](exp.schedule.controls(), ca.vertcat(*theta))
            self.levels.append(measure(states).T)
        self.predict = ca.Function("predict", [self.values],
                                   [ca.vertcat(*[ca.vec(b.T) for b in self.levels])])

    def split(self, stacked: np.ndarray) -> list[np.ndarray]:
        """Stacked prediction -> one (n_days + 1, 3) array per experiment."""
        out, start = [], 0
        for exp in self.census:
            n = exp.n_days + 1
            out.append(np.asarray(stacked[start:start + 3 * n]).reshape(n, 3))
            start += 3 * n
        return out

    def residuals(self, egg_sigma_log: ca.MX) -> tuple[ca.MX, np.ndarray]:
        """Conditional residuals of :meth:`ObservationPairs.residuals` at ``values``."""
        return ObservationPairs.of(self.census).residuals(self.predict(self.values),
                                                          egg_sigma_log)


@dataclass(frozen=True)
class ExperimentFit:
    """Goodness of fit of one experiment, in the data's units (as the paper reports)."""

    name: str
    rmse_females: float
    rmse_males: float
    rmse_egg_mass_mg: float


@dataclass(frozen=True)
class CensusFit:
    """Result of :func:`fit_census`."""

    names: tuple[str, ...]
    initial: np.ndarray
    estimates: np.ndarray
    standard_errors: np.ndarray  # delta method on the log-space Gauss-Newton covariance
    correlation: np.ndarray
    cost: float
    start_costs: tuple[float, ...]
    experiments: tuple[ExperimentFit, ...]
    predictions: list[np.ndarray] = field(repr=False)
    egg_sigma_log: float  # estimated log-scale noise of daily egg increments
    count_dispersion: float  # mean squared Pearson residual of counts (1 = Binomial)
    runtime_s: float
    message: str

    def estimate(self, name: str) -> float:
        return float(self.estimates[self.names.index(name)])

    def parameters(self, base: ParameterSet) -> ParameterSet:
        """``base`` with the fitted dynamic parameters replaced."""
        return base.with_dynamic(**{n: float(v) for n, v in zip(self.names, self.estimates,
                                                                  strict=True)})

    def to_dict(self) -> dict:
        return {
            "parameters": {n: {"initial": float(i), "estimate": float(e),
                               "standard_error": float(s), "relative_se": float(s / e)}
                           for n, i, e, s in zip(self.names, self.initial, self.estimates,
                                                 self.standard_errors, strict=True)},
            "cost": self.cost,
            "start_costs": list(self.start_costs),
            "egg_sigma_log": self.egg_sigma_log,
            "count_dispersion": self.count_dispersion,
            "experiments": [e.__dict__ for e in self.experiments],
            "correlation": self.correlation.round(4).tolist(),
            "runtime_s": self.runtime_s,
            "message": self.message,
        }


@dataclass(frozen=True, eq=False)
class LeastSquares:
    """The census least-squares problem in ``z = log(value / initial)``: picklable, its
    CasADi functions built on first use in each process (multistarts are independent units
    of :func:`bsf_robust.core.parallel.run_units`)."""

    census: CensusData
    names: tuple[str, ...]
    base: ParameterSet

    @cached_property
    def initial(self) -> np.ndarray:
        """The base values of the fitted parameters (computed once: every residual and
        Jacobian evaluation scales by them)."""
        return np.array([self.base.dynamic()[n] for n in self.names])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return (-LOG_BOUND * np.ones(len(self.names)), LOG_BOUND * np.ones(len(self.names)))

    @cached_property
    def _functions(self):
        predictor = CensusPredictor(self.census, self.names, self.base)
        sigma = ca.MX.sym("egg_sigma_log")
        expr, is_egg = predictor.residuals(sigma)
        residuals = ca.Function("residuals", [predictor.values, sigma], [expr])
        jacobian = ca.Function("residuals_jac", [predictor.values, sigma],
                               [ca.jacobian(expr, predictor.values)])
        return predictor, is_egg, residuals, jacobian

    @property
    def predictor(self) -> CensusPredictor:
        return self._functions[0]

    @property
    def is_egg(self) -> np.ndarray:
        return self._functions[1]

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_functions"}

    def __setstate__(self, state):
        self.__dict__.update(state)

    def residuals(self, z: np.ndarray, egg_sigma: float) -> np.ndarray:
        return np.array(self._functions[2](self.initial * np.exp(z), egg_sigma),
                        dtype=float).ravel()

    def jacobian(self, z: np.ndarray, egg_sigma: float) -> np.ndarray:
        """d residuals / d z (exact, CasADi)."""
        values = self.initial * np.exp(z)
        return np.array(self._functions[3](values, egg_sigma), dtype=float) * values[None, :]

    def solve(self, z0: np.ndarray, egg_sigma: float):
        """scipy's trust-region least squares from ``z0``, with the exact Jacobian."""
        return least_squares(self.residuals, z0, jac=self.jacobian, bounds=self.bounds,
                             args=(egg_sigma,), method="trf", xtol=1e-10, ftol=1e-10,
                             gtol=1e-10, max_nfev=200)


def fit_start(problem: LeastSquares, z0: np.ndarray, egg_sigma: float) -> dict:
    """One multistart: the solution's ``x``, cost and evaluations."""
    result = problem.solve(z0, egg_sigma)
    return {"x": result.x.tolist(), "cost": float(result.cost), "nfev": int(result.nfev)}


def fit_census(census: CensusData, names: Sequence[str] = DYNAMIC_PARAMETER_NAMES,
               base: ParameterSet | None = None, starts: int = 4, seed: int = 0,
               start_spread: float = 0.5,
               progress: Callable[[str], None] | None = None,
               execution: Execution = SERIAL) -> CensusFit:
    """Least-squares fit of ``names`` to a census file (SPEC section 3, paper section IV-A).

    Variables are ``z = log(value / initial)``, bounded to a factor of 10 around ``base``, with
    the exact Jacobian from CasADi. Residuals are the conditional ones of
    :meth:`ObservationPairs.residuals`; the egg noise scale is estimated from the
    residuals and the fit repeated once with it. Start 0 is ``base`` itself, further starts are
    lognormal around it (``seed``); the best is kept. The starts are independent units
    (``execution``: serial, local processes or Dask).
    """
    base = base or paper_parameters()
    bad = [n for n in names if n not in DYNAMIC_PARAMETER_NAMES]
    if bad:
        raise InputError(f"only the dynamic parameters ({', '.join(DYNAMIC_PARAMETER_NAMES)}) "
                         f"can be fitted to census data, not {', '.join(bad)}")
    clock = time.perf_counter()
    problem = LeastSquares(census, tuple(names), base)
    if np.any(problem.initial <= 0):
        raise InputError("initial values of fitted parameters must be positive (log scaling)")
    rng = np.random.default_rng(seed)
    candidates = [np.zeros(len(names))] + [
        np.clip(start_spread * rng.standard_normal(len(names)), *problem.bounds) * 0.999
        for _ in range(max(starts, 1) - 1)]
    egg_sigma = 0.1
    units = [(f"start_{k:03d}", (problem, z0, egg_sigma)) for k, z0 in enumerate(candidates)]
    done = run_units(fit_start, units, execution, progress=progress)
    start_costs = [done[key]["cost"] for key, _ in units]
    if progress:
        progress("start costs: " + ", ".join(f"{c:.6g}" for c in start_costs))
    x = np.array(min(done.values(), key=lambda r: r["cost"])["x"])
    if not np.all(np.isfinite(x)):
        raise NumericalError("least squares did not return finite estimates")
    predictor, is_egg, p0 = problem.predictor, problem.is_egg, problem.initial
    # Re-weight with the egg noise the residuals show, then polish from the best start.
    egg_sigma *= float(np.sqrt(np.mean(problem.residuals(x, egg_sigma)[is_egg] ** 2)))
    best = problem.solve(x, egg_sigma)
    values = p0 * np.exp(best.x)
    jac = problem.jacobian(best.x, egg_sigma)
    dispersion = float(np.mean(best.fun[~is_egg] ** 2))  # 1 if the Binomial model holds
    weights = np.where(is_egg, 1.0, 1.0 / np.sqrt(max(dispersion, 1e-12)))
    jac_w = weights[:, None] * jac
    cov_z = np.linalg.pinv(jac_w.T @ jac_w)
    se_z = np.sqrt(np.clip(np.diag(cov_z), 0, None))
    corr = cov_z / np.outer(se_z, se_z).clip(min=1e-300)
    predictions = predictor.split(np.array(predictor.predict(values), dtype=float).ravel())
    experiments = tuple(_goodness(exp, pred) for exp, pred in zip(census, predictions,
                                                                   strict=True))
    return CensusFit(tuple(names), p0, values, values * se_z, corr, float(best.cost),
                     tuple(start_costs), experiments, predictions, egg_sigma, dispersion,
                     time.perf_counter() - clock, str(best.message))


def _goodness(exp, prediction: np.ndarray) -> ExperimentFit:
    def rmse(obs, pred):
        ok = np.isfinite(obs)
        return float(np.sqrt(np.mean((obs[ok] - pred[ok]) ** 2))) if ok.any() else math.nan

    return ExperimentFit(exp.name, rmse(exp.females_alive, prediction[:, 0]),
                         rmse(exp.males_alive, prediction[:, 1]),
                         rmse(exp.egg_mass_mg, prediction[:, 2]))


# -- response curves -------------------------------------------------------------------------


@dataclass(frozen=True)
class ResponseData:
    """Response-curve data: temperature_c or light_h against a measured response."""

    variable: str  # "temperature_c" or "light_h"
    x: np.ndarray
    response: np.ndarray
    source: str | None = None

    @classmethod
    def load(cls, path: str | Path) -> ResponseData:
        path = Path(path)
        rows = list(csv.reader(io.StringIO(read_text(path))))
        rows = [r for r in rows if r and not r[0].lstrip().startswith("#")]
        header = tuple(h.strip() for h in rows[0]) if rows else ()
        if header not in (("temperature_c", "response"), ("light_h", "response")):
            raise InputError("header must be temperature_c,response or light_h,response",
                             str(path), 1)
        lo, hi = TEMPERATURE_BOUNDS_C if header[0] == "temperature_c" else LIGHT_DOMAIN_H
        x, y = [], []
        for line, row in enumerate(rows[1:], start=2):
            if len(row) != 2:
                raise InputError(f"{len(row)} cells, expected 2", str(path), line)
            for column, text in zip(header, row, strict=True):
                try:
                    value = float(text)
                except ValueError:
                    raise InputError(f"'{text.strip()}' is not a number", str(path), line,
                                     column) from None
                if not math.isfinite(value):
                    raise InputError(f"'{text.strip()}' is not finite", str(path), line, column)
            if not lo <= float(row[0]) <= hi:
                raise InputError(f"{float(row[0]):g} is outside [{lo:g}, {hi:g}]", str(path),
                                 line, header[0])
            x.append(float(row[0]))
            y.append(float(row[1]))
        if len(x) < 3:
            raise InputError("at least 3 data rows are needed", str(path), len(rows) + 1)
        return cls(header[0], np.array(x), np.array(y), str(path))


@dataclass(frozen=True)
class CurveFit:
    """Result of a response-curve fit: the fitted curve and approximate standard errors."""

    curve: LoganCurve | LightCurve
    free: tuple[str, ...]
    standard_errors: dict[str, float]
    rmse: float
    data: ResponseData = field(repr=False)

    def to_dict(self) -> dict:
        return {"curve": type(self.curve).__name__,
                "values": {f.name: getattr(self.curve, f.name) for f in fields(self.curve)},
                "free": list(self.free), "standard_errors": self.standard_errors,
                "rmse": self.rmse}


def fit_logan_curve(data: ResponseData, initial: LoganCurve,
                    free: Sequence[str] = ("alpha", "k_L", "p")) -> CurveFit:
    """Fit Logan-10 (Eqs. 1-2) to temperature response data.

    Only ``free`` parameters move (the paper's T_let, T_R and dT are round, fixed numbers).
    A step that makes the denominator non-positive anywhere on [15, 40] C is rejected (its
    residuals are made huge), and the final curve is checked the same way.
    """
    if data.variable != "temperature_c":
        raise InputError("a Logan-10 fit needs temperature_c,response data", data.source)
    names = [f.name for f in fields(LoganCurve)]
    sym = ca.SX.sym("q", len(free))
    temp = ca.SX.sym("T")
    args = {n: ca.SX(getattr(initial, n)) for n in names}
    for j, name in enumerate(free):
        args[name] = sym[j]
    expr = logan10(temp, *(args[n] for n in names))
    curve_fn = ca.Function("logan", [temp, sym], [expr])
    jac_fn = ca.Function("logan_jac", [temp, sym], [ca.jacobian(expr, sym)])
    curve_map, jac_map = curve_fn.map(data.x.size), jac_fn.map(data.x.size)
    base = np.array([getattr(initial, n) for n in free])

    def as_curve(q):
        return replace(initial, **dict(zip(free, map(float, q), strict=True)))

    def guarded(q):
        return as_curve(q).min_denominator() > 0

    def residuals(q):
        if not guarded(q):
            return np.full(data.x.size, 1e6)
        return np.array(curve_map(data.x[None, :], q), dtype=float).ravel() - data.response

    def jacobian(q):
        return np.array(jac_map(data.x[None, :], q), dtype=float).reshape(data.x.size, len(free))

    return _finish_curve_fit(residuals, jacobian, base, free, as_curve, guarded, data)


def fit_light_curve(data: ResponseData, initial: LightCurve) -> CurveFit:
    """Fit ``r_L(tau) = a1 (1 - exp(-a2 tau))`` (Eq. 3) to light response data, a1, a2 > 0."""
    if data.variable != "light_h":
        raise InputError("a light-curve fit needs light_h,response data", data.source)
    q = ca.SX.sym("q", 2)
    tau = ca.SX.sym("tau")
    expr = light_factor(tau, q[0], q[1])
    curve_map = ca.Function("light", [tau, q], [expr]).map(data.x.size)
    jac_map = ca.Function("light_jac", [tau, q], [ca.jacobian(expr, q)]).map(data.x.size)

    def residuals(p):
        return np.array(curve_map(data.x[None, :], p), dtype=float).ravel() - data.response

    def jacobian(p):
        return np.array(jac_map(data.x[None, :], p), dtype=float).reshape(data.x.size, 2)

    return _finish_curve_fit(residuals, jacobian, np.array([initial.a1, initial.a2]),
                             ("a1", "a2"), lambda p: LightCurve(*map(float, p)),
                             lambda p: bool(np.all(p > 0)), data, lower=1e-9)


def _finish_curve_fit(residuals, jacobian, start, free, as_curve, guarded, data,
                      lower: float = -np.inf) -> CurveFit:
    if not guarded(start):
        raise InputError("the initial curve fails the positivity guard", data.source)
    result = least_squares(residuals, start, jac=jacobian, bounds=(lower, np.inf),
                           method="trf", xtol=1e-12, ftol=1e-12, gtol=1e-12, max_nfev=500)
    if not guarded(result.x):
        raise NumericalError("the fitted curve is not positive on the model's domain")
    res = residuals(result.x)
    jac = jacobian(result.x)
    dof = max(data.x.size - len(free), 1)
    cov = (res @ res / dof) * np.linalg.pinv(jac.T @ jac)
    se = {n: float(math.sqrt(max(cov[i, i], 0.0))) for i, n in enumerate(free)}
    return CurveFit(as_curve(result.x), tuple(free), se, float(np.sqrt(np.mean(res ** 2))), data)
