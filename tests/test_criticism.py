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
from bsf_robust.workflow.stages import CompareSettings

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
        unit = loco_unit(variant, held, census, settings, paper,
                         nodes=CompareSettings().effect_nodes)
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
        # compare's nodes are within a few 1e-3 nats; more nodes converge on it.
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
    # calibrate's warning (SPEC section 11), in the binomial model's own folder.
    notes = json.loads((tmp_path / "over" / "models" / "binomial-pooled" /
                        "diagnostics.json").read_text())["warnings"]
    assert any("--likelihood beta-binomial" in n and "compare" in n for n in notes)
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


def _fake_idata(rng, log_lik: np.ndarray, **posterior):
    """A posterior of 2 chains with ``log_lik`` (chain, draw, experiment, day) as its
    census cells."""
    import arviz as az
    import xarray as xr

    chains, draws, experiments, days = log_lik.shape
    ll = xr.Dataset({"census": (("chain", "draw", "experiment", "day"), log_lik)},
                    coords={"experiment": [f"cage_{e}" for e in range(experiments)],
                            "day": np.arange(1, days + 1)})
    post = {"k_ovi": rng.normal(0.79, 0.01, (chains, draws))} | posterior
    return az.InferenceData(posterior=az.from_dict(posterior=post).posterior,
                            log_likelihood=ll)


def test_psis_loo_leaves_out_the_cells_nothing_was_observed_in():
    """A cell with no observation is 0 in every draw: PSIS gives it an infinite k-hat and
    a wrong SE, so compare scores the observed cells only."""
    from bsf_robust.inference.criticism import loo_scores, observed_cells

    rng = np.random.default_rng(1)
    ll = rng.normal(-3.0, 0.3, (2, 200, 2, 5))
    ll[:, :, 1, 4] = 0.0  # the second cage's last day: nothing observed
    cells = observed_cells(_fake_idata(rng, ll)).log_likelihood["census"]
    assert cells.sizes["cell"] == 9 and "cage_1/5" not in cells["cell"].values
    scores = loo_scores({"a": _fake_idata(rng, ll),
                         "b": _fake_idata(rng, np.where(ll != 0, ll - 0.1, 0.0))})
    assert scores["a"]["n"] == 9 and np.isfinite(scores["a"]["pareto_k_max"])
    # A shift of -0.1 nats in every draw of 9 cells (PSIS's smoothing depends on the
    # posterior's relative efficiency, which differs between the two fakes).
    assert scores["a"]["elpd_diff"] == 0
    assert scores["b"]["elpd_diff"] == pytest.approx(0.9, abs=1e-3)


def test_a_held_out_pooled_beta_binomial_cage_is_scored_by_its_likelihood(paper):
    """The pooled path (one node, no effect to integrate) with beta-binomial deaths:
    log mean_s p(y | theta_s, rho_s) from each draw simulated on its own (the Simulator,
    not the batch) and the beta-binomial likelihood."""
    from bsf_robust.model.simulate import Simulator

    rng = np.random.default_rng(2)
    noise = ObservationNoise(likelihood="beta-binomial", death_dispersion=0.02)
    exp = synthesize(_designs(1, 8), paper, seed=3, observation=noise).experiments[0]
    k_ovi = rng.normal(0.79, 0.05, (2, 30))
    sigma, rho = rng.uniform(0.08, 0.12, (2, 30)), rng.uniform(0.005, 0.03, (2, 30))
    idata = _fake_idata(rng, np.zeros((2, 30, 1, 8)), egg_sigma_log=sigma,
                        death_dispersion=rho)
    idata.posterior["k_ovi"] = (("chain", "draw"), k_ovi)
    score = held_out_score(exp, idata, paper, nodes=9, seed=0)
    pairs = ObservationPairs.of(CensusData((exp,)))
    log_l = []
    for k, s, r in zip(k_ovi.ravel(), sigma.ravel(), rho.ravel(), strict=True):
        theta = paper.with_dynamic(k_ovi=float(k)).theta(exp.cage)
        levels = measure(Simulator().run(exp.schedule, theta).states).reshape(-1)
        log_l.append(pairs.log_likelihood(levels, s, r))
    assert score["elpd"] == pytest.approx(logsumexp(log_l) - np.log(len(log_l)), abs=1e-6)
    assert np.isfinite(score["khat"]) and 0.0 <= score["coverage90"] <= 1.0


