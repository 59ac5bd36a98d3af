"""Model criticism (SPEC section 11): which observation model and which cage structure the
census supports, scored by how well each predicts data it was not fitted to.

Two scores, both expected log predictive densities (elpd, nats; larger is better):

* PSIS-LOO over census cells (``az.loo`` on ``log_likelihood["census"]``, one value per
  experiment and day): one calibration per model, Pareto-smoothed importance sampling for the
  rest. A census is a time series per cage: leaving one day out keeps its neighbours, which
  carry most of what that day says (the survivors of day d are counted from day d - 1's), so
  cell-wise LOO scores how well a model fills a gap, and is optimistic about a new cage.
* Leave-one-cage-out (LOCO), by refits: the census without cage c calibrated anew, and
  ``log p(y_c | census without c)`` estimated from the refit's draws with cage c's own
  effect integrated out (:class:`~bsf_robust.inference.predictive.EffectIntegral`): the
  score of the next cage, which is what a plan is for. Its unit is the cage, so its SE
  rests on few terms.

``se`` and ``dse`` follow ArviZ (``sqrt(n var)`` of the pointwise terms and of their
differences to the best model).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import logsumexp

from ..core.errors import InputError
from ..model.census import CensusData, Experiment, ExperimentDesign
from ..model.observation import LIKELIHOODS, ObservationNoise, measure
from ..model.parameters import ParameterSet
from ..model.simulate import BatchSimulator
from .posterior import ParameterDraws, noise_draws
from .predictive import EffectIntegral
from .priors import CalibrationSettings

#: Pareto k-hat above which ArviZ calls a PSIS-LOO term unreliable.
HIGH_KHAT = 0.7


@dataclass(frozen=True)
class ModelVariant:
    """One model of :func:`variants`: deaths' distribution and whether cages differ."""

    name: str
    likelihood: str
    cage_effects: bool

    def settings(self, base: CalibrationSettings) -> CalibrationSettings:
        return replace(base, likelihood=self.likelihood, cage_effects=self.cage_effects)


#: The models ``compare`` calibrates by default: each likelihood with and without cage
#: effects ("pooled": one fecundity for every cage).
VARIANTS: tuple[ModelVariant, ...] = tuple(
    ModelVariant(f"{lik}{'' if cages else '-pooled'}", lik, cages)
    for lik in LIKELIHOODS for cages in (True, False))
#: From the simplest: the model to prefer among those a score cannot tell apart (fewer
#: parameters: pooled before cage effects, binomial before beta-binomial).
SIMPLEST_FIRST = ("binomial-pooled", "binomial", "beta-binomial-pooled", "beta-binomial")


def variants(names: tuple[str, ...]) -> tuple[ModelVariant, ...]:
    """The variants named (at least two, each once)."""
    known = {v.name: v for v in VARIANTS}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise InputError(f"--models: unknown model(s) {', '.join(unknown)} (expected "
                         f"{', '.join(known)})")
    if len(set(names)) < 2 or len(set(names)) != len(names):
        raise InputError("--models: name at least two different models, each once")
    return tuple(known[n] for n in names)


def without(census: CensusData, name: str) -> CensusData:
    """The census without experiment ``name``."""
    kept = tuple(e for e in census if e.name != name)
    return CensusData(kept, census.provenance, f"{census.source} without {name}")


def held_out_score(exp: Experiment, idata, params: ParameterSet, nodes: int,
                   seed: int) -> dict:
    """What a posterior fitted without ``exp`` says of it: ``elpd``, the log of the mean
    over draws of its census likelihood with its own cage effect integrated out;
    ``khat``, the Pareto k of those likelihoods (above 0.7 the mean rests on a few draws
    and the estimate is noisy and biased low: more draws); and ``coverage90``, the share of
    its observations inside the 90 % band of the new-cage predictive (a fresh effect per
    draw, the observation noise)."""
    import arviz as az

    from .calibrate import band_coverage

    draws = ParameterDraws.from_idata(idata, "posterior")
    noise = noise_draws(idata.posterior)
    sigma, rho = noise.egg_sigma_log, noise.death_dispersion
    design = ExperimentDesign(exp.name, exp.cage, exp.schedule)
    observed = exp.observations().T
    log_l = EffectIntegral.of(design, draws, params, nodes).log_likelihood(observed, sigma, rho)
    rng = np.random.default_rng([seed, 13])
    cages = draws.with_cage_effects(rng.standard_normal(len(draws)), "new cages")
    states = BatchSimulator(exp.n_days).run(cages.theta(params, exp.cage), exp.schedule)
    predicted = ObservationNoise(missing_fraction=0.0).sample(
        measure(states), rng, sigma, blanks=False, death_dispersion=rho)
    finite = log_l[np.isfinite(log_l)]
    khat = float(az.psislw(finite - finite.max())[1]) if finite.size > 1 else float("inf")
    return {"elpd": float(logsumexp(log_l) - math.log(log_l.size)), "khat": khat,
            "coverage90": band_coverage(observed[None], predicted[:, None], 0.9)}


