"""Model criticism (SPEC section 11): leave-one-cage-out against a brute-force refit loop,
and ``compare`` in worlds whose observation model is known (slow: real calibrations)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats
from scipy.special import logsumexp

import bsf_robust.inference.calibrate as calibrate_module
from bsf_robust.core.errors import InputError
from bsf_robust.inference.criticism import (
    VARIANTS,
    held_out_score,
    loco_unit,
    pointwise_scores,
    variants,
    without,
)
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.model.census import CensusData, ExperimentDesign, World, synthesize
from bsf_robust.model.observation import ObservationNoise, ObservationPairs, measure
from bsf_robust.model.parameters import Cage, paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import BatchSimulator
from bsf_robust.workflow.cli import main

QUICK = CalibrationSettings(draws=100, tune=100, chains=2, seed=3, fixed_curves=True)


def _designs(n: int, days: int) -> tuple[ExperimentDesign, ...]:
    temps, feeds = (22.0, 27.0, 31.0, 25.0), ("water", "milk", "agar", "water")
    return tuple(ExperimentDesign(f"cage_{k}", Cage(feeds[k], 300, 300),
                                  Schedule.constant(temps[k], 14.0, days)) for k in range(n))


def test_scores_follow_arviz_conventions_and_models_are_named():
    """se = sqrt(n var) of the pointwise terms, dse the same of the differences to the
    best (ArviZ's compare); unknown or single models are one-line errors."""
    a, b = np.array([-10.0, -12.0, -9.0]), np.array([-11.0, -12.5, -9.5])
    scores = pointwise_scores({"a": a, "b": b})
    assert scores["a"]["elpd_diff"] == 0 and scores["b"]["elpd_diff"] == pytest.approx(2.0)
    assert scores["b"]["dse"] == pytest.approx(np.sqrt(3 * np.var(a - b)))
    assert scores["a"]["se"] == pytest.approx(np.sqrt(3 * np.var(a)))
    assert [v.name for v in VARIANTS] == ["binomial", "binomial-pooled", "beta-binomial",
                                          "beta-binomial-pooled"]
    with pytest.raises(InputError, match="unknown model"):
        variants(("binomial", "poisson"))
    with pytest.raises(InputError, match="at least two"):
        variants(("binomial",))


def test_compare_rejects_bad_input_with_one_line(tmp_path, capsys):
    out = tmp_path / "out"
    census = tmp_path / "census.csv"
    synthesize(_designs(1, 4), seed=1).save(census)
    assert main(["compare", "--data", str(census), "--out", str(out)]) == 2
    assert "at least two experiments" in capsys.readouterr().err
    assert main(["compare", "--data", str(census), "--out", str(out), "--likelihood",
                 "beta-binomial"]) == 2
    assert "per model" in capsys.readouterr().err.strip().splitlines()[-1]
    assert not out.exists()


@pytest.mark.slow
def test_leave_one_cage_out_is_the_brute_force_refit_loop(monkeypatch, paper):
    """Each held-out cage: the refit saw every cage but that one, and its score is
    log mean_s int p(y_c | theta_s, exp(sd_s z)) phi(z) dz computed by brute force (the
    census simulated on a fine grid of effects, no spline)."""
    census = synthesize(_designs(3, 6), paper, seed=5, cage_effects=np.array([0.8, 1.0, 1.2]))
    fits = {}
    real = calibrate_module.calibrate

    def recording(data, settings, base, progressbar=True):
        fits[tuple(e.name for e in data)] = result = real(data, settings, base, progressbar)
        return result

    monkeypatch.setattr(calibrate_module, "calibrate", recording)
    settings = CalibrationSettings(draws=20, tune=20, chains=2, seed=7, fixed_curves=True)
    variant = variants(("binomial", "binomial-pooled"))[0]
    z = np.linspace(-6, 6, 1201)
    for held in ("cage_0", "cage_2"):
        unit = loco_unit(variant, held, census, settings, paper, nodes=9)
        kept = tuple(e.name for e in without(census, held))
        assert held not in kept and len(kept) == 2
        idata = fits[kept][0]
        draws = ParameterDraws.from_idata(idata, "posterior")
        sigma = idata.posterior["egg_sigma_log"].values.reshape(-1)
        exp = next(e for e in census if e.name == held)
        pairs = ObservationPairs.of(CensusData((exp,)))
        each = np.repeat(np.arange(len(draws)), z.size)
        cages = draws.subset(each).with_cage_effects(np.tile(z, len(draws)), "grid")
        states = BatchSimulator(exp.n_days).run(cages.theta(paper, exp.cage), exp.schedule)
        log_l = pairs.log_likelihood(measure(states).reshape(each.size, -1), sigma[each])
        log_l = log_l.reshape(len(draws), z.size)
        weights = stats.norm.pdf(z) * (z[1] - z[0])
        per_draw = logsumexp(log_l + np.log(weights), axis=1)
        brute = logsumexp(per_draw) - np.log(len(draws))
        # The spline over 9 nodes is within a few 1e-3 nats; more nodes converge on it.
        assert unit["elpd"] == pytest.approx(brute, abs=5e-3)
        finer = held_out_score(exp, idata, paper, nodes=25, seed=settings.seed)["elpd"]
        assert finer == pytest.approx(brute, abs=5e-4)
        assert 0.0 <= unit["coverage90"] <= 1.0


@pytest.fixture(scope="module")
def worlds(tmp_path_factory):
    """Censuses of 3 cages x 10 days of the paper's truth, pooled cages: deaths binomial
    in one, beta-binomial (intra-cage correlation 0.01: variance about 4 x the binomial's)
    in the other."""
    root = tmp_path_factory.mktemp("worlds")
    out = {}
    for name, noise in (("binomial", ObservationNoise()),
                        ("overdispersed", ObservationNoise(likelihood="beta-binomial",
                                                           death_dispersion=0.01))):
        world = World(paper_parameters(), 0.0, noise, _designs(3, 10), name)
        path = root / f"{name}.csv"
        world.synthesize(seed=11).save(path)
        out[name] = path
    return out


def _compare(path, out) -> dict:
    args = ["compare", "--quiet", "--data", str(path), "--out", str(out), "--models",
            "binomial-pooled,beta-binomial-pooled", "--method", "loo", "--fixed-curves",
            "--draws", "100", "--tune", "100", "--chains", "2", "--seed", "3"]
    assert main(args) == 0
    return json.loads((out / "compare.json").read_text())


@pytest.mark.slow
def test_compare_finds_overdispersion_and_no_false_alarm(worlds, tmp_path):
    """Known truths: on the overdispersed world the beta-binomial comes first by more than
    2 SE of the difference and its 90 % band holds 85-97 % of the observations (the
    binomial's far fewer); on the binomial world the beta-binomial is not ahead by more
    than 2 SE. compare.json has SPEC section 11's fields, the figure and each model's
    posterior folder."""
    over = _compare(worlds["overdispersed"], tmp_path / "over")
    models = {m["name"]: m for m in over["models"]}
    assert over["best"] == "beta-binomial-pooled" and over["clear"]
    runner = models["binomial-pooled"]
    assert runner["elpd_diff"] > 2 * runner["dse"]
    assert 0.85 <= models["beta-binomial-pooled"]["coverage90"] <= 0.97
    assert runner["coverage90"] < 0.85
    for m in over["models"]:
        assert {"name", "likelihood", "cage_effects", "elpd", "se", "elpd_diff", "dse",
                "pareto_k_max", "n_high_k", "coverage90"} <= set(m)
    assert over["method"] == "psis-loo"
    assert (tmp_path / "over" / "compare.png").stat().st_size > 0
    assert (tmp_path / "over" / "models" / "beta-binomial-pooled" / "posterior.nc").exists()
    plain = _compare(worlds["binomial"], tmp_path / "plain")
    models = {m["name"]: m for m in plain["models"]}
    bb, binomial = models["beta-binomial-pooled"], models["binomial-pooled"]
    assert bb["elpd"] - binomial["elpd"] < 2 * max(bb["dse"], binomial["dse"])