def test_compare_aggregates_the_refits_and_prefers_the_simplest_of_a_tie(tmp_path,
                                                                         monkeypatch, paper):
    """The orchestration with fakes for the calibrations and refits: per-cage scores add up
    to each model's elpd, se and dse follow from them, the refits' diagnostics are
    carried, and where the scores cannot tell models apart the simplest is preferred."""
    import bsf_robust.workflow.stages.compare as stage
    from bsf_robust.workflow.stages import run_compare

    rng = np.random.default_rng(3)
    census = synthesize(_designs(3, 4), paper, seed=1)

    class Posterior:
        def __init__(self, shift):
            self.idata = _fake_idata(rng, rng.normal(-3.0 + shift, 0.2, (2, 100, 3, 4)))
            self.diagnostics = {"predictive_coverage_90": 0.9 + shift, "max_r_hat": 1.0,
                                "divergences": 0}

        def save(self, folder):
            folder.mkdir(parents=True)
            (folder / "posterior.nc").write_text("fake")

    shift = {"binomial": 0.0, "beta-binomial-pooled": 0.01}
    monkeypatch.setattr(stage, "run_calibrate", lambda settings, *a, **k: Posterior(
        shift["binomial" if settings.cage_effects else "beta-binomial-pooled"]))
    per_cage = {("binomial", "cage_0"): -10.0, ("binomial", "cage_1"): -12.0,
                ("binomial", "cage_2"): -11.0, ("beta-binomial-pooled", "cage_0"): -10.2,
                ("beta-binomial-pooled", "cage_1"): -11.9,
                ("beta-binomial-pooled", "cage_2"): -10.8}
    monkeypatch.setattr(stage, "loco_unit", lambda v, held, *a: {
        "elpd": per_cage[v.name, held], "khat": 0.2, "coverage90": 0.8, "max_r_hat": 1.01,
        "divergences": 1, "seconds": 0.0})
    settings = CompareSettings(models=("binomial", "beta-binomial-pooled"))
    summary = run_compare(settings, census, paper, {}).summary
    rows = {m["name"]: m for m in summary["models"]}
    assert summary["method"] == "leave-one-cage-out" and summary["best"] == "beta-binomial-pooled"
    assert rows["beta-binomial-pooled"]["elpd"] == pytest.approx(-32.9)
    diff = np.array([-10.2 + 10.0, -11.9 + 12.0, -10.8 + 11.0])
    assert rows["binomial"]["elpd_diff"] == pytest.approx(0.1)
    assert rows["binomial"]["dse"] == pytest.approx(np.sqrt(3 * diff.var()))
    loco = rows["binomial"]["leave_one_cage_out"]
    assert loco["divergences"] == 3 and loco["n_high_k"] == 0 and set(loco["per_cage"]) == {
        "cage_0", "cage_1", "cage_2"}
    assert not summary["clear"] and summary["preferred"] == "binomial"
    assert "binomial" in summary["verdict"] and rows["binomial"]["coverage90"] == 0.9


def test_leave_one_cage_out_refits_sample_chains_on_the_cores_a_worker_is_left(
        tmp_path, monkeypatch, paper):
    """With --workers 2 on 2 cores each refit samples its chains one after another (PyMC's
    cores=1); serially on the calibration's own cores."""
    import bsf_robust.core.parallel as parallel
    import bsf_robust.workflow.stages.compare as stage
    from bsf_robust.core.parallel import Execution
    from bsf_robust.workflow.stages import run_compare

    rng = np.random.default_rng(4)
    census = synthesize(_designs(2, 4), paper, seed=1)
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 2)

    class Posterior:
        def __init__(self):
            self.idata = _fake_idata(rng, rng.normal(-3.0, 0.2, (2, 100, 2, 4)))
            self.diagnostics = {"predictive_coverage_90": 0.9, "max_r_hat": 1.0,
                                "divergences": 0}

    cores = []
    monkeypatch.setattr(stage, "run_calibrate", lambda *a, **k: Posterior())
    monkeypatch.setattr(stage, "run_units", lambda fn, units, *a: {
        name: cores.append(args[3].cores) or {
            "elpd": -1.0, "khat": 0.2, "coverage90": 0.8, "max_r_hat": 1.0,
            "divergences": 0, "seconds": 0.0} for name, args in units})
    for execution, expected in ((Execution(), 2), (Execution(workers=2), 1)):
        cores.clear()
        run_compare(CompareSettings(models=("binomial", "beta-binomial"),
                                    execution=execution), census, paper, {})
        assert cores == [expected] * 4


@pytest.mark.slow
def test_replan_design_and_closed_loop_take_a_beta_binomial_posterior(worlds, tmp_path):
    """What compare may recommend, the downstream commands take: a beta-binomial posterior
    (pooled, fixed curves) is replanned from a running cage, designed for and studied in
    closed loop, its virtual cages dying overdispersed (the updates' arithmetic is tested in
    test_replan, test_design and test_closedloop)."""
    post = tmp_path / "bb"
    assert main(["calibrate", "--quiet", "--data", str(worlds["overdispersed"]), "--out",
                 str(post), "--likelihood", "beta-binomial", "--no-cage-effects",
                 "--fixed-curves", "--draws", "100", "--tune", "100", "--chains", "2",
                 "--seed", "3"]) == 0
    running = tmp_path / "running.csv"
    synthesize((ExperimentDesign("running", Cage("water", 300, 300),
                                 Schedule.constant(25.0, 14.0, 4)),), seed=5,
               observation=ObservationNoise(likelihood="beta-binomial",
                                            death_dispersion=0.01)).save(running)
    assert main(["replan", "--quiet", "--census", str(running), "--posterior", str(post),
                 "--out", str(tmp_path / "replan"), "--mode", "mean", "--scenarios",
                 "20", "--min-ess", "10"]) == 0
    update = json.loads((tmp_path / "replan" / "summary.json").read_text())["update"]
    assert update["method"] == "importance" and update["effective_sample_size"] > 1
    assert main(["design", "--quiet", "--posterior", str(post), "--out",
                 str(tmp_path / "design"), "--outcomes", "2", "--draws", "60",
                 "--scenarios", "10", "--days", "6", "--n0", "300"]) == 0
    rows = json.loads((tmp_path / "design" / "design.json").read_text())["candidates"]
    assert rows and all(np.isfinite(r["evsi_egg_mass_mg"]["mean"]) and r["refits"] >= 0
                        for r in rows)
    assert main(["closed-loop", "--quiet", "--posterior", str(post), "--out",
                 str(tmp_path / "loop"), "--cages", "1", "--scenarios", "10", "--draws",
                 "60", "--replan-every", "7", "--cage-effect-samples", "2"]) == 0
    truth = json.loads((tmp_path / "loop" / "closed_loop.json").read_text())["truth"]
    assert "new cages of" in truth and "deaths beta-binomial, dispersion" in truth
