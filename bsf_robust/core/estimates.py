"""Monte Carlo estimates with their confidence intervals: one rule for every mean +- CI the
tool reports (plans' held-out values, evaluation, EVPI, closed-loop, design), Student's t.

Some of these means are over a handful of values (EVPI over 5 draws in quick mode, a
closed-loop study of a few cages): the normal critical value 1.96 is then too narrow (by 29 %
at n = 5, t = 2.78), while for n in the thousands the two agree to the third digit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats


@dataclass(frozen=True)
class Estimate:
    """A Monte Carlo estimate with its confidence interval (None for one value)."""

    value: float
    ci: tuple[float, float] | None
    n: int

    def contains(self, x: float) -> bool:
        """``x`` inside the CI, up to rounding (a CI of zero width, identical values, would
        otherwise miss the same mean summed in another order)."""
        slack = 1e-9 * max(abs(x), 1.0)
        return self.ci is not None and self.ci[0] - slack <= x <= self.ci[1] + slack

    def as_dict(self) -> dict:
        """``{"mean", "ci", "n"}`` (JSON: the CI as [low, high] or None)."""
        return {"mean": self.value, "ci": None if self.ci is None else list(self.ci),
                "n": self.n}


def t_critical(df: float, level: float = 0.95) -> float:
    """Student's t critical value of a two-sided ``level`` interval on ``df`` degrees of
    freedom (the upper end of the two-sided 0.90 interval is the one-sided 95 % bound)."""
    return float(stats.t.ppf(0.5 + level / 2, df))


def t_half_width(sd: float, n: int, level: float = 0.95) -> float:
    """Half the width of the ``level`` Student's t interval of a mean of ``n`` values of
    standard deviation ``sd`` (NaN for n < 2)."""
    if n < 2:
        return float("nan")
    return t_critical(n - 1, level) * sd / float(np.sqrt(n))


def mean_ci(values, level: float = 0.95) -> Estimate:
    """The mean of ``values`` with its Student's t ``level`` interval (None for one value)."""
    v = np.asarray(values, dtype=float).ravel()
    mean = float(v.mean())
    if v.size < 2:
        return Estimate(mean, None, int(v.size))
    half = t_half_width(float(v.std(ddof=1)), v.size, level)
    return Estimate(mean, (mean - half, mean + half), int(v.size))

