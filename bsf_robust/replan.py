"""Replanning a running cage from its census (SPEC section 9).

The census of one running cage (days 0..d observed; the climate of day d, the last row, is
the decision and is ignored) updates the posterior of the earlier cages:

* fast path, importance reweighting: draw i's weight is this cage's likelihood (the
  observation model, :meth:`bsf_robust.observation.ObservationPairs.log_likelihood`) with
  its own cage effect integrated by Monte Carlo, ``w_i = mean_m L(theta_i, u_im)``, ``u_im``
  standard normal (``--cage-effect-samples`` M per draw). The updated predictive of this
  cage is drawn by sampling-importance-resampling: a draw by its weight, then its cage
  effect among M fresh ones by their likelihoods (so copies of one draw are distinct cages).
  The effective sample size ``(sum w)^2 / sum w^2`` is reported.
* full update: when that effective sample size is below ``--min-ess``, the calibration is
  rerun (with the earlier calibration's settings, from ``posterior.nc``'s manifest) on the
  earlier census, which ``posterior.nc`` carries, plus this cage; this cage's own posterior
  (its cage effect) is the update.

Then days d..N-1 are re-optimised by the same planning stage as ``optimize``
(:func:`bsf_robust.stages.run_optimize`) with the observed days applied
(:class:`bsf_robust.control.ControlBox`): every scenario's state at day d is its own
simulation through the observed days, i.e. the updated predictive, not a reset.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.special import logsumexp

from .artefacts import MANIFEST, Manifest
from .control import EGG, MODES, OCPSettings
from .data import CensusData, Experiment
from .errors import InputError, NumericalError
from .observation import OBSERVED_COLUMNS, ObservationPairs, measure
from .parameters import Cage, CageOptions, ParameterSet
from .posterior import ParameterDraws
from .priors import EGG_SIGMA_NAME, CalibrationSettings
from .schedule import Schedule
from .settings import from_dict, group, option, to_dict
from .simulate import BatchSimulator
from .stages import OptimizeSettings, PlanArtefact, Progress, _say, run_optimize


@dataclass(frozen=True)
class ReplanOCPSettings(OCPSettings):
    """The OCP of a replan: a scenario mode by default, since the point of the update is
    the running cage's own predictive (its spread included)."""

    mode: str = option("cvar", "cvar (at --alpha), mean, worst: one schedule over S new "
                       "cages of the updated posterior; nominal: its centre (the updated "
                       "draws' mean), never the parameter set", choices=MODES)


@dataclass(frozen=True)
class ReplanSettings(OptimizeSettings):
    """Replan the remaining days of a running cage (SPEC section 9): the plan's options as
    ``optimize`` (the cage's feed and N0 come from its census), and the update's."""

    ocp: ReplanOCPSettings = group(ReplanOCPSettings, "problem")
    experiment: str | None = option(None, "the running cage in the census file (needed when "
                                    "it holds several)", metavar="NAME")
    cage_effect_samples: int = option(32, "cage effects per posterior draw over which the "
                                      "fast update integrates", minimum=1, metavar="M")
    min_ess: float = option(200.0, "effective sample size of the fast update below which "
                            "the posterior is recalibrated with this cage (NUTS)",
                            minimum=1.0, metavar="ESS")

    def __post_init__(self):
        super().__post_init__()
        if self.cycle is not None or self.ocp.cage_starts != (0,):
            raise InputError("replan plans the running cage's remaining days: --cycle and "
                             "--cage-starts are for optimize")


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
                        egg_sigma_log: np.ndarray) -> np.ndarray:
    """log L of the running cage's census under each draw (its cage effect applied)."""
    pairs = ObservationPairs.of(CensusData((exp,), source=exp.name))
    states = BatchSimulator(exp.n_days).run(draws.theta(params, exp.cage), exp.schedule)
    levels = measure(states).reshape(len(draws), -1)  # day-major, as ObservationPairs
    return pairs.log_likelihood(levels, egg_sigma_log)


