"""The model's adult-fly figures next to published ones (``literature.md``; issue 14).

At the benchmark climate (25 C, 16 h light) and each feed of Table II, over a lifetime (60
days, when every cage is dead or nearly so): eggs per female (``m_e / N_f0``), female
longevity (the mean lifespan, ``integral of N_f(t) / N_f0 dt``) and the pre-oviposition
period (the first day by which 1 % of the lifetime's eggs are laid). The paper's parameters
lay about 0.9 mg per female in the 14-day cycle, where the literature has 13-27 mg per female
over a life: absolute yields (and the money of the profit objective) are that far off, while
the comparisons between plans scale with the same fecundity. A user's own census
recalibrates it (``bsf-robust calibrate``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.parameters import FEEDS, Cage, ParameterSet
from ..model.schedule import Schedule
from ..model.simulate import Simulator

LIFETIME_DAYS = 60
#: Share of the lifetime's eggs that marks the end of the pre-oviposition period.
FIRST_EGGS_SHARE = 0.01


@dataclass(frozen=True)
class Published:
    """A published range for one of the model's figures."""

    key: str
    label: str
    unit: str
    low: float
    high: float
    conditions: str
    source: str


PUBLISHED: tuple[Published, ...] = (
    Published("eggs_per_female_mg", "eggs per female", "mg", 12.93, 27.10,
              "adults given sugar", "Macavei et al. 2020, PLoS ONE 15(4):e0232144"),
    Published("female_longevity_d", "adult longevity", "d", 11.0, 14.0, "with water",
              "Chia et al. 2018, PeerJ (PMC6272031)"),
    Published("preoviposition_d", "pre-oviposition period", "d", 7.0, 11.0, "with water",
              "Chia et al. 2018, PeerJ"),
)


def figures(params: ParameterSet, feed: str, temperature_c: float = 25.0,
            light_h: float = 16.0, cycle_days: int = 14) -> dict[str, float]:
    """The model's figures for one cage of ``feed`` under a constant climate."""
    cage = Cage(feed=feed)
    traj = Simulator().simulate(Schedule.constant(temperature_c, light_h, LIFETIME_DAYS),
                                params, cage)
    eggs, females = traj.egg_mass_mg, traj.females_alive / cage.n_female_0
    first = int(np.argmax(eggs >= FIRST_EGGS_SHARE * eggs[-1]))
    return {"eggs_per_female_mg": float(eggs[-1] / cage.n_female_0),
            "eggs_per_female_cycle_mg": float(eggs[cycle_days] / cage.n_female_0),
            "female_longevity_d": float(np.trapezoid(females, traj.days)),
            "preoviposition_d": float(first),
            "females_alive_at_end": float(females[-1])}


def plausibility(params: ParameterSet) -> dict:
    """Every feed's figures and the published ranges, JSON-ready (for ``diagnostics.json``
    and the report)."""
    return {"climate": {"temperature_c": 25.0, "light_h": 16.0},
            "lifetime_days": LIFETIME_DAYS,
            "model": {feed: figures(params, feed) for feed in FEEDS},
            "published": [p.__dict__ for p in PUBLISHED]}
