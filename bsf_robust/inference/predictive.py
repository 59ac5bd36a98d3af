"""A new cage's census under the posterior: its likelihood with the cage's own effect
integrated out.

What the next cage's data say about the parameters is ``p(y | theta) = int p(y | theta,
exp(sd z)) phi(z) dz``: the cage's fecundity effect is its own, unknown, drawn from the
population the posterior's ``cage_sd`` describes. The design step weights posterior draws by
it (the value of an experiment, SPEC section 10), leave-one-cage-out scores a model by it
(SPEC section 11), and replanning weights the draws by it and draws the running cage's effect
from its exact conditional ``p(z | y, theta) ~ p(y | theta, exp(sd z)) phi(z)`` (SPEC section
9), so it lives here once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import stats
from scipy.interpolate import CubicSpline
from scipy.special import logsumexp

from ..model.census import CensusData, Experiment, ExperimentDesign
from ..model.observation import ObservationPairs, measure
from ..model.parameters import ParameterSet
from ..model.simulate import DEFAULT_THREADS, BatchSimulator
from .posterior import ParameterDraws

#: The step in z of the grid the spline is integrated on (and a cage's effect drawn from):
#: a tenth of the posterior sd (about 0.1 in z) to which 14 days of eggs pin an effect.
GRID_STEP = 0.01


def experiment_of(design: ExperimentDesign, observed: np.ndarray) -> Experiment:
    """The census a design records: ``observed`` (days + 1, 3) or NaN (the blank sheet)."""
    return Experiment(design.name, design.cage, design.schedule, *np.asarray(observed).T)


#: The effects' reach in prior sd: a census of many cages pins cage_sd (0.12, say), and a
#: cage at 0.4 of the usual fecundity then lies 7.6 sd out; a grid ending at 4.5 piled its
#: effect at the edge (+32 % in the review's check of a cage at 0.3, cage sd 0.15). The
#: log-likelihood is close to a parabola in z, so the spline's spacing (about 1.1 with 15
#: nodes) keeps it to a few thousandths of a nat.
Z_MAX = 8.0


@dataclass(frozen=True)
class EffectIntegral:
    """A new cage's census likelihood under each draw with its own cage effect integrated
    out: ``log int L(y | theta_i, exp(sd_i z)) phi(z) dz``.

    The census is simulated at ``nodes`` effects z in [-Z_MAX, Z_MAX] per draw (once per
    design, whatever the outcome); for an outcome the log-likelihood at the nodes is
    interpolated by a cubic spline in z (it is close to a parabola: the eggs scale with the
    effect) and integrated with the normal density on a grid of 0.01 (14 days of eggs pin a
    cage's effect to a tenth of its prior sd: Monte Carlo over the prior misses that peak).
    The same grid, normalised, is each draw's conditional of the effect given the census, from
    which :meth:`draw_effects` draws it. Draws without cage effects (a pooled calibration)
    have one node, the likelihood itself.
    """

    design: ExperimentDesign
    levels: np.ndarray  # (draws, nodes, stacked census measurements)
    z: np.ndarray  # (nodes,)

    @classmethod
    def of(cls, design: ExperimentDesign, draws: ParameterDraws, params: ParameterSet,
           nodes: int, threads: int = DEFAULT_THREADS) -> EffectIntegral:
        z = np.linspace(-Z_MAX, Z_MAX, nodes) if draws.cage_sd is not None else np.zeros(1)
        each = np.repeat(np.arange(len(draws)), z.size)
        cages = draws.subset(each).with_cage_effects(np.tile(z, len(draws)), draws.source)
        states = BatchSimulator(design.schedule.n_days, threads=threads).run(
            cages.theta(params, design.cage), design.schedule)
        return cls(design, measure(states).reshape(len(draws), z.size, -1), z)

    @property
    def grid(self) -> np.ndarray:
        """The effects z the likelihood is integrated over: steps of :data:`GRID_STEP`
        across the nodes (one node: z = 0 alone, draws without cage effects)."""
        if self.z.size == 1:
            return self.z
        return np.arange(self.z[0], self.z[-1] + 1e-9, GRID_STEP)

    def log_joint(self, observed: np.ndarray, egg_sigma_log: np.ndarray,
                  death_dispersion: np.ndarray | None = None) -> np.ndarray:
        """(draws, grid) ``log L(y | theta_i, exp(sd_i z)) phi(z) dz`` at each effect z of
        :attr:`grid` for one outcome ``observed`` (days + 1, 3; blank cells NaN), with each
        draw's noise scale (and, for beta-binomial deaths, dispersion); -inf where a draw
        cannot produce the outcome. Its sum over z is :meth:`log_likelihood`; normalised
        over z, draw i's exact conditional ``p(z | y, theta_i)`` (:meth:`draw_effects`)."""
        exp = experiment_of(self.design, observed)
        pairs = ObservationPairs.of(CensusData((exp,), source=exp.name))
        nodes = self.z.size
        rho = None if death_dispersion is None else np.repeat(death_dispersion[:, None], nodes, 1)
        at_nodes = pairs.log_likelihood(self.levels, np.repeat(egg_sigma_log[:, None], nodes, 1),
                                        rho)
        finite = np.isfinite(at_nodes)
        if nodes == 1:  # no effect to integrate: the likelihood itself (z = 0 has mass 1)
            return np.where(finite, at_nodes, -np.inf)
        # A node the model cannot produce (-inf) would break the spline: floor it far below
        # the others (its weight is nil either way); a draw with no finite node has none.
        floor = np.min(np.where(finite, at_nodes, np.inf), axis=1, keepdims=True) - 1e3
        at_nodes = np.where(finite, at_nodes, np.where(np.isfinite(floor), floor, 0.0))
        grid = self.grid
        fine = CubicSpline(self.z, at_nodes, axis=1)(grid)
        # A spline overshoots next to such a step (by ~100 nats in a test): linear there.
        for i in np.flatnonzero(~finite.all(axis=1)):
            fine[i] = np.interp(grid, self.z, at_nodes[i])
        joint = fine + stats.norm.logpdf(grid) + np.log(GRID_STEP)
        joint[~finite.any(axis=1)] = -np.inf
        return joint

    def log_likelihood(self, observed: np.ndarray, egg_sigma_log: np.ndarray,
                       death_dispersion: np.ndarray | None = None) -> np.ndarray:
        """(draws,) for one outcome ``observed`` (days + 1, 3; blank cells NaN), with each
        draw's noise scale (and, for beta-binomial deaths, dispersion): :meth:`log_joint`
        summed over the grid, -inf for a draw that cannot produce it."""
        return logsumexp(self.log_joint(observed, egg_sigma_log, death_dispersion), axis=1)

    def draw_effects(self, log_joint: np.ndarray, rows: np.ndarray,
                     rng: np.random.Generator) -> np.ndarray:
        """A cage effect z for each of ``rows`` (indices of draws of positive likelihood)
        from its exact conditional ``p(z | y, theta_i)``, proportional to ``exp(log_joint[i])``
        (:meth:`log_joint`): a grid cell by its probability, then uniformly within the cell
        (copies of one draw are distinct cages). Draws without cage effects: z = 0."""
        rows = np.asarray(rows)
        if self.z.size == 1:
            return np.zeros(rows.size)
        joint = log_joint[rows]
        cdf = np.cumsum(np.exp(joint - joint.max(axis=1, keepdims=True)), axis=1)
        cell = (cdf < rng.random(rows.size)[:, None] * cdf[:, -1:]).sum(axis=1)
        return self.grid[cell] + GRID_STEP * (rng.random(rows.size) - 0.5)
