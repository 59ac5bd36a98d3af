"""A new cage's census under the posterior: its likelihood with the cage's own effect
integrated out.

What the next cage's data say about the parameters is ``p(y | theta) = int p(y | theta,
exp(sd z)) phi(z) dz``: the cage's fecundity effect is its own, unknown, drawn from the
population the posterior's ``cage_sd`` describes. The design step weights posterior draws by
it (the value of an experiment, SPEC section 10) and leave-one-cage-out scores a model by it
(SPEC section 11), so it lives here once.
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


def experiment_of(design: ExperimentDesign, observed: np.ndarray) -> Experiment:
    """The census a design records: ``observed`` (days + 1, 3) or NaN (the blank sheet)."""
    return Experiment(design.name, design.cage, design.schedule, *np.asarray(observed).T)


@dataclass(frozen=True)
class EffectIntegral:
    """A new cage's census likelihood under each draw with its own cage effect integrated
    out: ``log int L(y | theta_i, exp(sd_i z)) phi(z) dz``.

    The census is simulated at ``nodes`` effects z in [-4.5, 4.5] per draw (once per
    design, whatever the outcome); for an outcome the log-likelihood at the nodes is
    interpolated by a cubic spline in z (it is close to a parabola: the eggs scale with the
    effect) and integrated with the normal density on a grid of 0.01 (14 days of eggs pin a
    cage's effect to a tenth of its prior sd: Monte Carlo over the prior misses that peak).
    Draws without cage effects (a pooled calibration) have one node, the likelihood itself.
    """

    design: ExperimentDesign
    levels: np.ndarray  # (draws, nodes, stacked census measurements)
    z: np.ndarray  # (nodes,)

    @classmethod
    def of(cls, design: ExperimentDesign, draws: ParameterDraws, params: ParameterSet,
           nodes: int, threads: int = DEFAULT_THREADS) -> EffectIntegral:
        z = np.linspace(-4.5, 4.5, nodes) if draws.cage_sd is not None else np.zeros(1)
        each = np.repeat(np.arange(len(draws)), z.size)
        cages = draws.subset(each).with_cage_effects(np.tile(z, len(draws)), draws.source)
        states = BatchSimulator(design.schedule.n_days, threads=threads).run(
            cages.theta(params, design.cage), design.schedule)
        return cls(design, measure(states).reshape(len(draws), z.size, -1), z)

    def log_likelihood(self, observed: np.ndarray, egg_sigma_log: np.ndarray,
                       death_dispersion: np.ndarray | None = None) -> np.ndarray:
        """(draws,) for one outcome ``observed`` (days + 1, 3; blank cells NaN), with each
        draw's noise scale (and, for beta-binomial deaths, dispersion)."""
        exp = experiment_of(self.design, observed)
        pairs = ObservationPairs.of(CensusData((exp,), source=exp.name))
        nodes = self.z.size
        rho = None if death_dispersion is None else np.repeat(death_dispersion[:, None], nodes, 1)
        at_nodes = pairs.log_likelihood(self.levels, np.repeat(egg_sigma_log[:, None], nodes, 1),
                                        rho)
        if nodes == 1:
            return np.where(np.isfinite(at_nodes[:, 0]), at_nodes[:, 0], -np.inf)
        # A node the model cannot produce (-inf) would break the spline: floor it far below
        # the others (its weight is nil either way).
        finite = np.where(np.isfinite(at_nodes), at_nodes, np.nan)
        floor = np.nanmin(finite, axis=1, keepdims=True) - 1e3
        whole = np.isfinite(finite).all(axis=1)
        at_nodes = np.where(np.isfinite(finite), finite, np.nan_to_num(floor, nan=-1e300))
        grid = np.arange(self.z[0], self.z[-1] + 1e-9, 0.01)
        fine = CubicSpline(self.z, at_nodes, axis=1)(grid)
        # A spline overshoots next to such a step (by ~100 nats in a test): linear there.
        for i in np.flatnonzero(~whole):
            fine[i] = np.interp(grid, self.z, at_nodes[i])
        log_prior = stats.norm.logpdf(grid) + np.log(0.01)
        out = logsumexp(fine + log_prior, axis=1)
        return np.where(np.isfinite(out), out, -np.inf)
