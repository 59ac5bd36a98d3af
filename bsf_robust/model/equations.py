"""The adult BSF life-cycle model of Kobelski et al., written once as a CasADi function.

Every other stage of the pipeline (simulation, batched evaluation, calibration gradients,
sensitivity, optimal control) calls :func:`build_rhs` and nothing else for the dynamics.

Equation numbers follow the compiled paper (SPEC section 2): (1)-(2) Logan-10, (3) light,
(9)-(10) energy, (11)-(12) stage rates, (13)-(20) populations, (21) eggs.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

STATE_NAMES: tuple[str, ...] = (
    "N_f_young",
    "N_m_young",
    "N_f_active",
    "N_m_active",
    "N_mate",
    "N_fert",
    "N_f_old",
    "N_m_old",
    "E_f",
    "E_m",
    "egg_mass_mg",
)
CONTROL_NAMES: tuple[str, ...] = ("temperature_c", "light_h")
#: Live flies (SPEC section 2): a mating pair counts once in each sex.
FEMALE_STATES: tuple[str, ...] = ("N_f_young", "N_f_active", "N_mate", "N_fert", "N_f_old")
MALE_STATES: tuple[str, ...] = ("N_m_young", "N_m_active", "N_mate", "N_m_old")

#: The 12 dynamic parameters of Table III, in the order used everywhere (SPEC section 4).
DYNAMIC_PARAMETER_NAMES: tuple[str, ...] = (
    "k1",
    "k2",
    "k3",
    "k4",
    "k5",
    "k_ovi",
    "eps_f",
    "eps_m",
    "beta_f",
    "beta_m",
    "gamma_f",
    "gamma_m",
)
LOGAN_FIELDS: tuple[str, ...] = ("alpha", "k_L", "p", "T_let", "T_R", "dT")
LOGAN_CURVES: tuple[str, ...] = ("energy", "stage", "egg")

#: Full parameter vector theta, the third input of the model function.
THETA_NAMES: tuple[str, ...] = (
    DYNAMIC_PARAMETER_NAMES
    + tuple(f"{field}_{curve}" for curve in LOGAN_CURVES for field in LOGAN_FIELDS)
    + ("a1", "a2", "k_fed1_f", "k_fed1_m", "k_fed2", "T_ref_stage", "n_female_0", "n_male_0")
)

N_STATES = len(STATE_NAMES)
N_THETA = len(THETA_NAMES)
STATE_INDEX = {name: i for i, name in enumerate(STATE_NAMES)}
THETA_INDEX = {name: i for i, name in enumerate(THETA_NAMES)}

#: Control bounds of the OCP and of schedule files (paper section III).
TEMPERATURE_BOUNDS_C = (15.0, 40.0)
LIGHT_BOUNDS_H = (2.0, 24.0)
#: Where the model is defined: census data may have darker days than a schedule may ask for.
LIGHT_DOMAIN_H = (0.0, 24.0)


#: Where every Logan-10 curve must be positive (SPEC section 2): the one grid of the one
#: positivity guard, used by parameter files, fits, the PyMC prior and sampled draws alike.
GUARD_TEMPERATURES_C = np.linspace(*TEMPERATURE_BOUNDS_C, 251)
#: Where figures show the temperature responses: the model's domain, 101 points.
CURVE_GRID_C = np.linspace(*TEMPERATURE_BOUNDS_C, 101)


def logan_denominator(temperature_c, k_L, p, T_let, T_R, dT, exp=None):
    """Denominator of Eq. (1), ``1 + k_L exp(-p (T - T_R)) + exp(-(T_let - T) / dT)``.

    A difference of near-equal terms when k_L is near -1: it must stay positive on the
    model's domain (:data:`GUARD_TEMPERATURES_C`), or rates turn negative or infinite.
    """
    exp = exp or _exp_for(temperature_c)
    return 1 + k_L * exp(-p * (temperature_c - T_R)) + exp(-(T_let - temperature_c) / dT)


def logan_t_let_max(k_L, p, T_R, dT, exp=None, log=None, minimum=None):
    """The largest ``T_let`` for which Eq. (1)'s denominator stays positive on the guard grid.

    Where ``f(T) = 1 + k_L exp(-p (T - T_R))`` is negative, the denominator
    ``f(T) + exp(-(T_let - T) / dT)`` is positive exactly when
    ``T_let < T + dT log(-1 / f(T))``; the bound is the smallest of those over the grid (the
    same grid and algebra as :func:`logan_denominator`), about 1e6 where ``f`` stays
    positive. The calibration's T_let is this bound minus a margin, so NUTS never meets the
    guard's wall (SPEC section 7).
    Works on numbers and numpy arrays, or on PyTensor with its ``exp``, ``log``, ``minimum``.
    """
    exp, log, minimum = exp or np.exp, log or np.log, minimum or np.min
    temp = GUARD_TEMPERATURES_C
    f = 1 + k_L * exp(-p * (temp - T_R))
    negative = (f < 0) * 1.0
    ratio = -1 / (f * negative - (1 - negative))  # -1/f where f < 0, else 1 (no bound)
    return minimum(temp + dT * log(ratio) + 1e6 * (1 - negative))


def logan10(temperature_c, alpha, k_L, p, T_let, T_R, dT, exp=None):
    """Logan-10 temperature response, Eqs. (1)-(2): ``r(T) = alpha / denominator``.

    Works on floats, numpy arrays and CasADi expressions alike (or any ``exp`` given).
    """
    return alpha / logan_denominator(temperature_c, k_L, p, T_let, T_R, dT, exp)


def logan10_draws(curve: str, values, fixed, grid_c: np.ndarray = CURVE_GRID_C) -> np.ndarray:
    """Eq. (1) of one curve on ``grid_c`` for many parameter draws: (draws, grid).

    ``values`` maps theta names (``T_let_egg``, ...) to one value per draw; the curve's
    fields not among them come from ``fixed`` (an object with the fields as attributes, e.g.
    the parameter set's curve).
    """
    sizes = [len(values[f"{f}_{curve}"]) for f in LOGAN_FIELDS if f"{f}_{curve}" in values]
    size = max(sizes, default=1)
    fields = {f: np.asarray(values.get(f"{f}_{curve}", np.full(size, getattr(fixed, f))))
              for f in LOGAN_FIELDS}
    return logan10(grid_c[None, :], *(fields[f][:, None] for f in LOGAN_FIELDS))


def logan_fall_off_c(curve: str, values, fixed) -> np.ndarray:
    """Where a Logan-10 curve (Eq. 1) has fallen to half its peak above the peak, per draw
    of ``values`` (as :func:`logan10_draws`), on a 0.05 C grid: the temperature a schedule
    must stay below to keep half the rate. The model's upper bound where the curve stays
    above half within :data:`TEMPERATURE_BOUNDS_C`."""
    grid = np.linspace(*TEMPERATURE_BOUNDS_C, 501)
    rate = logan10_draws(curve, values, fixed, grid)
    after = np.arange(grid.size)[None, :] > rate.argmax(axis=1)[:, None]
    below = after & (rate < 0.5 * rate.max(axis=1, keepdims=True))
    return grid[np.where(below.any(axis=1), below.argmax(axis=1), grid.size - 1)]


def light_factor(light_h, a1, a2, exp=None):
    """Light response of partner finding, Eq. (3): ``r_L(tau) = a1 (1 - exp(-a2 tau))``."""
    exp = exp or _exp_for(light_h)
    return a1 * (1 - exp(-a2 * light_h))


def _exp_for(value):
    """CasADi's exp for symbolic input, numpy's for numbers and arrays."""
    return ca.exp if isinstance(value, (ca.SX, ca.MX, ca.DM)) else np.exp


@dataclass(frozen=True)
class ModelOptions:
    """Structural choices of the model (SPEC section 2), fixed when the function is built.

    normalise_stage_rates: divide ``r_T,stage(T)`` by its value at ``T_ref_stage`` (25 C), so
        that Table III's k are rates at 25 C. ``False`` uses the printed curve raw (5.5 at 25 C).
    """

    normalise_stage_rates: bool = True


def build_rhs(options: ModelOptions = ModelOptions()) -> ca.Function:
    """The model right-hand side ``f(x, u, theta) -> dx/dt`` (per day) as one SX function.

    x: the 11 states of :data:`STATE_NAMES`; u = (temperature_c, light_h);
    theta: :data:`THETA_NAMES` (parameters are inputs, so a new parameter set rebuilds nothing).
    """
    x = ca.SX.sym("x", N_STATES)
    u = ca.SX.sym("u", 2)
    theta = ca.SX.sym("theta", N_THETA)
    dx = derivatives(ca.vertsplit(x), ca.vertsplit(u), ca.vertsplit(theta), options, ca.exp)
    return ca.Function("bsf_rhs", [x, u, theta], [ca.vertcat(*dx)], ["x", "u", "theta"],
                       ["xdot"])


def derivatives(x, u, theta, options: ModelOptions = ModelOptions(), exp=ca.exp) -> list:
    """The model equations, Eqs. (1)-(3) and (9)-(21): dx/dt as a list of 11 expressions.

    x, u, theta are sequences of scalars of any algebra with +, -, *, / and ``exp`` (CasADi for
    :func:`build_rhs`; PyTensor only for the pymc.ode comparison benchmark). Everything in the
    project uses these equations through :func:`build_rhs`.
    """
    th = dict(zip(THETA_NAMES, theta, strict=True))
    state = dict(zip(STATE_NAMES, x, strict=True))
    n_fy, n_my, n_fa, n_ma, n_mate, n_fert, n_fo, n_mo, e_f, e_m, _egg = x
    temperature_c, light_h = u

    def curve(name, temp):
        return logan10(temp, *(th[f"{field}_{name}"] for field in LOGAN_FIELDS), exp=exp)

    r_energy = curve("energy", temperature_c)
    r_egg = curve("egg", temperature_c)  # Eq. (21)'s r_T,fed is r_T,egg (SPEC section 2)
    r_stage = curve("stage", temperature_c)
    if options.normalise_stage_rates:
        r_stage = r_stage / curve("stage", th["T_ref_stage"])
    r_light = light_factor(light_h, th["a1"], th["a2"], exp=exp)

    # Stage rates, Eqs. (11)-(12).
    k1, k2, k4, k5 = (th[k] * r_stage for k in ("k1", "k2", "k4", "k5"))
    k3 = th["k3"] * r_stage * r_light

    n_f0, n_m0 = th["n_female_0"], th["n_male_0"]
    # Ageing terms, Eq. (6) with E_x0 = N_x0; the mate compartment takes the mean.
    mu_f = 1 - e_f / n_f0
    mu_m = 1 - e_m / n_m0
    mu_fm = (mu_f + mu_m) / 2
    live_f = sum(state[s] for s in FEMALE_STATES)
    live_m = sum(state[s] for s in MALE_STATES)

    mating = k3 * n_fa * n_ma / n_m0
    egg_rate = r_egg * th["k_fed2"] * th["k_ovi"] * n_fert  # Eq. (21)

    return [
        -k1 * n_fy - mu_f * n_fy,  # (13)
        -k2 * n_my - mu_m * n_my,  # (14)
        k1 * n_fy - mating - mu_f * n_fa,  # (15)
        k2 * n_my - mating - mu_m * n_ma,  # (16)
        mating - k4 * n_mate - mu_fm * n_mate,  # (17)
        k4 * n_mate - k5 * n_fert - mu_f * n_fert,  # (18)
        k5 * n_fert - mu_f * n_fo,  # (19)
        k4 * n_mate - mu_m * n_mo,  # (20)
        # (9): feed and temperature scale maintenance; egg laying drains female reserves.
        -th["k_fed1_f"] / r_energy * (th["beta_f"] + th["gamma_f"] * mu_f) * live_f
        - th["eps_f"] / (th["k_fed2"] * r_egg) * egg_rate,
        # (10): males pay for each mating pair.
        -th["k_fed1_m"] / r_energy * (th["beta_m"] + th["gamma_m"] * mu_m) * live_m
        - th["eps_m"] * n_mate,
        egg_rate,
    ]


def initial_state(theta) -> ca.DM:
    """Initial state (SPEC section 2): all flies young, reserves E_x0 = N_x0, no eggs."""
    n_f0 = theta[THETA_INDEX["n_female_0"]]
    n_m0 = theta[THETA_INDEX["n_male_0"]]
    zeros = [0.0] * 6
    return ca.vertcat(n_f0, n_m0, *zeros, n_f0, n_m0, 0.0)