def importance_update(exp: Experiment, draws: ParameterDraws, egg_sigma_log: np.ndarray,
                      params: ParameterSet, samples: int, seed: int) -> Update:
    """The fast path: posterior draws reweighted by this cage's likelihood, its own cage
    effect integrated over ``samples`` standard-normal effects per draw."""
    n = len(draws)
    rng = np.random.default_rng([seed, 9])
    each = np.repeat(np.arange(n), samples)

    def loglik(rows: ParameterDraws, sigma: np.ndarray, z: np.ndarray) -> np.ndarray:
        """log L of draw i of ``rows`` as the cage with effect z[i, m]: (n, samples)."""
        cages = rows.subset(each).with_cage_effects(z.ravel(), draws.source)
        return cage_log_likelihood(exp, cages, params, sigma[each]).reshape(n, samples)

    log_w = logsumexp(_finite(loglik(draws, egg_sigma_log, rng.standard_normal((n, samples)))),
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
    ll = _finite(loglik(fresh, egg_sigma_log[chosen], z))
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


def replan(settings: ReplanSettings, census: CensusData, posterior: Path,
           params: ParameterSet, provenance: dict[str, str],
           progress: Progress = None) -> PlanArtefact:
    """Update the posterior with the running cage, then re-optimise its remaining days on
    the updated posterior (its new cages in a scenario mode, its centre in nominal mode)."""
    exp = running_cage(census, settings.experiment, settings.ocp.n_days)
    if exp.cage.n_female_0 != exp.cage.n_male_0:
        raise InputError(f"experiment '{exp.name}' starts with {exp.cage.n_female_0:g} "
                         f"females and {exp.cage.n_male_0:g} males: replanning needs equal "
                         "numbers (the plan's --n0)", census.source)
    draws, sigma, idata = load_posterior(posterior)
    if exp.name in [e.name for e in census_of(idata)]:
        # Its census would count twice: once in the posterior, once in the update.
        raise InputError(f"experiment '{exp.name}' is already in the posterior's census: "
                         "name the running cage differently", census.source)
    valid = np.flatnonzero(draws.valid(params))
    draws, sigma = draws.subset(valid), sigma[valid]
    _say(progress, f"updating {len(draws)} posterior draws with '{exp.name}' days "
                   f"0..{exp.n_days} ({settings.cage_effect_samples} cage effects each)")
    try:
        update = importance_update(exp, draws, sigma, params, settings.cage_effect_samples,
                                   settings.seed)
        _say(progress, f"importance reweighting: effective sample size "
                       f"{update.effective_sample_size:.0f} of {len(draws)}")
    except NumericalError as err:  # no draw can produce the census: the full update may
        _say(progress, f"importance reweighting failed ({err})")
        update = Update(draws, "importance", 0.0, len(draws))
    if update.effective_sample_size < settings.min_ess:
        _say(progress, f"below --min-ess {settings.min_ess:g}: recalibrating with this "
                       "cage (NUTS) ...")
        update = _recalibrate(exp, census, idata, posterior, params, settings, update,
                              progress)
    plan_settings = replace(settings, cage=CageOptions(exp.cage.feed, exp.cage.n_female_0))
    # The updated centre stands in for the parameter set everywhere a plan uses one: the
    # nominal plan and the nominal warm start of a scenario plan (the draws override the
    # rest of it in the scenarios).
    artefact = run_optimize(plan_settings, updated_centre(update.draws, params),
                            update.draws, provenance, progress, applied=exp.schedule)
    schedule = artefact.schedule
    updated = _final_egg_mass(update.draws, params, exp.cage, schedule)
    before = _final_egg_mass(draws.new_cages(settings.seed, stream=4), params, exp.cage,
                             schedule)
    summary = artefact.summary | {
        "replanned_from_day": exp.n_days, "experiment": exp.name,
        "predicted_egg_mass_mg": _band(updated),
        "prior_predicted_egg_mass_mg": _band(before),
        "update": update.summary()}
    if settings.ocp.mode == "nominal":
        summary["scenario_source"] = f"centre (mean) of {update.draws.source}"
    manifest = Manifest("replan", to_dict(settings), provenance)
    return PlanArtefact(manifest, artefact.figures, summary, schedule)


def updated_centre(draws: ParameterDraws, params: ParameterSet) -> ParameterSet:
    """The parameter set at the centre of the updated draws (their mean: the importance
    weights' centre, since the resampled draws carry equal weight), the running cage's
    effect on k_ovi included."""
    centre = dict(zip(draws.names, draws.values.mean(axis=0).tolist(), strict=True))
    try:
        return params.with_values(centre)
    except InputError as err:
        raise NumericalError(f"the updated posterior's centre is not a valid parameter set "
                             f"({err}): replan with --mode cvar or mean") from None


def load_posterior(path: Path):
    """Draws, their egg noise scale and the InferenceData of a ``posterior.nc``."""
    path = path / "posterior.nc" if path.is_dir() else path
    idata = ParameterDraws.read_idata(path)
    draws = ParameterDraws.from_idata(idata, str(path))
    if EGG_SIGMA_NAME not in idata.posterior:
        raise InputError(f"the posterior has no {EGG_SIGMA_NAME}: replanning needs a "
                         "calibrated posterior (bsf-robust calibrate)", str(path))
    return draws, idata.posterior[EGG_SIGMA_NAME].values.reshape(-1), idata


def _final_egg_mass(draws: ParameterDraws, params: ParameterSet, cage: Cage,
                    schedule: Schedule) -> np.ndarray:
    states = BatchSimulator(schedule.n_days).run(draws.theta(params, cage), schedule)
    return states[:, -1, EGG]


def _band(values: np.ndarray) -> dict:
    return {"mean": float(values.mean()), "p05": float(np.quantile(values, 0.05)),
            "p95": float(np.quantile(values, 0.95))}


def census_of(idata) -> CensusData:
    """The census a posterior was calibrated on, from its observed and constant data."""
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


def _recalibrate(exp: Experiment, census: CensusData, idata, posterior: Path,
                 params: ParameterSet, settings: ReplanSettings, fast: Update,
                 progress: Progress) -> Update:
    """The full update: the earlier calibration rerun on its census plus this cage."""
    from .stages import run_calibrate

    folder = posterior if posterior.is_dir() else posterior.parent
    earlier = CalibrationSettings()
    if (folder / MANIFEST).exists():
        earlier = from_dict(CalibrationSettings, Manifest.read(folder).settings)
    history = census_of(idata)
    combined = CensusData((*history, exp), source=f"{folder} + {census.source}")
    result = run_calibrate(replace(earlier, seed=settings.seed), combined, params,
                           {}, progressbar=False, progress=progress)
    draws = result.draws().for_experiment(exp.name)
    draws = replace(draws, source=f"recalibrated with '{exp.name}' days 0..{exp.n_days} "
                                  f"(fast update's effective sample size "
                                  f"{fast.effective_sample_size:.0f})")
    return Update(draws, "calibration", fast.effective_sample_size, len(draws))
