"""Settings of the commands outside the pipeline: simulate and synth."""


from __future__ import annotations

from dataclasses import dataclass

from ...core.settings import Settings, group, option
from ...model.equations import (
    LOGAN_CURVES,
)
from ...model.observation import ObservationNoise
from ...model.parameters import CageOptions
from ...model.simulate import Integrator


@dataclass(frozen=True)
class SimulateSettings(Settings):
    """One cage under a daily schedule (default: the paper's benchmark)."""

    temperature: float = option(25.0, "constant temperature (without --schedule)", unit="C",
                                minimum=15.0, maximum=40.0, metavar="C")
    light: float = option(16.0, "constant light per day (without --schedule)", unit="h",
                          minimum=2.0, maximum=24.0, metavar="H")
    days: int = option(14, "number of days (without --schedule)", minimum=1, maximum=10_000)
    integrator: Integrator = group(Integrator, "integrator")
    cage: CageOptions = group(CageOptions, "cage")


@dataclass(frozen=True)
class SynthSettings(Settings):
    """Synthetic census experiments from the model (SPEC section 3's observation model)."""

    seed: int = option(0, "random seed")
    noise: ObservationNoise = group(ObservationNoise, "observation model")
    response: str | None = option(None, "instead of census data, write response-curve data "
                                  "of this curve", choices=(*LOGAN_CURVES, "light"))
