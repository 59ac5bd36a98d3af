"""Hypothesis strategies: random schedules and parameter sets within the bounds."""

from __future__ import annotations

import numpy as np
from hypothesis import strategies as st

from bsf_robust.model.equations import DYNAMIC_PARAMETER_NAMES, LIGHT_BOUNDS_H, TEMPERATURE_BOUNDS_C
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.model.schedule import Schedule


def schedules(min_days: int = 1, max_days: int = 14):
    """Random daily schedules within the control bounds, the bounds themselves often."""
    temps = st.one_of(st.sampled_from(TEMPERATURE_BOUNDS_C),
                      st.floats(*TEMPERATURE_BOUNDS_C, allow_nan=False))
    lights = st.one_of(st.sampled_from(LIGHT_BOUNDS_H),
                       st.floats(*LIGHT_BOUNDS_H, allow_nan=False))
    return st.integers(min_days, max_days).flatmap(
        lambda n: st.tuples(st.lists(temps, min_size=n, max_size=n),
                            st.lists(lights, min_size=n, max_size=n))
    ).map(lambda tl: Schedule(np.array(tl[0]), np.array(tl[1])))


def dynamic_parameter_sets(spread: float = 0.3):
    """Paper parameter sets with each of the 12 dynamic parameters within +-spread."""
    base = paper_parameters()
    factor = st.one_of(st.sampled_from((1 - spread, 1 + spread)),
                       st.floats(1 - spread, 1 + spread))
    factors = st.lists(factor, min_size=12, max_size=12)
    nominal = base.dynamic()
    return factors.map(lambda f: base.with_dynamic(
        **{name: nominal[name] * fi for name, fi in zip(DYNAMIC_PARAMETER_NAMES, f, strict=True)}))
