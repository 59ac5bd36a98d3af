"""What Bayesian calibration estimates and how: the parameters, their priors and the sampler
settings (light to import: the command line builds its options from these)."""

from __future__ import annotations

from dataclasses import dataclass

from .errors import InputError
from .model import DYNAMIC_PARAMETER_NAMES, LOGAN_CURVES
from .settings import Settings, option

#: Extra parameters with ``curves=True``: Logan-10 alpha and p of each curve, light a1, a2.
CURVE_PARAMETER_NAMES: tuple[str, ...] = (
    *(f"{f}_{c}" for c in LOGAN_CURVES for f in ("alpha", "p")), "a1", "a2")
EGG_SIGMA_NAME = "egg_sigma_log"


@dataclass(frozen=True)
class CalibrationSettings(Settings):
    """What to calibrate and how: the defaults of ``bsf-robust calibrate`` (SPEC section 6:
    4 chains x 1000 draws)."""

    names: tuple[str, ...] = option(DYNAMIC_PARAMETER_NAMES, "comma-separated dynamic "
                                    "parameters to calibrate", flag="--parameters",
                                    metavar="NAMES")
    prior_sigma_log: float = option(0.3, "lognormal prior sigma_log of each parameter around "
                                    "its value in the parameter set", above=0.0,
                                    flag="--prior-sigma")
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

    def parameter_names(self) -> tuple[str, ...]:
        return self.names + (CURVE_PARAMETER_NAMES if self.curves else ())
