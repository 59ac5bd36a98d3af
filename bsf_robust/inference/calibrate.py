"""Bayesian calibration with PyMC: posterior draws of model parameters from census data.

The likelihood runs the model for every experiment through one PyTensor Op over
:class:`CensusModel`; its gradient is CasADi's exact vector-Jacobian product. Both are
compiled to C once per machine, with each experiment's climate and start counts as inputs.
The likelihood is the observation model of :mod:`bsf_robust.model.observation` (SPEC section 3):
flies alive on day d are Binomial (or, with ``--likelihood beta-binomial``, beta-binomial)
survivors of those counted on the previous observed day, with the model's survival ratio;
daily egg-mass increments carry multiplicative (lognormal) noise with an estimated scale.
Missing cells are skipped.
"""

from __future__ import annotations

import math
import sys
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import cached_property, lru_cache

import arviz as az
import casadi as ca
import numpy as np
import pymc as pm
import pytensor.tensor as pt
from pymc.blocking import DictToArrayBijection, RaveledVars
from pymc.distributions.transforms import LogExpM1
from pytensor.gradient import DisconnectedType
from pytensor.graph.basic import Apply
from pytensor.graph.op import Op

from ..core.errors import InputError, NumericalError
from ..model.census import CensusData
from ..model.compiled import PortableFunction
from ..model.equations import (
    GUARD_TEMPERATURES_C,
    LOGAN_CURVES,
    LOGAN_FIELDS,
    N_THETA,
    THETA_INDEX,
    logan10,
    logan10_draws,
    logan_denominator,
    logan_t_let_max,
)
from ..model.observation import (
    OBSERVED_COLUMNS,
    ObservationNoise,
    ObservationPairs,
    cell_quantiles,
    measure,
)
from ..model.parameters import ParameterSet, paper_parameters
from ..model.simulate import BatchSimulator, day_step, horizon_function
from .posterior import ParameterDraws, noise_draws
from .priors import (
    CAGE_COORDINATE_NAMES,
    CAGE_EFFECT_NAME,
    CAGE_EFFECT_ON,
    CAGE_SD_NAME,
    DEATH_DISPERSION_NAME,
    EGG_SIGMA_NAME,
    LIMB_NAMES,
    LIMB_PRIORS,
    CalibrationSettings,
)


@lru_cache(maxsize=16)
def experiment_functions(n_days: int, names: tuple[str, ...]) -> tuple[PortableFunction, ...]:
    """What one experiment's census records as a function of the calibrated values, and its
    vector-Jacobian product, compiled to C once per machine.

    ``levels(values, theta, U)``: the 3 observed columns for days 0..n_days, stacked day-major,
    with ``values`` (the parameters ``names``) written into the experiment's parameter vector
    ``theta`` (its feed and start counts) and its climate ``U`` (2 x n_days) as inputs, so a
    new census file compiles nothing. ``vjp(values, theta, U, cotangent)``: the gradient by
    CasADi's reverse mode.
    """
    values = ca.MX.sym("values", len(names))
    theta = ca.MX.sym("theta", N_THETA)
    controls = ca.MX.sym("U", 2, n_days)
    index = {THETA_INDEX[n]: j for j, n in enumerate(names)}
    full = ca.vertcat(*[values[index[i]] if i in index else theta[i] for i in range(N_THETA)])
    levels = ca.vec(measure(horizon_function(day_step(), n_days)(controls, full)))
    cotangent = ca.MX.sym("cotangent", levels.size1())
    inputs, labels = [values, theta, controls], ["values", "theta", "U"]
    predict = ca.Function(f"census_levels_{n_days}d", inputs, [levels], labels, ["levels"])
    vjp = ca.Function(f"census_vjp_{n_days}d", [*inputs, cotangent],
                      [ca.jtimes(levels, values, cotangent, True)], [*labels, "cotangent"],
                      ["grad"])
    return PortableFunction.of(predict), PortableFunction.of(vjp)


