"""The update of a running cage's posterior from its census (SPEC section 9).

The census of one running cage (days 0..d observed; the climate of day d, the last row, is
the decision and is ignored) updates the posterior of the earlier cages. Fast path,
importance reweighting: draw i's weight is this cage's likelihood (the observation model,
:meth:`bsf_robust.model.observation.ObservationPairs.log_likelihood`) with its own cage
effect integrated by Monte Carlo, ``w_i = mean_m L(theta_i, u_im)``, ``u_im`` standard
normal (``--cage-effect-samples`` M per draw). The updated predictive of this cage is drawn
by sampling-importance-resampling: a draw by its weight, then its cage effect among M fresh
ones by their likelihoods (so copies of one draw are distinct cages). The effective sample
size ``(sum w)^2 / sum w^2`` is reported; below ``--min-ess`` the replanning stage
(:mod:`bsf_robust.workflow.stages.replanning`) recalibrates with the cage instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.special import logsumexp

from ..core.errors import InputError, NumericalError
from ..inference.posterior import ParameterDraws, noise_draws
from ..inference.priors import EGG_SIGMA_NAME
from ..model.census import CensusData, Experiment
from ..model.observation import OBSERVED_COLUMNS, NoiseDraws, ObservationPairs, measure
from ..model.parameters import Cage, ParameterSet
from ..model.schedule import Schedule
from ..model.simulate import DEFAULT_THREADS, BatchSimulator
from .control import EGG


@dataclass(frozen=True)
class Update:
    """The posterior predictive of the running cage after seeing its census."""

    draws: ParameterDraws  # this cage's parameters, cage effect applied
    method: str  # "importance" or "calibration"
    effective_sample_size: float
    draws_in_posterior: int
    #: The normalised importance weight of each posterior draw (the fast path's), or None.
    weights: np.ndarray | None = None

    def summary(self) -> dict:
        return {"method": self.method, "effective_sample_size": self.effective_sample_size,
                "posterior_draws": self.draws_in_posterior, "source": self.draws.source}


def running_cage(census: CensusData, name: str | None, n_days: int) -> Experiment:
    """The running cage of a census file, checked against the horizon."""
    names = [e.name for e in census]
    if name is None:
        if len(names) > 1:
            raise InputError(f"the census holds {len(names)} experiments ({', '.join(names)}): "
                             "choose the running cage with --experiment", census.source)
        name = names[0]
    if name not in names:
        raise InputError(f"experiment '{name}' is not in the census (it has "
                         f"{', '.join(names)})", census.source)
    exp = census.experiments[names.index(name)]
    if exp.n_days >= n_days:
        raise InputError(f"experiment '{name}' has days 0..{exp.n_days} observed: nothing is "
                         f"left to plan in a {n_days}-day horizon (--days)", census.source)
    return exp


def cage_log_likelihood(exp: Experiment, draws: ParameterDraws, params: ParameterSet,
                        noise: NoiseDraws, threads: int = DEFAULT_THREADS) -> np.ndarray:
    """log L of the running cage's census under each draw (its cage effect applied) with
    that draw's ``noise``, the draws simulated over ``threads``."""
    pairs = ObservationPairs.of(CensusData((exp,), source=exp.name))
    states = BatchSimulator(exp.n_days, threads=threads).run(draws.theta(params, exp.cage),
                                                             exp.schedule)
    levels = measure(states).reshape(len(draws), -1)  # day-major, as ObservationPairs
    return pairs.log_likelihood(levels, noise.egg_sigma_log, noise.death_dispersion)


