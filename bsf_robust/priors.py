"""What Bayesian calibration estimates and how: the parameters, their priors with sources, and
the sampler settings (light to import: the command line builds its options from these).

SPEC section 7's model adds to the 12 rate constants of Table III the upper limbs of the egg
and energy Logan-10 curves (where a schedule above the data's temperatures gains or loses)
and a fecundity effect per cage (``--no-fixed-curves --cage-effects``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import InputError
from .model import DYNAMIC_PARAMETER_NAMES, LOGAN_CURVES
from .settings import Settings, option

#: Extra parameters with ``curves=True``: Logan-10 alpha and p of each curve, light a1, a2.
CURVE_PARAMETER_NAMES: tuple[str, ...] = (
    *(f"{f}_{c}" for c in LOGAN_CURVES for f in ("alpha", "p")), "a1", "a2")
EGG_SIGMA_NAME = "egg_sigma_log"
CAGE_SD_NAME = "cage_sd"
CAGE_EFFECT_NAME = "cage_effect"
#: The rate constant a cage's fecundity effect multiplies.
CAGE_EFFECT_ON = "k_ovi"

_LIMITS = ("thermal limits of BSF: immature thermal maxima 37.2-44.0 C (Chia et al. 2018, PLoS "
           "ONE 13:e0206097); adult critical thermal maxima 45-51 C")


@dataclass(frozen=True)
class LimbPrior:
    """Prior of a Logan-10 upper-limb parameter around its value in the parameter set.

    ``T_let`` (lethal temperature, C): normal, sd ``scale`` C. ``dT`` (width of the fall-off,
    C): lognormal, sigma_log ``scale``.
    """

    name: str
    family: str  # "normal" or "lognormal"
    scale: float
    source: str

    def mu_sigma(self, centre: float) -> tuple[float, float]:
        if self.family == "normal":
            return centre, self.scale
        return math.log(centre), self.scale


#: Curve upper limbs calibrated by default (SPEC section 7). With the paper's values (T_let 40,
#: dT 2) the egg curve peaks at 36 C; T_let 2 sd lower (36 C) moves its fall-off to about 32 C,
#: so the priors admit a fall-off anywhere from about 34 C up.
LIMB_PRIORS: tuple[LimbPrior, ...] = (
    LimbPrior("T_let_egg", "normal", 2.0, _LIMITS),
    LimbPrior("dT_egg", "lognormal", 0.4, "width of the paper's fall-off (2 C) uncertain by a "
              "factor of 1.5"),
    LimbPrior("T_let_energy", "normal", 2.0, _LIMITS),
    LimbPrior("dT_energy", "lognormal", 0.4, "width of the paper's fall-off (10 C) uncertain "
              "by a factor of 1.5"),
)
LIMB_NAMES: tuple[str, ...] = tuple(p.name for p in LIMB_PRIORS)


@dataclass(frozen=True)
class CalibrationSettings(Settings):
    """What to calibrate and how: the defaults of ``bsf-robust calibrate`` (SPEC section 6:
    4 chains x 1000 draws)."""

    names: tuple[str, ...] = option(DYNAMIC_PARAMETER_NAMES, "comma-separated dynamic "
                                    "parameters to calibrate", flag="--parameters",
                                    metavar="NAMES")
    prior_sigma_log: float = option(0.3, "lognormal prior sigma_log of each rate constant "
                                    "around its value in the parameter set", above=0.0,
                                    flag="--prior-sigma")
    # SPEC section 7 makes the limbs and cage effects the default; they stay opt-in until
    # their sampling is efficient (issue 11: the egg curve's positivity wall, see README).
    fixed_curves: bool = option(True, "keep the upper limbs of the egg and energy curves "
                                "(T_let, dT) at the parameter set's values; --no-fixed-curves "
                                "calibrates them (SPEC section 7)")
    cage_effects: bool = option(False, "a fecundity effect per cage (lognormal multiplier on "
                                "k_ovi, non-centred, cage_sd estimated); off pools the cages")
    cage_sd_prior: float = option(0.3, "scale of the half-normal prior of cage_sd", above=0.0)
    curves: bool = option(False, "also calibrate Logan alpha/p of the three curves and light "
                          "a1/a2 (with the positivity guard)")
    draws: int = option(1000, "draws per chain", minimum=1)
    tune: int = option(1000, "tuning steps per chain", minimum=0)
    chains: int = option(4, "chains", minimum=1)
    cores: int = option(2, "chains sampled in parallel", minimum=1)
    seed: int = option(0, "random seed of the sampler and the predictive")
    target_accept: float = option(0.9, "NUTS target acceptance rate", above=0.0, below=1.0)
    init: str = option("jitter+adapt_full", "NUTS initialisation (dense mass matrix by "
                       "default: the posterior is correlated)",
                       choices=("jitter+adapt_full", "jitter+adapt_diag", "adapt_diag"))

    def __post_init__(self):
        super().__post_init__()
        unknown = [n for n in self.names if n not in DYNAMIC_PARAMETER_NAMES]
        if unknown or not self.names:
            raise InputError(f"--parameters: unknown dynamic parameter(s) "
                             f"{', '.join(unknown) or '(none given)'} (expected "
                             f"{', '.join(DYNAMIC_PARAMETER_NAMES)})")
        if self.cage_effects and CAGE_EFFECT_ON not in self.names:
            raise InputError(f"cage effects multiply {CAGE_EFFECT_ON}: add it to --parameters "
                             "or give --no-cage-effects")

    def parameter_names(self) -> tuple[str, ...]:
        """The model parameters sampled (theta names), in the order of the value vector."""
        return (self.names + (() if self.fixed_curves else LIMB_NAMES)
                + (CURVE_PARAMETER_NAMES if self.curves else ()))