class CensusModel:
    """The stacked census measurements of every experiment (experiment-major, then day, then
    :data:`OBSERVED_COLUMNS`, as :class:`ObservationPairs` indexes them) from per-experiment
    values, through :func:`experiment_functions` mapped over the experiments of equal length.

    What the experiments are (their parameter vectors ``theta``, feed and start counts, and
    their ``climate``, 2 x the days of all experiments) are inputs beside the values, by
    default the census's own (:meth:`inputs`): a census of the same lengths with other
    climates or cages (the design step's candidates) needs no new model.

    Pickles as the paths of the compiled functions plus the census's numbers, so sampler
    worker processes reload rather than rebuild or recompile.
    """

    def __init__(self, census: CensusData, names: Sequence[str], base: ParameterSet):
        self.names = tuple(names)
        self.base = base
        self.n_days = [exp.n_days for exp in census]
        self.offsets = np.cumsum([0] + [3 * (n + 1) for n in self.n_days])
        self.days_offsets = np.cumsum([0, *self.n_days])
        self.theta, self.climate = self.inputs(census)
        self._load()

    def inputs(self, census: CensusData) -> tuple[np.ndarray, np.ndarray]:
        """``theta`` (experiments x N_THETA: the base set at each cage) and ``climate``
        (2 x all days, experiment after experiment) of a census of this model's lengths."""
        if [exp.n_days for exp in census] != self.n_days:
            raise InputError(f"a census of other experiment lengths "
                             f"({[exp.n_days for exp in census]}; the model's {self.n_days})",
                             census.source)
        return (np.stack([self.base.theta(exp.cage) for exp in census]),
                np.hstack([exp.schedule.controls() for exp in census]))

    def _load(self) -> None:
        self._groups = []
        for n in sorted(set(self.n_days)):
            rows = [e for e, m in enumerate(self.n_days) if m == n]
            predict, vjp = (f.load().map(len(rows)) for f in
                            experiment_functions(n, self.names))
            columns = np.concatenate([np.arange(self.days_offsets[e], self.days_offsets[e + 1])
                                      for e in rows])
            self._groups.append((rows, predict, vjp, columns))

    def __getstate__(self):
        return {k: v for k, v in self.__dict__.items() if k != "_groups"}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._load()

    @property
    def size(self) -> int:
        return int(self.offsets[-1])

    def predict(self, values: np.ndarray, theta: np.ndarray | None = None,
                climate: np.ndarray | None = None) -> np.ndarray:
        """values: (experiments, len(names)) -> the stacked census measurements (of the
        census's own experiments unless ``theta`` and ``climate`` are given)."""
        theta = self.theta if theta is None else theta
        climate = self.climate if climate is None else climate
        out = np.empty(self.size)
        for rows, predict, _, columns in self._groups:
            levels = np.asarray(predict(values[rows].T, theta[rows].T, climate[:, columns]))
            for k, e in enumerate(rows):
                out[self.offsets[e]:self.offsets[e + 1]] = levels[:, k]
        return out

    def vjp(self, values: np.ndarray, cotangent: np.ndarray, theta: np.ndarray | None = None,
            climate: np.ndarray | None = None) -> np.ndarray:
        """Gradient of ``cotangent . predict(values, theta, climate)`` in ``values``."""
        theta = self.theta if theta is None else theta
        climate = self.climate if climate is None else climate
        out = np.empty_like(values)
        for rows, _, vjp, columns in self._groups:
            cot = np.stack([cotangent[self.offsets[e]:self.offsets[e + 1]] for e in rows], 1)
            out[rows] = np.asarray(vjp(values[rows].T, theta[rows].T, climate[:, columns],
                                       cot)).T
        return out


class CensusOp(Op):
    """PyTensor Op: per-experiment values (experiments x parameters) and the experiments'
    ``theta`` and ``climate`` (data, no gradient: :meth:`CensusModel.inputs`) -> stacked
    census measurements of :class:`CensusModel`; gradient by its compiled VJP."""

    __props__ = ("model",)

    def __init__(self, model: CensusModel):
        self.model = model

    def make_node(self, values, theta, climate):
        inputs = [pt.as_tensor_variable(v, dtype="float64") for v in (values, theta, climate)]
        return Apply(self, inputs, [pt.dvector()])

    def perform(self, node, inputs, outputs):
        outputs[0][0] = self.model.predict(*inputs)

    def connection_pattern(self, node):
        return [[True], [False], [False]]

    def grad(self, inputs, output_grads):
        values, theta, climate = inputs
        return [_CensusVJPOp(self.model)(values, output_grads[0], theta, climate),
                DisconnectedType()(), DisconnectedType()()]


class _CensusVJPOp(Op):
    __props__ = ("model",)

    def __init__(self, model: CensusModel):
        self.model = model

    def make_node(self, values, cotangent, theta, climate):
        return Apply(self, [pt.as_tensor_variable(v) for v in (values, cotangent, theta,
                                                              climate)], [pt.dmatrix()])

    def perform(self, node, inputs, outputs):
        outputs[0][0] = self.model.vjp(*inputs)


#: Where T_let's margin is measured from when the curve stays positive for any T_let (no
#: bound on 15-40 C, e.g. a shallow Logan p under ``curves=True``): above the adults'
#: critical thermal maxima of 45-51 C, i.e. no fall-off in the model's domain.
T_LET_CAP_C = 60.0

#: Damped gradient steps before L-BFGS in the Laplace step (each at most 0.1 per coordinate).
LAPLACE_DAMPED_STEPS = 200
#: Largest |d logp / dx| at which the Laplace step's optimum counts as a mode (the shipped
#: census ends at about 0.2; a failed search stays at about 1e4).
LAPLACE_GRADIENT_TOLERANCE = 10.0

#: Scale of the half-normal prior of the egg increments' log noise: weakly informative
#: (the shipped census has 0.1).
EGG_SIGMA_PRIOR = 0.5
#: Scale of the half-normal prior of the beta-binomial deaths' intra-cage correlation rho:
#: its median, 0.02, is 9 times the binomial variance for a day's deaths among 400 flies,
#: its 95th centile (0.06) 25 times; its mode is 0, the binomial.
DEATH_DISPERSION_PRIOR = 0.03
#: Half-normal scales of the noise and cage-spread variables besides cage_sd's (a setting).
_HALF_NORMAL_PRIORS = {EGG_SIGMA_NAME: EGG_SIGMA_PRIOR,
                       DEATH_DISPERSION_NAME: DEATH_DISPERSION_PRIOR}


class _Softplus(LogExpM1):
    """PyMC's inverse-softplus transform under a name without underscores: PyMC recovers a
    variable's name from its value variable's (``x_log_exp_m1__``) by the last underscores,
    and fails on this transform's own name when initial values are given by name."""

    name = "softplus"


_SOFTPLUS = _Softplus()

#: The data containers of the experiments' cages and climates in a model built with
#: ``shared=True`` (:meth:`Calibration.observe`), as :meth:`CensusModel.inputs` gives them.
SHARED_DESIGN = ("census_theta", "census_climate")