def importance_update(exp: Experiment, draws: ParameterDraws, noise: NoiseDraws,
                      params: ParameterSet, samples: int, seed: int,
                      threads: int = DEFAULT_THREADS) -> Update:
    """The fast path: posterior draws reweighted by this cage's likelihood under each
    draw's ``noise``, its own cage effect integrated over ``samples`` standard-normal
    effects per draw (simulated over ``threads``)."""
    n = len(draws)
    rng = np.random.default_rng([seed, 9])
    each = np.repeat(np.arange(n), samples)

    def loglik(rows: ParameterDraws, rows_noise: NoiseDraws, z: np.ndarray) -> np.ndarray:
        """log L of draw i of ``rows`` as the cage with effect z[i, m]: (n, samples)."""
        cages = rows.subset(each).with_cage_effects(z.ravel(), draws.source)
        return cage_log_likelihood(exp, cages, params, rows_noise.subset(each),
                                   threads).reshape(n, samples)

    log_w = logsumexp(_finite(loglik(draws, noise, rng.standard_normal((n, samples)))),
                      axis=1) - np.log(samples)
    if not np.isfinite(log_w).any():
        raise NumericalError(f"no posterior draw can produce the census of '{exp.name}' "
                             "(every weight is zero): check the census, or recalibrate")
    weights = np.exp(log_w - log_w.max())
    weights /= weights.sum()
    ess = float(1.0 / (weights ** 2).sum())
    # Sampling-importance-resampling: a draw by its weight, then its cage effect among
    # `samples` fresh ones by their likelihood (a row with none finite: uniformly).
    chosen = rng.choice(n, size=n, p=weights)
    z = rng.standard_normal((n, samples))
    fresh = draws.subset(chosen)
    ll = _finite(loglik(fresh, noise.subset(chosen), z))
    ll = np.where(np.isfinite(ll).any(axis=1, keepdims=True), ll, 0.0)
    p = np.exp(ll - ll.max(axis=1, keepdims=True))
    pick = np.array([rng.choice(samples, p=row / row.sum()) for row in p])
    updated = fresh.with_cage_effects(
        z[np.arange(n), pick],
        f"{draws.source}, updated with '{exp.name}' days 0..{exp.n_days} (importance "
        f"reweighting, effective sample size {ess:.0f})")
    return Update(updated, "importance", ess, n, weights)


def _finite(log_likelihood: np.ndarray) -> np.ndarray:
    """Log-likelihoods with NaN and +inf (a draw whose states overflow) as -inf: such a
    draw cannot have produced the census, so its weight is 0 (one NaN would make every
    normalised weight NaN)."""
    return np.where(np.isfinite(log_likelihood), log_likelihood, -np.inf)




def updated_centre(draws: ParameterDraws, params: ParameterSet) -> ParameterSet:
    """The parameter set at the centre of the updated draws (their mean: the importance
    weights' centre, since the resampled draws carry equal weight), the running cage's
    effect on k_ovi included. Raises :class:`NumericalError` where that mean is no valid
    parameter set (the set of positive Logan curves is not convex)."""
    centre = dict(zip(draws.names, draws.values.mean(axis=0).tolist(), strict=True))
    try:
        return params.with_values(centre)
    except InputError as err:
        raise NumericalError(f"the updated posterior's centre is not a valid parameter set "
                             f"({err}): replan with --mode cvar or mean") from None


def load_posterior(path: Path) -> tuple[ParameterDraws, NoiseDraws, object]:
    """Draws, their observation noise (egg noise scale; the deaths' dispersion of a
    beta-binomial posterior) and the InferenceData of a ``posterior.nc``."""
    path = path / "posterior.nc" if path.is_dir() else path
    idata = ParameterDraws.read_idata(path)
    draws = ParameterDraws.from_idata(idata, str(path))
    if EGG_SIGMA_NAME not in idata.posterior:
        raise InputError(f"the posterior has no {EGG_SIGMA_NAME}: replanning needs a "
                         "calibrated posterior (bsf-robust calibrate)", str(path))
    return draws, noise_draws(idata.posterior), idata


def final_egg_mass(draws: ParameterDraws, params: ParameterSet, cage: Cage,
                    schedule: Schedule) -> np.ndarray:
    states = BatchSimulator(schedule.n_days).run(draws.theta(params, cage), schedule)
    return states[:, -1, EGG]


def band(values: np.ndarray) -> dict:
    return {"mean": float(values.mean()), "p05": float(np.quantile(values, 0.05)),
            "p95": float(np.quantile(values, 0.95))}


def census_of(idata) -> CensusData | None:
    """The census a posterior was calibrated on, from its observed and constant data; None
    for a posterior file without them."""
    if not {"observed_data", "constant_data"} <= set(idata.groups()):
        return None
    obs, const = idata.observed_data, idata.constant_data
    experiments = []
    for e, name in enumerate(const["experiment"].values):
        temps = const["temperature_c"].values[e]
        n_days = int(np.isfinite(temps).sum())
        columns = {c: obs[c].values[e, : n_days + 1] for c in OBSERVED_COLUMNS}
        cage = Cage(str(const["feed"].values[e]), float(const["n_female_0"].values[e]),
                    float(const["n_male_0"].values[e]))
        experiments.append(Experiment(str(name), cage,
                                      Schedule(temps[:n_days],
                                               const["light_h"].values[e, :n_days]),
                                      **columns))
    return CensusData(tuple(experiments), source="posterior.nc")


