"""Bayesian calibration with PyMC: posterior draws of model parameters from census data.

The likelihood runs the model for every experiment through one PyTensor Op wrapping the CasADi
census predictor (:class:`bsf_robust.fit.CensusPredictor`); its gradient is CasADi's exact
vector-Jacobian product, compiled to C. The observation model matches SPEC section 3: flies
alive on day d are Binomial survivors of those counted on the previous observed day, with the
model's survival ratio; daily egg-mass increments carry multiplicative (lognormal) noise with
an estimated scale. Missing cells are skipped.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import arviz as az
import casadi as ca
import numpy as np
import pymc as pm
import pytensor.tensor as pt
from pytensor.graph.basic import Apply
from pytensor.graph.op import Op

from .compiled import PortableFunction
from .data import CensusData
from .errors import InputError, NumericalError
from .fit import CensusPredictor, observation_pairs
from .model import (
    DYNAMIC_PARAMETER_NAMES,
    LOGAN_CURVES,
    STATE_INDEX,
    TEMPERATURE_BOUNDS_C,
    THETA_INDEX,
)
from .parameters import ParameterSet, paper_parameters

#: Extra parameters with ``curves=True``: Logan-10 alpha and p of each curve, light a1, a2.
CURVE_PARAMETER_NAMES: tuple[str, ...] = (
    *(f"{f}_{c}" for c in LOGAN_CURVES for f in ("alpha", "p")), "a1", "a2")
EGG_SIGMA_NAME = "egg_sigma_log"


class CasadiPredictOp(Op):
    """PyTensor Op: parameter vector -> stacked census predictions, gradient by CasADi VJP.

    Pickles as two :class:`PortableFunction` (compiled shared objects), so sampler worker
    processes reload them rather than rebuild or recompile.
    """

    __props__ = ("predict", "vjp")

    def __init__(self, predict: PortableFunction, vjp: PortableFunction):
        self.predict = predict
        self.vjp = vjp
        self._predict_fn = predict.load()
        self._vjp_op = _CasadiVJPOp(vjp)

    def make_node(self, values):
        values = pt.as_tensor_variable(values, dtype="float64")
        return Apply(self, [values], [pt.dvector()])

    def perform(self, node, inputs, outputs):
        outputs[0][0] = np.asarray(self._predict_fn(inputs[0]), dtype=float).ravel()

    def grad(self, inputs, output_grads):
        return [self._vjp_op(inputs[0], output_grads[0])]

    def __getstate__(self):
        return {"predict": self.predict, "vjp": self.vjp}

    def __setstate__(self, state):
        self.__init__(state["predict"], state["vjp"])


class _CasadiVJPOp(Op):
    """``(values, cotangent) -> J(values)^T cotangent`` by CasADi reverse mode."""

    __props__ = ("vjp",)

    def __init__(self, vjp: PortableFunction):
        self.vjp = vjp
        self._fn = vjp.load()

    def make_node(self, values, cotangent):
        return Apply(self, [pt.as_tensor_variable(values), pt.as_tensor_variable(cotangent)],
                     [pt.dvector()])

    def perform(self, node, inputs, outputs):
        outputs[0][0] = np.asarray(self._fn(inputs[0], inputs[1]), dtype=float).ravel()

    def __getstate__(self):
        return {"vjp": self.vjp}

    def __setstate__(self, state):
        self.__init__(state["vjp"])


@dataclass(frozen=True)
class CalibrationSettings:
    """What to calibrate and how (defaults: SPEC section 4 / the Bayesian issue)."""

    names: tuple[str, ...] = DYNAMIC_PARAMETER_NAMES
    prior_sigma_log: float = 0.3
    curves: bool = False  # add Logan alpha/p and light a1/a2 (with the positivity guard)
    draws: int = 1000
    tune: int = 1000
    chains: int = 4
    cores: int = 2
    seed: int = 0
    target_accept: float = 0.9
    init: str = "jitter+adapt_full"  # dense mass matrix: the posterior is correlated

    def parameter_names(self) -> tuple[str, ...]:
        return self.names + (CURVE_PARAMETER_NAMES if self.curves else ())


@dataclass
class Calibration:
    """A PyMC model of a census file, ready to sample."""

    census: CensusData
    settings: CalibrationSettings
    base: ParameterSet
    model: pm.Model = field(init=False)
    op: CasadiPredictOp = field(init=False)
    predictor: CensusPredictor = field(init=False)

    def __post_init__(self):
        names = self.settings.parameter_names()
        unknown = [n for n in self.settings.names if n not in DYNAMIC_PARAMETER_NAMES]
        if unknown:
            raise InputError(f"unknown dynamic parameter(s): {', '.join(unknown)}")
        if self.settings.prior_sigma_log <= 0:
            raise InputError("the prior sigma_log must be positive")
        self.predictor = CensusPredictor(self.census, names, self.base)
        values = self.predictor.values
        prediction = self.predictor.predict(values)
        cotangent = ca.MX.sym("cotangent", prediction.size1())
        predict = ca.Function("census_predict", [values], [prediction])
        vjp = ca.Function("census_vjp", [values, cotangent],
                          [ca.jtimes(prediction, values, cotangent, True)])
        self.op = CasadiPredictOp(PortableFunction.of(predict), PortableFunction.of(vjp))
        self.model = self._build(names)

    def nominal(self, name: str) -> float:
        """Prior centre of a parameter: its value in the base set."""
        return float(self.base.theta()[THETA_INDEX[name]])

    def _build(self, names: Sequence[str]) -> pm.Model:
        sigma = self.settings.prior_sigma_log
        pairs = observation_pairs(self.census)
        with pm.Model() as model:
            rvs = []
            for name in names:
                centre = self.nominal(name)
                if centre > 0:
                    rvs.append(pm.LogNormal(name, mu=math.log(centre), sigma=sigma))
                else:  # Logan p is negative: normal with the same relative spread
                    rvs.append(pm.Normal(name, mu=centre, sigma=sigma * abs(centre)))
            egg_sigma = pm.HalfNormal(EGG_SIGMA_NAME, sigma=0.5)
            values = pt.stack(rvs)
            levels = self.op(values)
            if self.settings.curves:
                pm.Potential("logan_positive", _logan_guard(rvs, names, self.base))
            prev, now = levels[pairs.count_prev], levels[pairs.count_now]
            survival = pt.clip(now / prev, 1e-12, 1 - 1e-12)
            pm.Binomial("survivors", n=pairs.count_n, p=survival, observed=pairs.count_obs)
            model_inc = levels[pairs.egg_now] - levels[pairs.egg_prev]
            pm.Normal("egg_log_increment", mu=pt.log(pt.maximum(model_inc, 0) + pairs.egg_offset),
                      sigma=egg_sigma, observed=pairs.egg_obs)
        return model

    def sample(self, progressbar: bool = True) -> az.InferenceData:
        """NUTS draws, then posterior predictive draws; same seed, same numbers."""
        s = self.settings
        self.check_start()
        with self.model:
            idata = pm.sample(draws=s.draws, tune=s.tune, chains=s.chains,
                              cores=min(s.cores, s.chains), random_seed=s.seed,
                              target_accept=s.target_accept, progressbar=progressbar,
                              init=s.init,
                              compute_convergence_checks=False)
            pm.sample_posterior_predictive(idata, random_seed=s.seed + 1, extend_inferencedata=True,
                                           progressbar=False)
        return idata

    def check_start(self) -> None:
        """Fail early, naming the experiment, if the likelihood is not finite at the prior
        centre (e.g. counts the model cannot produce)."""
        point = self.model.initial_point()
        logps = self.model.point_logps(point)
        bad = [k for k, v in logps.items() if not np.isfinite(v)]
        if not bad:
            return
        pairs = observation_pairs(self.census)
        levels = np.asarray(self.predictor.predict([self.nominal(n) for n in
                                                    self.settings.parameter_names()])).ravel()
        culprit = pairs.first_impossible(levels)
        raise NumericalError(f"the likelihood is not finite at the prior centre ({', '.join(bad)})"
                             + (f"; first impossible observation: {culprit}" if culprit else ""))


def _logan_guard(rvs, names: Sequence[str], base: ParameterSet):
    """0 where every Logan-10 denominator is positive on [15, 40] C, -inf elsewhere."""
    temp = np.linspace(*TEMPERATURE_BOUNDS_C, 101)
    by_name = dict(zip(names, rvs, strict=True))
    penalties = []
    for c in LOGAN_CURVES:
        curve = base.curve(c)
        p = by_name.get(f"p_{c}", curve.p)
        den = (1 + curve.k_L * pt.exp(-p * (temp - curve.T_R))
               + np.exp(-(curve.T_let - temp) / curve.dT))
        penalties.append(pt.switch(pt.all(den > 0), 0.0, -np.inf))
    return pt.sum(penalties)


@dataclass(frozen=True)
class Diagnostics:
    """Convergence checks of a posterior (R-hat, bulk ESS, divergences)."""

    max_r_hat: float
    min_ess_bulk: float
    divergences: int
    sampling_seconds: float
    warnings: tuple[str, ...]

    def to_dict(self) -> dict:
        return self.__dict__ | {"warnings": list(self.warnings)}


def diagnose(idata: az.InferenceData, names: Sequence[str], seconds: float,
             r_hat_max: float = 1.01, ess_min: float = 400) -> tuple[Diagnostics, object]:
    """ArviZ summary plus the warnings a user must see."""
    summary = az.summary(idata, var_names=[*names, EGG_SIGMA_NAME], round_to="none")
    divergences = int(idata.sample_stats["diverging"].sum())
    notes = []
    high = summary.index[summary["r_hat"] > r_hat_max].tolist()
    if high:
        notes.append(f"R-hat > {r_hat_max} for {', '.join(high)}: chains disagree; sample longer")
    low = summary.index[summary["ess_bulk"] < ess_min].tolist()
    if low:
        notes.append(f"bulk ESS < {ess_min:g} for {', '.join(low)}: too few effective draws")
    if divergences:
        notes.append(f"{divergences} divergent transitions: the posterior has regions NUTS "
                     "cannot follow (raise --target-accept or reparameterise)")
    return Diagnostics(float(summary["r_hat"].max()), float(summary["ess_bulk"].min()),
                       divergences, seconds, tuple(notes)), summary


def calibrate(census: CensusData, settings: CalibrationSettings = CalibrationSettings(),
              base: ParameterSet | None = None, progressbar: bool = True
              ) -> tuple[az.InferenceData, Diagnostics, object, Calibration]:
    """Build the model, sample, and diagnose. Returns (idata, diagnostics, summary, model)."""
    cal = Calibration(census, settings, base or paper_parameters())
    start = time.perf_counter()
    try:
        idata = cal.sample(progressbar=progressbar)
    except pm.exceptions.SamplingError as err:
        raise NumericalError(f"sampling failed: {str(err).splitlines()[0]}") from None
    seconds = time.perf_counter() - start
    diag, summary = diagnose(idata, settings.parameter_names(), seconds)
    for note in diag.warnings:
        print(f"warning: {note}", file=sys.stderr)
    return idata, diag, summary, cal


def predictive_bands(cal: Calibration, draws, n_draws: int = 200, seed: int = 0,
                     quantiles=(0.05, 0.5, 0.95)) -> list[np.ndarray]:
    """Model trajectories of a random subset of draws per experiment, as quantile bands.

    Returns, per experiment, (len(quantiles), n_days + 1, 3) of females_alive, males_alive and
    egg_mass_mg.
    """
    from .simulate import BatchSimulator, live_flies

    rng = np.random.default_rng(seed)
    index = rng.choice(len(draws), size=min(n_draws, len(draws)), replace=False)
    bands = []
    for exp in cal.census:
        states = BatchSimulator(exp.n_days).run(draws.theta(cal.base, exp.cage, index),
                                                exp.schedule)
        outputs = np.stack([*live_flies(states), states[:, :, STATE_INDEX["egg_mass_mg"]]],
                           axis=-1)
        bands.append(np.quantile(outputs, quantiles, axis=0))
    return bands
