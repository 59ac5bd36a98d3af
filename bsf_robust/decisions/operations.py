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
(:class:`control.ScheduleOptimizer`). An N that IPOPT fails on from every start is kept in
the table as failed and the next N starts from the last optimum found: one hard N does not
end a search whose other lengths plan well.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np

from ..core.errors import InputError, NumericalError
from ..core.progress import steps
from ..core.settings import Settings, option
from ..model.schedule import Schedule
from ..model.simulate import BatchSimulator
from .control import (
    MODEL_BOX,
    ControlBox,
    OCPResult,
    OCPSettings,
    default_starts,
    optimize,
    risk_measure,
)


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
class FailedCycle:
    """A cycle length IPOPT failed on from every start, with the error's message as its
    status: the search records it and goes on, so the table shows which N could not be
    planned instead of the search ending there."""

    settings: OCPSettings
    status: str
    success: ClassVar[bool] = False  # as an OCPResult's, for the table and best()


#: The numbers of a cycle length's line in ``summary.json`` (None where the N failed).
PLAN_KEYS = ("objective", "objective_per_cage_day", "egg_mass_mg", "egg_mass_per_cage_day",
             "iterations", "solve_seconds", "schedule")


@dataclass(frozen=True)
class CycleSearch:
    """The N-day optimum of every cycle length N = MIN..MAX, and the best N per turnaround.

    ``feed_cost``: the feed's cost per stocked cage-day in objective units
    (:meth:`FeedCosts.objective_units`).
    """

    results: tuple[OCPResult | FailedCycle, ...]
    feed_cost: float = 0.0

    @property
    def cycle_days(self) -> np.ndarray:
        return np.array([r.settings.n_days for r in self.results])

    def _per_cycle(self, value: Callable[[OCPResult], float]) -> np.ndarray:
        """``value`` of every N's optimum, NaN where the N failed."""
        return np.array([np.nan if isinstance(r, FailedCycle) else value(r)
                         for r in self.results])

    def objective_per_cage_day(self, turnaround_days: int) -> np.ndarray:
        """J(N) of every N (lower is better; NaN where the N failed)."""
        n = self.cycle_days
        objective = self._per_cycle(lambda r: r.objective)
        return (objective + self.feed_cost * n) / (n + turnaround_days)

    def egg_mass_per_cage_day(self, turnaround_days: int) -> np.ndarray:
        """Mean over the scenarios of ``m_e(t_N) / (N + D)``, in mg per cage-day."""
        return self._per_cycle(lambda r: r.egg_mass_mg.mean()) / (
            self.cycle_days + turnaround_days)

    def best(self, turnaround_days: int) -> int:
        """Index of the best converged N (the shortest of equals)."""
        values = self.objective_per_cage_day(turnaround_days)
        values = np.where([r.success for r in self.results], values, np.inf)
        if not np.isfinite(values).any():
            raise NumericalError("no cycle length converged")
        return int(np.argmin(values))

    def rows(self, turnaround_days: int) -> list[dict]:
        """Every N's line of ``summary.json``: its status, J(N), eggs and plan (the schedule,
        so any N can be run or checked, not only the best). A failed N's numbers are None:
        JSON has no NaN."""
        best = self.best(turnaround_days)
        per_day = self.objective_per_cage_day(turnaround_days)
        eggs = self.egg_mass_per_cage_day(turnaround_days)
        rows = []
        for k, r in enumerate(self.results):
            schedule = None if isinstance(r, FailedCycle) else {
                "temperature_c": r.schedule.temperature_c.tolist(),
                "light_h": r.schedule.light_h.tolist()}
            numbers = (None,) * len(PLAN_KEYS) if schedule is None else (
                r.objective, float(per_day[k]), float(r.egg_mass_mg.mean()), float(eggs[k]),
                r.iterations, r.solve_seconds, schedule)
            rows.append({"cycle_days": r.settings.n_days, "solver_status": r.status,
                         "success": r.success, "best": k == best}
                        | dict(zip(PLAN_KEYS, numbers, strict=True)))
        return rows


def search_cycles(theta: np.ndarray, settings: OCPSettings, cycle: tuple[int, int],
                  starts: Callable[[int], tuple[Schedule, ...]] | None = None,
                  feed_cost: float = 0.0, box: ControlBox = MODEL_BOX,
                  progress: Callable[[str], None] | None = None) -> CycleSearch:
    """The optimum of every cycle length in ``cycle`` for the scenarios ``theta``: N = MIN
    from the default starts, each later N from the better (by its objective on ``theta``)
    of its neighbour's optimum extended by a day and ``starts(N)`` (e.g. the nominal cycle's
    optimum at N): one solve per N, and never worse than either start. An N that fails is
    recorded (:class:`FailedCycle`) and the next starts from the last optimum found (from the
    default starts while there is none); raises :class:`NumericalError` if every N fails."""
    if box.applied is not None:
        raise InputError("a cycle search plans whole cycles: it cannot start from days "
                         "already applied (replan with a fixed --days instead)")
    low, high = cycle
    results: list[OCPResult | FailedCycle] = []
    last: OCPResult | None = None
    with steps(progress, high - low + 1, f"{settings.mode} cycle lengths") as advance:
        for n in range(low, high + 1):
            problem = cycle_settings(settings, n)
            extra = tuple(starts(n)) if starts else ()
            fallback = (*default_starts(n), *extra)
            tried = fallback if last is None else _best_start(
                problem, theta, (extend(last.schedule, n), *extra))
            try:
                try:
                    last = optimize(theta, problem, tried, None, box, horizon=high)
                except NumericalError:
                    if tried == fallback:
                        raise
                    # One start failed: the default ones before giving the N up.
                    last = optimize(theta, problem, fallback, None, box, horizon=high)
            except NumericalError as err:
                results.append(FailedCycle(problem, str(err)))
                advance(f"cycle {n} d: failed ({err}), going on")
                continue
            results.append(last)
            advance(f"cycle {n} d: {last.status}, {last.egg_mass_mg.mean():.1f} mg, "
                    f"objective {last.objective:.6g}, {last.solve_seconds:.1f} s")
    if last is None:
        raise NumericalError(f"every cycle length of --cycle {low}:{high} failed; {low} d: "
                             f"{results[0].status}")
    return CycleSearch(tuple(results), feed_cost)


def _best_start(settings: OCPSettings, theta: np.ndarray, starts: tuple[Schedule, ...]
                ) -> tuple[Schedule]:
    """The start of the lowest risk measure on ``theta`` (simulated, no solve); all of them
    where none simulates to a finite value (states that overflow: IPOPT says so per start)."""
    run = BatchSimulator(settings.n_days).run
    values = np.array([risk_measure(settings.judge(start, theta, run)[0], settings.mode,
                                    settings.alpha) for start in starts])
    if not np.isfinite(values).any():
        return starts
    return (starts[int(np.nanargmin(np.where(np.isfinite(values), values, np.nan)))],)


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