@dataclass
class Calibration:
    """A PyMC model of a census file, ready to sample."""

    census: CensusData
    settings: CalibrationSettings
    base: ParameterSet
    #: Observed numbers, the experiments' cages and climates as data containers, so
    #: :meth:`observe` swaps in another census of the same lengths and observed cells
    #: without a rebuild or a recompile (the design step's refits).
    shared: bool = False
    model: pm.Model = field(init=False)
    census_model: CensusModel = field(init=False)

    def __post_init__(self):
        names = self.settings.parameter_names()
        self.census_model = CensusModel(self.census, names, self.base)
        self.model = self._build(names)

    def nominal(self, name: str) -> float:
        """Prior centre of a parameter: its value in the base set."""
        return float(self.base.theta()[THETA_INDEX[name]])

    def prior(self, name: str) -> tuple[str, float, float]:
        """(family, mu, sigma) of a parameter's prior: lognormal around the base set for rate
        constants, :data:`LIMB_PRIORS` for the curve limbs (T_let: its margin below the
        positivity bound, lognormal), normal for negative values; half-normal for the noise
        scale, the deaths' dispersion and cage_sd."""
        if name == CAGE_SD_NAME:
            return "halfnormal", 0.0, self.settings.cage_sd_prior
        if name in _HALF_NORMAL_PRIORS:
            return "halfnormal", 0.0, _HALF_NORMAL_PRIORS[name]
        centre = self.nominal(name)
        limb = next((p for p in LIMB_PRIORS if p.name == name), None)
        if limb is not None and limb.family == "margin":
            curve = self.base.curve(name.removeprefix("T_let_"))
            # The same cap as the model's (_t_let): without a finite positivity bound the
            # margin is measured from 60 C, not from the 1e6 of "no bound".
            bound = min(logan_t_let_max(curve.k_L, curve.p, curve.T_R, curve.dT), T_LET_CAP_C)
            return "margin", math.log(bound - centre), limb.scale
        if limb is not None:
            return limb.family, math.log(centre), limb.scale
        sigma = self.settings.prior_sigma_log
        if centre > 0:
            return "lognormal", math.log(centre), sigma
        return "normal", centre, sigma * abs(centre)  # Logan p: the same relative spread

    def _build(self, names: Sequence[str]) -> pm.Model:
        s = self.settings
        pairs = ObservationPairs.of(self.census)
        experiments = [exp.name for exp in self.census]
        with pm.Model(coords={"experiment": experiments}) as model:
            theta, climate = self.census_model.theta, self.census_model.climate
            if self.shared:
                # The experiments' cages and climates as data too: the design's candidates
                # (one new cage of another schedule each) share one compiled model.
                theta, climate = (pm.Data(n, v) for n, v in zip(
                    SHARED_DESIGN, (theta, climate), strict=True))
            made = {}
            for name in sorted(names, key=lambda n: n.startswith("T_let_")):  # T_let last
                family, mu, sigma = self.prior(name)
                if family == "margin":
                    made[name] = self._t_let(name, mu, sigma, made)
                elif family == "lognormal":
                    made[name] = pm.LogNormal(name, mu=mu, sigma=sigma,
                                              **self._limb_transform(name))
                else:
                    made[name] = pm.Normal(name, mu=mu, sigma=sigma)
            rvs = [made[name] for name in names]
            egg_sigma = pm.HalfNormal(EGG_SIGMA_NAME, sigma=self.prior(EGG_SIGMA_NAME)[2])
            values = pt.tile(pt.stack(rvs)[None, :], (len(self.census), 1))
            if s.cage_effects:
                cage_sd = pm.HalfNormal(CAGE_SD_NAME, sigma=self.prior(CAGE_SD_NAME)[2])
                if s.cage_coordinates == "noncentred":
                    # The effects' scale and their shape sampled apart: no funnel when
                    # cage_sd is small and the data say little of each cage.
                    z = pm.Normal(CAGE_COORDINATE_NAMES["noncentred"], 0.0, 1.0,
                                  dims="experiment")
                    log_effect = cage_sd * z
                elif s.cage_coordinates == "centred":
                    # Centred: where each cage's eggs pin its effect, the non-centred z is
                    # log(effect) / cage_sd, a banana in (z, cage_sd).
                    log_effect = pm.Normal(CAGE_COORDINATE_NAMES["centred"], 0.0, cage_sd,
                                           dims="experiment")
                else:
                    # Aligned: what a cage's eggs pin is log(effect) plus the log egg curve
                    # at its temperatures. Above the data that curve bends with the limb, so
                    # in (log effect, T_let_egg) the pinned set is a narrow bent ridge; in
                    # (level, T_let_egg) it is a straight line. level ~ N(shift, cage_sd)
                    # and log effect = level - shift is the same prior (unit Jacobian).
                    shift = self._egg_level_shift(made, climate[0])
                    level = pm.Normal(CAGE_COORDINATE_NAMES["aligned"], shift, cage_sd,
                                      dims="experiment")
                    log_effect = level - shift
                effect = pm.Deterministic(CAGE_EFFECT_NAME, pt.exp(log_effect),
                                          dims="experiment")
                j = list(names).index(CAGE_EFFECT_ON)
                values = pt.set_subtensor(values[:, j], values[:, j] * effect)
            if not s.fixed_curves or s.curves:
                pm.Potential("logan_positive", _logan_guard(rvs, names, self.base))
            dispersion = (pm.HalfNormal(DEATH_DISPERSION_NAME,
                                        sigma=self.prior(DEATH_DISPERSION_NAME)[2])
                          if s.likelihood == "beta-binomial" else None)
            pairs.likelihood(CensusOp(self.census_model)(values, theta, climate), egg_sigma,
                             self.shared, dispersion)
        return model

    def _egg_level_shift(self, made: dict, temperature_c):
        """Per cage, how far the egg curve (Eq. 1, its sampled fields from ``made``) moves
        the cage's log egg output from the base set's: ``log sum_d r_egg(T_d)`` minus the
        same at the base curve, over the days of its schedule (``temperature_c``: all
        experiments' days one after another; Eq. 21 lays eggs at ``r_egg k_ovi`` per fertile
        female). Without sampled egg-curve fields, zeros."""
        fixed = self.base.curve("egg")
        offsets = self.census_model.days_offsets
        days = np.zeros((len(self.census), offsets[-1]))  # which days are whose
        for j in range(len(self.census)):
            days[j, offsets[j]:offsets[j + 1]] = 1.0

        def log_output(fields):
            # A sum of products, not pt.dot: PyTensor warns once per process where it
            # finds no BLAS to link a dot product to.
            rate = logan10(temperature_c, *fields, exp=pt.exp)
            return pt.log(pt.sum(days * rate[None, :], axis=1))

        return (log_output([made.get(f"{f}_egg", getattr(fixed, f)) for f in LOGAN_FIELDS])
                - log_output([getattr(fixed, f) for f in LOGAN_FIELDS]))

    def _t_let(self, name: str, mu: float, sigma: float, made: dict):
        """A curve's lethal temperature: the positivity bound given the curve's other fields
        (:func:`logan_t_let_max`, sampled or fixed) minus a lognormal margin. A hard guard
        inside the prior's support is a wall NUTS diverges at (with the paper's egg curve it
        stands at 40 + 1.5 dT); a prior truncated at the bound removes the wall but leaves its
        edge, where NUTS needed steps four times smaller than with the margin."""
        curve = name.removeprefix("T_let_")
        fixed = self.base.curve(curve)
        field = {f: made.get(f"{f}_{curve}", getattr(fixed, f)) for f in ("k_L", "p", "T_R", "dT")}
        upper = pt.minimum(logan_t_let_max(field["k_L"], field["p"], field["T_R"], field["dT"],
                                           exp=pt.exp, log=pt.log, minimum=pt.min),
                           T_LET_CAP_C)
        margin = pm.LogNormal(f"{name}_margin", mu=mu, sigma=sigma,
                              **self._limb_transform(name))
        return pm.Deterministic(name, upper - margin)

    def _limb_transform(self, name: str) -> dict:
        """The sampler's coordinate of a curve limb's margin or width (same prior): with
        ``limb_coordinates="softplus"`` the inverse softplus (``x = log(exp(v) - 1)``, linear
        in C above about 2 C). A cage above the data's temperatures pins the fall-off at its
        temperature, ``T_let - s dT`` for one s: a straight line in (margin, dT), so the
        likelihood's curvature is the same all along it; on the log scale the line bends
        and its curvature scales with the margin squared, which no fixed mass matrix follows
        (benchmarks/calibration_geometry.py)."""
        if name not in LIMB_NAMES or self.settings.limb_coordinates == "log":
            return {}
        return {"default_transform": _SOFTPLUS}

    def prior_draws(self, n: int, seed: int) -> dict[str, np.ndarray]:
        """``n`` draws of every sampled scalar (model parameters, noise scale, cage_sd) from
        the model's own prior, for prior-vs-posterior figures and tables. PyMC's prior
        sampling skips the guard Potential; the limbs' margins keep the egg and energy curves
        positive without it (only ``curves=True`` relies on the guard)."""
        names = [*self.settings.parameter_names(), *self.hyper_names()]
        with self.model, warnings.catch_warnings():
            warnings.filterwarnings("ignore", "The effect of Potentials")
            prior = pm.sample_prior_predictive(n, var_names=names, random_seed=seed).prior
        return {name: prior[name].values.reshape(-1) for name in names}

    def hyper_names(self) -> tuple[str, ...]:
        """The scalar variables besides the model parameters: noise scale, the deaths'
        dispersion (beta-binomial) and cage_sd."""
        s = self.settings
        return (EGG_SIGMA_NAME,
                *((DEATH_DISPERSION_NAME,) if s.likelihood == "beta-binomial" else ()),
                *((CAGE_SD_NAME,) if s.cage_effects else ()))

    def sample(self, progressbar: bool = True) -> az.InferenceData:
        """NUTS draws plus the census groups with named dims (SPEC section 4); same seed,
        same numbers."""
        s = self.settings
        self.check_start()
        with self.model:
            start = (self._laplace_start() if s.init == "laplace" else
                     {"init": s.init, "target_accept": s.target_accept})
            idata = pm.sample(draws=s.draws, tune=s.tune, chains=s.chains,
                              cores=min(s.cores, s.chains), random_seed=s.seed,
                              progressbar=progressbar, compute_convergence_checks=False,
                              **start)
            # Pointwise, for az.loo / az.compare / az.loo_pit, and the prior's density for
            # az.psens (SPEC section 11): one evaluation of the census per draw.
            pm.compute_log_likelihood(idata, progressbar=False)
            pm.compute_log_prior(idata, progressbar=False)
        return census_inference_data(idata, self.census, self.base,
                                     self.settings.parameter_names(), s.seed + 1)

    @cached_property
    def _logp_dlogp(self):
        """The model's log density and gradient on the sampler's raveled unconstrained
        coordinates, compiled once for the start check, the Laplace step and the starts."""
        fn = self.model.logp_dlogp_function(ravel_inputs=True)
        fn.set_extra_values({})
        fn.trust_input = True  # called with float64 arrays only, as PyMC's own
        return fn

    @cached_property
    def _initial_point_fn(self):
        """The model's initial point (its prior's centre) as a function compiled once:
        :meth:`observe` moves it with the data."""
        from pymc.initial_point import make_initial_point_fn

        return make_initial_point_fn(model=self.model, return_transformed=True)

    @cached_property
    def _initial_point(self) -> dict:
        return pm.Point(self._initial_point_fn(None), model=self.model)

    @cached_property
    def _values_fn(self):
        """The parameters (and cage_sd, the cages' effects) of a sampler point, compiled once.

        The random variables are replaced by their value variables first: compiled as they
        are, they are draws of the prior from an unseeded stream, whatever the point."""
        outputs = [self.model[n] for n in self.settings.parameter_names()]
        if self.settings.cage_effects:
            outputs += [self.model[CAGE_SD_NAME], self.model[CAGE_EFFECT_NAME]]
        return self.model.compile_fn(self.model.replace_rvs_by_values(outputs),
                                     inputs=self.model.value_vars, on_unused_input="ignore")

    def _negative_logp(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """``(-logp, -gradient)`` on the raveled coordinates, +inf where either is not finite
        (states that overflow, the positivity guard), so a line search backs off there."""
        value, grad = self._logp_dlogp(x)
        if not (np.isfinite(value) and np.all(np.isfinite(grad))):
            return np.inf, np.zeros_like(x)
        return -value, -grad

    def _damped_ascent(self, x: np.ndarray, steps: int = LAPLACE_DAMPED_STEPS,
                       cap: float = 0.1) -> np.ndarray:
        """Gradient steps of at most ``cap`` per coordinate, halved until the density rises:
        from the prior centre a census with a cage above the data's temperatures has
        gradients of ~1e4, and L-BFGS's first step along one lands where the states overflow
        and its line search gives up at the start (benchmarks/calibration_geometry.py)."""
        value, grad = self._negative_logp(x)
        for _ in range(steps):
            step = -grad * min(1.0, cap / max(np.abs(grad).max(), 1e-300))
            for _ in range(30):
                trial, trial_grad = self._negative_logp(x + step)
                if trial < value:
                    break
                step /= 2
            else:
                break
            x, value, grad = x + step, trial, trial_grad
        return x

    def observe(self, census: CensusData) -> None:
        """Calibrate on ``census`` from now on: experiments of the same lengths and observed
        cells, with other observations, cages (feed, start counts) or climates; needs
        ``shared=True``."""
        if not self.shared:
            raise ValueError("observe() needs a Calibration built with shared=True")
        inputs = self.census_model.inputs(census)  # checks before anything changes
        ObservationPairs.of(census).observe(self.model, ObservationPairs.of(self.census))
        for name, value in zip(SHARED_DESIGN, inputs, strict=True):
            self.model[name].set_value(value)
        # The census model's own inputs too: check_start names impossible cells with them.
        self.census_model.theta, self.census_model.climate = inputs
        self.model.set_dim("experiment", len(census), [exp.name for exp in census])
        self.census = census
        # The prior centre's aligned levels are the shifts at the new climates: evaluated
        # afresh, the same numbers whichever census the model was built with (a unit's
        # result does not depend on which candidates its process met before).
        self.__dict__.pop("_initial_point", None)

    def laplace(self, start: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, bool]:
        """The posterior mode in the sampler's unconstrained coordinates and the inverse of
        the negative Hessian there (the Laplace approximation): L-BFGS on the exact gradient
        from ``start`` (default: the prior centre), again after damped gradient steps
        (:meth:`_damped_ascent`) where that finds no mode, the same from the prior centre if
        a given start finds none, and central differences of the gradient at the mode.
        Eigenvalues are floored so a flat direction gets a wide metric rather than a singular
        one. The third value says whether a mode with a finite curvature was found (else the
        covariance is the identity: no metric to start from)."""
        from scipy.optimize import minimize

        fn = self._logp_dlogp
        centre = DictToArrayBijection.map(self._initial_point).data
        starts = [centre] if start is None else [start, centre]

        def search(x):
            return minimize(self._negative_logp, x, jac=True, method="L-BFGS-B",
                            options={"maxiter": 5000})

        def found(result) -> bool:
            return bool(np.isfinite(result.fun)
                        and np.abs(result.jac).max() <= LAPLACE_GRADIENT_TOLERANCE)

        for point in starts:  # a given start, then the prior centre where it finds none
            result = search(point)
            if not found(result):
                result = search(self._damped_ascent(point))
            if found(result):
                break
        mode = result.x
        step = 1e-5
        rows = np.array([(fn(mode + step * e)[1] - fn(mode - step * e)[1]) / (2 * step)
                         for e in np.eye(mode.size)])
        if not (found(result) and np.all(np.isfinite(rows))):
            # No mode, or the density not finite next to the point (its states overflow
            # there): nothing to take a metric from.
            return mode, np.eye(mode.size), False
        eigenvalues, vectors = np.linalg.eigh(-(rows + rows.T) / 2)
        cov = (vectors / np.maximum(eigenvalues, 1e-2)) @ vectors.T
        return mode, cov, True

    def mode_point(self) -> dict | None:
        """The Laplace mode (:meth:`laplace`, from the prior centre) as the model's point,
        None where no mode is found: where refits of a census grown from this one start
        (:meth:`raveled_start`)."""
        mode, _, found = self.laplace()
        return self.point_at(mode) if found else None

    def laplace_draws(self, n: int, seed: int, start: np.ndarray | None = None
                      ) -> tuple[ParameterDraws, np.ndarray, np.ndarray]:
        """``n`` draws of the Laplace approximation (:meth:`laplace`) as parameter draws, and
        each one's log importance weight against the exact posterior, ``log p(x) - log q(x)``
        in the sampler's coordinates (Pareto-smooth them before use: the approximation is
        Gaussian where the posterior bends), and the mode (a warm ``start`` for the next).
        The refit of the design step: seconds, not the minutes of NUTS."""
        mode, cov, _ = self.laplace(start)  # without a mode the weights say so (k-hat)
        chol = np.linalg.cholesky(cov)
        z = np.random.default_rng([seed, 11]).standard_normal((n, mode.size))
        x = mode + z @ chol.T
        log_p = self.log_density_at(x)
        log_w = log_p + 0.5 * (z ** 2).sum(axis=1)  # log q up to a constant
        return (self.draws_at(x, f"Laplace approximation ({n} draws, seed {seed})"), log_w,
                mode)

    @cached_property
    def _point_info(self):
        """The layout of the raveled sampler coordinates (variables, shapes, order)."""
        return DictToArrayBijection.map(self._initial_point).point_map_info

    def point_at(self, x: np.ndarray) -> dict:
        """The raveled sampler point ``x`` as the model's point (a dict by value variable)."""
        return DictToArrayBijection.rmap(RaveledVars(x, self._point_info))

    def raveled_start(self, point: dict | None) -> np.ndarray | None:
        """A raveled start from a point of a model of fewer cages (another census, whose
        experiments come first in this one's, as the design's refits append theirs): its
        values, and this model's initial point for the cages it lacks (their effects at the
        prior's centre); None for no point (:meth:`laplace` then starts at the prior centre)."""
        if point is None:
            return None
        if point.keys() != self._initial_point.keys():
            raise ValueError(f"a point of other variables: {sorted(point)}")
        start = {}
        for name, value in self._initial_point.items():
            known = np.asarray(point[name], dtype=float)
            value = np.asarray(value, dtype=float)
            if known.ndim != value.ndim or known.size > value.size:
                raise ValueError(f"{name}: {known.shape} does not fit {value.shape}")
            start[name] = known if value.ndim == 0 else np.concatenate(
                [known, value[known.size:]])
        level = CAGE_COORDINATE_NAMES["aligned"]
        if level in start:
            # The initial point's level is the shift at the prior centre's limb; at the
            # carried limb the new cages' effects are exp(level - shift), so taking their
            # log off the level leaves the shift there: effects at 1.
            cages = np.asarray(point[level]).size
            start[level][cages:] -= np.log(self._values_fn(start)[-1][cages:])
        return DictToArrayBijection.map(start).data

    @cached_property
    def _logp_fn(self):
        """The log density alone, compiled once (its gradient, the census's adjoint, took
        60 % of the time of weighing a refit's draws)."""
        return self.model.compile_logp()

    def log_density_at(self, x: np.ndarray) -> np.ndarray:
        """The log density (as the sampler's, with the Jacobians) at raveled sampler points
        ``x`` (n, dim); -inf where it is not finite (states that overflow, the guard)."""
        values = np.array([float(self._logp_fn(self.point_at(row))) for row in x])
        return np.where(np.isfinite(values), values, -np.inf)

    def draws_at(self, x: np.ndarray, source: str) -> ParameterDraws:
        """The model parameters (and cage_sd, the cages' effects) at raveled sampler points
        ``x`` (n, dim), through the model's own transforms and deterministics."""
        names = self.settings.parameter_names()
        fn = self._values_fn
        rows = [fn(self.point_at(row)) for row in x]
        values = np.array([[float(v) for v in row[:len(names)]] for row in rows])
        temps = np.concatenate([e.schedule.temperature_c for e in self.census])
        span = (float(temps.min()), float(temps.max()))
        if not self.settings.cage_effects:
            return ParameterDraws(names, values, source, data_temperature_range_c=span)
        return ParameterDraws(names, values, source, np.array([float(r[-2]) for r in rows]),
                              np.array([np.asarray(r[-1], dtype=float) for r in rows]),
                              tuple(e.name for e in self.census), span)

    def _laplace_start(self) -> dict:
        """``pm.sample`` arguments for ``init="laplace"``: a NUTS step whose dense mass
        matrix starts at the Laplace covariance and keeps adapting from the draws (PyMC's
        dense adaptation alone starts from the identity and, on this posterior, ran at the
        maximum tree depth), and each chain's start drawn from the Laplace approximation."""
        from pymc.step_methods.hmc.quadpotential import QuadPotentialFullAdapt

        s = self.settings
        mode, cov, found = self.laplace()
        if not found:
            # An SBC truth with the energy curve falling off at 24 C took L-BFGS to k3 ~ 30
            # and NaN curvature: PyMC's own start is slower but does not depend on a mode.
            print("warning: the Laplace step found no mode with a finite curvature: NUTS "
                  "starts with PyMC's jitter+adapt_diag (slower)", file=sys.stderr)
            return {"init": "jitter+adapt_diag", "target_accept": s.target_accept}
        rng = np.random.default_rng([s.seed, 7])
        chol = np.linalg.cholesky(cov)
        starts = []
        for _ in range(s.chains):
            point = mode
            for _ in range(20):  # a draw the model can evaluate (the guard may say -inf)
                candidate = mode + chol @ rng.standard_normal(mode.size)
                if np.isfinite(self._logp_dlogp(candidate)[0]):
                    point = candidate
                    break
            starts.append(self.point_at(point))
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "QuadPotentialFullAdapt is an experimental")
            # After its first window PyMC estimates the matrix from that window's draws
            # alone: fewer draws than dimensions make it singular (step size -> 0), so the
            # window is at least 4 per dimension; shorter tuning keeps the Laplace matrix
            # (blended with the draws).
            potential = QuadPotentialFullAdapt(mode.size, mode, cov, initial_weight=50,
                                               adaptation_window=max(s.tune // 4, 4 * mode.size))
        step = pm.NUTS(potential=potential, target_accept=s.target_accept,
                       logp_dlogp_func=self._logp_dlogp)
        return {"step": step, "initvals": starts}

    def check_start(self) -> None:
        """Fail early, naming the experiment, if the likelihood is not finite at the prior
        centre (e.g. counts the model cannot produce)."""
        point = self._initial_point
        if np.isfinite(self._logp_dlogp(DictToArrayBijection.map(point).data)[0]):
            return
        logps = self.model.point_logps(point)  # per variable, to name the culprit
        bad = [k for k, v in logps.items() if not np.isfinite(v)]
        pairs = ObservationPairs.of(self.census)
        nominal = [self.nominal(n) for n in self.settings.parameter_names()]
        levels = self.census_model.predict(np.tile(nominal, (len(self.census), 1)))
        culprit = pairs.first_impossible(levels)
        raise NumericalError(f"the likelihood is not finite at the prior centre ({', '.join(bad)})"
                             + (f"; first impossible observation: {culprit}" if culprit else ""))


def _logan_guard(rvs, names: Sequence[str], base: ParameterSet):
    """0 where every Logan-10 denominator is positive on the guard grid, -inf elsewhere:
    the same test as :func:`bsf_robust.model.parameters.positive_logan_mask` on the same grid."""
    by_name = dict(zip(names, rvs, strict=True))
    penalties = []
    for c in LOGAN_CURVES:
        curve = base.curve(c)
        args = [by_name.get(f"{f}_{c}", getattr(curve, f))
                for f in ("k_L", "p", "T_let", "T_R", "dT")]
        den = logan_denominator(GUARD_TEMPERATURES_C, *args, exp=pt.exp)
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
    extra = [v for v in (EGG_SIGMA_NAME, DEATH_DISPERSION_NAME, CAGE_SD_NAME, CAGE_EFFECT_NAME)
             if v in idata.posterior]
    summary = az.summary(idata, var_names=[*names, *extra], round_to="none")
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


def data_warnings(census: CensusData, settings: CalibrationSettings) -> tuple[str, ...]:
    """What the data cannot teach the model being calibrated (not an error)."""
    temps = np.unique(np.concatenate([e.schedule.temperature_c for e in census]))
    limbs = [n for n in settings.parameter_names() if n in LIMB_NAMES]
    if limbs and temps.size == 1:
        return (f"all experiments run at {temps[0]:g} C: the curve parameters "
                f"{', '.join(limbs)} stay at their priors (run cages at other temperatures, "
                "or give --fixed-curves)",)
    return ()


def calibrate(census: CensusData, settings: CalibrationSettings = CalibrationSettings(),
              base: ParameterSet | None = None, progressbar: bool = True
              ) -> tuple[az.InferenceData, Diagnostics, object, Calibration]:
    """Build the model, sample, and diagnose. Returns (idata, diagnostics, summary, model)."""
    cal = Calibration(census, settings, base or paper_parameters())
    data_notes = data_warnings(census, settings)
    for note in data_notes:
        print(f"warning: {note}", file=sys.stderr)
    start = time.perf_counter()
    try:
        idata = cal.sample(progressbar=progressbar)
    except pm.exceptions.SamplingError as err:
        raise NumericalError(f"sampling failed: {str(err).splitlines()[0]}") from None
    seconds = time.perf_counter() - start
    diag, summary = diagnose(idata, settings.parameter_names(), seconds)
    diag = replace(diag, warnings=(*data_notes, *diag.warnings))
    for note in diag.warnings[len(data_notes):]:
        print(f"warning: {note}", file=sys.stderr)
    return idata, diag, summary, cal


def census_predictive(census: CensusData, draws: ParameterDraws, base: ParameterSet,
                      egg_sigma_log: np.ndarray | None, seed: int,
                      death_dispersion: np.ndarray | None = None) -> np.ndarray:
    """What each draw predicts a census sees: (n_draws, experiment, day, 3) of
    :data:`OBSERVED_COLUMNS`, NaN after an experiment's last day.

    With ``egg_sigma_log`` (one per draw) the observation noise of
    :class:`ObservationNoise` is drawn on top (the posterior predictive; beta-binomial
    deaths with a ``death_dispersion`` per draw); without it the values are the model's
    trajectories (the noise-free band). Each experiment has its own cage effect when the
    draws carry them.
    """
    rng = np.random.default_rng(seed)
    days = max(exp.n_days for exp in census) + 1
    out = np.full((len(draws), len(census), days, len(OBSERVED_COLUMNS)), np.nan)
    noise = ObservationNoise(missing_fraction=0.0)
    for e, exp in enumerate(census):
        theta = draws.for_experiment(exp.name).theta(base, exp.cage)
        levels = measure(BatchSimulator(exp.n_days).run(theta, exp.schedule))
        if egg_sigma_log is not None:
            levels = noise.sample(levels, rng, egg_sigma_log, blanks=False,
                                  death_dispersion=death_dispersion)
        out[:, e, : exp.n_days + 1] = levels
    return out


def census_inference_data(idata: az.InferenceData, census: CensusData, base: ParameterSet,
                          names: Sequence[str], seed: int) -> az.InferenceData:
    """``idata`` with observed_data, constant_data and posterior_predictive on the census's
    dims and coords (``experiment``, ``day``), so ArviZ selects and plots them by name.

    observed_data keeps the likelihood's pair variables and adds the census columns;
    posterior_predictive is the census a new run of each experiment would record under each
    draw (model plus observation noise).
    """
    import xarray as xr

    experiments = [exp.name for exp in census]
    days = np.arange(max(exp.n_days for exp in census) + 1)
    coords = {"experiment": experiments, "day": days}
    observed = np.full((len(census), days.size, len(OBSERVED_COLUMNS)), np.nan)
    climate = np.full((len(census), days.size, 2), np.nan)
    for e, exp in enumerate(census):
        observed[e, : exp.n_days + 1] = exp.observations().T
        climate[e, : exp.n_days] = exp.schedule.controls().T
    draws = ParameterDraws.from_idata(idata, "posterior", tuple(names))
    noise = noise_draws(idata.posterior)
    predicted = census_predictive(census, draws, base, noise.egg_sigma_log, seed,
                                  noise.death_dispersion)
    chains, n_draws = idata.posterior.sizes["chain"], idata.posterior.sizes["draw"]
    dims = ("experiment", "day")
    pp = xr.Dataset({c: (("chain", "draw", *dims), predicted[..., q].reshape(
        chains, n_draws, len(census), days.size)) for q, c in enumerate(OBSERVED_COLUMNS)},
        coords={"chain": idata.posterior.chain, "draw": idata.posterior.draw, **coords})
    obs = idata.observed_data.assign({c: (dims, observed[..., q]) for q, c in
                                      enumerate(OBSERVED_COLUMNS)}).assign_coords(coords)
    const = xr.Dataset({
        "temperature_c": (dims, climate[..., 0]), "light_h": (dims, climate[..., 1]),
        "feed": (("experiment",), [exp.cage.feed for exp in census]),
        "n_female_0": (("experiment",), [exp.cage.n_female_0 for exp in census]),
        "n_male_0": (("experiment",), [exp.cage.n_male_0 for exp in census])}, coords=coords)
    groups = {}
    if "log_likelihood" in idata.groups():
        groups["log_likelihood"] = pointwise_log_likelihood(idata, census)
    if "log_prior" in idata.groups():
        groups["log_prior"] = idata.log_prior
    return az.InferenceData(posterior=idata.posterior, sample_stats=idata.sample_stats,
                            observed_data=obs, constant_data=const, posterior_predictive=pp,
                            **groups)


def pointwise_log_likelihood(idata: az.InferenceData, census: CensusData):
    """The likelihood's pair terms (``survivors`` on ``count_pair``, ``egg_log_increment``
    on ``egg_pair``) in the census cells they observe: the deaths of each sex and the egg
    increment of each (experiment, day), days 1.. (day 0 is the set-up), 0 where a cell was
    blank, and their sum per cell, ``census``: the unit PSIS-LOO leaves out."""
    import xarray as xr

    pairs = ObservationPairs.of(census)
    ll = idata.log_likelihood
    days = max(exp.n_days for exp in census) + 1
    cells = pairs.cells(ll["survivors"].values, ll["egg_log_increment"].values,
                        (len(census), days))
    cells = {k: v[..., 1:] for k, v in cells.items()}
    cells["census"] = sum(cells.values())
    coords = {"chain": ll.chain, "draw": ll.draw,
              "experiment": [exp.name for exp in census], "day": np.arange(1, days)}
    return xr.Dataset({k: (("chain", "draw", "experiment", "day"), v)
                       for k, v in cells.items()}, coords=coords)


def curve_bands(cal: Calibration, draws: ParameterDraws, limbs: Sequence[str],
                prior: dict[str, np.ndarray]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Egg and energy responses on :data:`bsf_robust.model.equations.CURVE_GRID_C` under the
    prior draws (:meth:`Calibration.prior_draws`) of the calibrated limbs and under the
    posterior draws: curve -> (prior, posterior), each (draws, grid)."""
    posterior = {n: draws.values[:, draws.names.index(n)] for n in limbs}
    out = {}
    for curve in ("egg", "energy"):
        if any(n.endswith(f"_{curve}") for n in limbs):
            fixed = cal.base.curve(curve)
            out[curve] = (logan10_draws(curve, prior, fixed),
                          logan10_draws(curve, posterior, fixed))
    return out


def band_coverage(observed: np.ndarray, predicted: np.ndarray,
                  level: float = 0.9) -> float:
    """Share of observed cells inside the central ``level`` band of the predictive draws
    (observed: (experiment, day, 3), predicted: (draws, experiment, day, 3))."""
    lo, hi = cell_quantiles(predicted, [(1 - level) / 2, (1 + level) / 2])
    seen = np.isfinite(observed) & np.isfinite(lo)
    seen[:, 0, :] = False  # day 0 is the set-up, not an observation
    inside = (observed >= lo) & (observed <= hi)
    return float(inside[seen].mean())
