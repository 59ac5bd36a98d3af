"""Operations: how long a cage runs before it is cleared, and what it is fed (SPEC section 8).

A producer runs cages back to back: stocked for N days, then D days of cleaning and
restocking (the turnaround), so a cage lays ``m_e(t_N)`` every ``N + D`` days. The cycle
length is a decision: maximise eggs per cage-day,

    J(N) = (-S m_e(t_N) / 1000 + sum_{k<N} c(T_k, tau_k) + N c_feed) / (N + D),

with the input costs c of the paper's or the profit objective (the effort terms R11, R22 or
the energy cost) and the feed's cost per stocked day. The paper's running term
``Q sum_k m_e(t_k)`` is left out (Q = 0): it rewards eggs kept in the cage, not laid, and
would favour long cycles. For a fixed N the problem is the N-day OCP, and dividing by
``N + D`` does not change its argmin; the risk measures (mean, CVaR, maximum) are positively
homogeneous, so the risk of eggs per cage-day is the N-day risk divided by ``N + D``. The
search solves N = MIN..MAX in order, each warm-started from its neighbour's optimum with the
last day repeated (so ``m*(N)`` cannot fall short of ``m*(N-1)`` when only eggs count) or a
given start where that is better, all with ONE compiled scenario function of MAX days
(:class:`control.ScheduleOptimizer`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from .control import (
    MODEL_BOX,
    ControlBox,
    OCPResult,
    OCPSettings,
    default_starts,
    optimize,
    risk_measure,
)
from .errors import InputError
from .progress import steps
from .schedule import Schedule
from .settings import Settings, option
from .simulate import BatchSimulator


def parse_cycle(text: str) -> tuple[int, int]:
    """``MIN:MAX`` (days, 1 <= MIN <= MAX <= 60) of ``--cycle``."""
    try:
        low, high = (int(part) for part in text.split(":"))
    except ValueError:
        raise InputError(f"--cycle must be MIN:MAX in whole days, got {text!r}") from None
    if not 1 <= low <= high <= 60:
        raise InputError(f"--cycle needs 1 <= MIN <= MAX <= 60 days, got {text!r}")
    return low, high


def extend(schedule: Schedule, n_days: int) -> Schedule:
    """The first ``n_days`` of ``schedule``, its last day repeated where it is shorter."""
    extra = max(n_days - schedule.n_days, 0)
    return Schedule(np.r_[schedule.temperature_c, np.repeat(schedule.temperature_c[-1:], extra)
                          ][:n_days],
                    np.r_[schedule.light_h, np.repeat(schedule.light_h[-1:], extra)][:n_days])


def cycle_settings(settings: OCPSettings, n_days: int) -> OCPSettings:
    """The N-day OCP of a cycle: the settings' problem with the running egg term off."""
    return replace(settings, n_days=n_days, weights=replace(settings.weights, Q=0.0))


@dataclass(frozen=True)
class CycleSearch:
    """The N-day optimum of every cycle length N = MIN..MAX, and the best N per turnaround.

    ``feed_cost``: the feed's cost per stocked cage-day in objective units
    (:meth:`FeedCosts.objective_units`).
    """

    results: tuple[OCPResult, ...]
    feed_cost: float = 0.0

    @property
    def cycle_days(self) -> np.ndarray:
        return np.array([r.settings.n_days for r in self.results])

    def objective_per_cage_day(self, turnaround_days: int) -> np.ndarray:
        """J(N) of every N (lower is better)."""
        n = self.cycle_days
        objective = np.array([r.objective for r in self.results])
        return (objective + self.feed_cost * n) / (n + turnaround_days)

    def egg_mass_per_cage_day(self, turnaround_days: int) -> np.ndarray:
        """Mean over the scenarios of ``m_e(t_N) / (N + D)``, in mg per cage-day."""
        return np.array([r.egg_mass_mg.mean() for r in self.results]) / (
            self.cycle_days + turnaround_days)

    def best(self, turnaround_days: int) -> int:
        """Index of the best converged N (the shortest of equals)."""
        values = self.objective_per_cage_day(turnaround_days)
        values = np.where([r.success for r in self.results], values, np.inf)
        if not np.isfinite(values).any():
            raise InputError("no cycle length converged")
        return int(np.argmin(values))


def search_cycles(theta: np.ndarray, settings: OCPSettings, cycle: tuple[int, int],
                  starts: Callable[[int], tuple[Schedule, ...]] | None = None,
                  feed_cost: float = 0.0, box: ControlBox = MODEL_BOX,
                  progress: Callable[[str], None] | None = None) -> CycleSearch:
    """The optimum of every cycle length in ``cycle`` for the scenarios ``theta``: N = MIN
    from the default starts, each later N from the better (by its objective on ``theta``)
    of its neighbour's optimum extended by a day and ``starts(N)`` (e.g. the nominal cycle's
    optimum at N): one solve per N, and never worse than either start."""
    if box.applied is not None:
        raise InputError("a cycle search plans whole cycles: it cannot start from days "
                         "already applied (replan with a fixed --days instead)")
    low, high = cycle
    results: list[OCPResult] = []
    with steps(progress, high - low + 1, f"{settings.mode} cycle lengths") as advance:
        for n in range(low, high + 1):
            problem = cycle_settings(settings, n)
            extra = tuple(starts(n)) if starts else ()
            if results:
                tried = _best_start(problem, theta, (extend(results[-1].schedule, n), *extra))
            else:
                tried = (*default_starts(n), *extra)
            result = optimize(theta, problem, tried, None, box, horizon=high)
            results.append(result)
            advance(f"cycle {n} d: {result.status}, {result.egg_mass_mg.mean():.1f} mg, "
                    f"objective {result.objective:.6g}, {result.solve_seconds:.1f} s")
    return CycleSearch(tuple(results), feed_cost)


def _best_start(settings: OCPSettings, theta: np.ndarray, starts: tuple[Schedule, ...]
                ) -> tuple[Schedule]:
    """The start of the lowest risk measure on ``theta`` (simulated, no solve)."""
    run = BatchSimulator(settings.n_days).run
    values = [risk_measure(settings.judge(start, theta, run)[0], settings.mode, settings.alpha)
              for start in starts]
    return (starts[int(np.nanargmin(values))],)


@dataclass(frozen=True)
class FeedCosts(Settings):
    """What each feed costs per stocked cage-day (``--feed auto``), in EUR.

    Assumed defaults for a cage of 1,000 flies offered about 20 mL a day; set your own.
    Under the profit objective a euro is a euro; under the paper's, a euro weighs what the
    egg mass it buys weighs (S per g of eggs at ``egg_value_eur_per_g``).
    """

    none: float = option(0.0, "cost of no feed", minimum=0.0, unit="EUR per cage-day",
                         flag="--cost-none")
    water: float = option(0.001, "cost of water (tap water, a drinker's share)",
                          minimum=0.0, unit="EUR per cage-day", flag="--cost-water")
    agar: float = option(0.01, "cost of agar gel (about 1.5 % agar at 30 EUR/kg)",
                         minimum=0.0, unit="EUR per cage-day", flag="--cost-agar")
    milk: float = option(0.02, "cost of milk (about 1 EUR/L)", minimum=0.0,
                         unit="EUR per cage-day", flag="--cost-milk")

    def objective_units(self, feed: str, settings: OCPSettings) -> float:
        """The cost of ``feed`` per stocked cage-day in the units of the OCP's objective."""
        eur = getattr(self, feed)
        if settings.objective == "profit":
            return eur
        return eur * settings.weights.S / settings.economics.egg_value_eur_per_g