def loco_unit(variant: ModelVariant, held_out: str, census: CensusData,
              settings: CalibrationSettings, params: ParameterSet, nodes: int) -> dict:
    """One leave-one-cage-out refit: the census without ``held_out`` calibrated with the
    variant's settings, then :func:`held_out_score` of that cage (plus the refit's
    convergence, which a user should see beside the score)."""
    from .calibrate import calibrate

    clock = time.perf_counter()
    idata, diag, _, _ = calibrate(without(census, held_out), variant.settings(settings),
                                  params, progressbar=False)
    exp = next(e for e in census if e.name == held_out)
    return held_out_score(exp, idata, params, nodes, settings.seed) | {
        "max_r_hat": diag.max_r_hat, "divergences": diag.divergences,
        "seconds": time.perf_counter() - clock}


def observed_cells(idata):
    """An InferenceData whose ``log_likelihood["census"]`` holds the observed census cells
    only, on one ``cell`` dim (``experiment/day``): posterior.nc's (experiment, day) grid
    also has cells with nothing observed (days past a shorter experiment, a day whose three
    cells were all blank), whose 0 in every draw PSIS gives an infinite k-hat."""
    import arviz as az

    census = idata.log_likelihood["census"].stack(cell=("experiment", "day"))
    seen = (census != 0).any(dim=("chain", "draw")).values
    census = census.isel(cell=np.flatnonzero(seen))
    labels = [f"{e}/{d}" for e, d in zip(census["experiment"].values, census["day"].values,
                                         strict=True)]
    census = census.drop_vars(["cell", "experiment", "day"]).assign_coords(cell=labels)
    return az.InferenceData(posterior=idata.posterior,
                            log_likelihood=census.to_dataset(name="census"))


def loo_scores(idatas: dict[str, object]) -> dict[str, dict]:
    """PSIS-LOO over the observed census cells per model (``az.loo`` on ``census``,
    :func:`observed_cells`) and ArviZ's comparison (``az.compare``): elpd, se, elpd_diff,
    dse, pareto_k_max, n_high_k, p_loo, n."""
    import warnings

    import arviz as az

    with warnings.catch_warnings():
        # k-hat > 0.7 is reported (n_high_k), not warned about.
        warnings.filterwarnings("ignore", "Estimated shape parameter of Pareto")
        warnings.filterwarnings("ignore", "The inplace keyword", Warning)
        loo = {name: az.loo(observed_cells(idata), var_name="census", pointwise=True)
               for name, idata in idatas.items()}
        table = az.compare(loo, ic="loo")
    out = {}
    for name, result in loo.items():
        k = np.asarray(result.pareto_k).reshape(-1)
        out[name] = {"elpd": float(result.elpd_loo), "se": float(result.se),
                     "elpd_diff": float(table.loc[name, "elpd_diff"]),
                     "dse": float(table.loc[name, "dse"]), "p_loo": float(result.p_loo),
                     "pareto_k_max": float(np.nanmax(k)),
                     "n_high_k": int(np.sum(k > HIGH_KHAT)), "n": int(k.size)}
    return out


def pointwise_scores(pointwise: dict[str, np.ndarray]) -> dict[str, dict]:
    """elpd, se, elpd_diff and dse (ArviZ's conventions) from pointwise elpds per model,
    one term per unit (the same units in every model): LOCO's cages."""
    totals = {name: float(v.sum()) for name, v in pointwise.items()}
    best = max(totals, key=totals.get)
    out = {}
    for name, v in pointwise.items():
        n = v.size
        diff = pointwise[best] - v
        out[name] = {"elpd": totals[name], "se": float(math.sqrt(n * v.var())),
                     "elpd_diff": totals[best] - totals[name],
                     "dse": float(math.sqrt(n * diff.var())), "n": n}
    return out

