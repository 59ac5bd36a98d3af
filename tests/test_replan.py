"""Replanning a running cage from its census (SPEC section 9): the numpy likelihood against
PyMC's, the update against a cage whose truth is known, the observed days fixed, bad input."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from benchmarks.replan_speed import WORLD
from benchmarks.replan_speed import running_census as benchmark_census
from bsf_robust.core.errors import InputError, NumericalError
from bsf_robust.decisions import replan as replan_module
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.model.census import CensusData, ExperimentDesign, World, synthesize
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.model.observation import NoiseDraws, ObservationNoise, ObservationPairs, measure
from bsf_robust.model.parameters import Cage, paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import Simulator
from bsf_robust.workflow.cli import main
from tests.conftest import DATA

LOW = 0.5  # the running cage's fecundity effect (about -3 cage sd of the shipped world)


def running_census(path, days: int, effect: float = LOW, name: str = "running_cage"):
    return benchmark_census(path, days, effect, name)


def test_numpy_likelihood_equals_the_pymc_model():
    """The fast update's log-likelihood is the calibration's: PyMC's own Binomial and Normal
    terms of ObservationPairs.likelihood, evaluated on the same model levels."""
    import pymc as pm

    census = CensusData.load(DATA)
    pairs = ObservationPairs.of(census)
    world = World.load(WORLD)
    levels = np.concatenate([measure(Simulator().run(e.schedule, world.params.theta(e.cage))
                                     .states).ravel() for e in census])
    with pm.Model() as model:
        pairs.likelihood(levels, 0.13)
    expected = model.compile_logp()({})
    assert pairs.log_likelihood(levels[None, :], np.array([0.13]))[0] == pytest.approx(
        float(expected), rel=1e-9)


def test_replan_of_a_low_fecundity_cage_predicts_it_and_keeps_the_observed_days(
        quick_run, tmp_path, capsys):
    """Known truth: a cage laying at half the usual rate, observed for 6 days. The update
    moves the predicted final egg mass much closer to the truth (under the replanned
    schedule, simulated with the world's parameters); days 0-5 are the census climate; the
    plan's own scenarios start from the updated predictive (their egg mass is the updated
    prediction's, not the prior's)."""
    run, _, _ = quick_run
    census = tmp_path / "running.csv"
    world = running_census(census, 6)
    out = tmp_path / "replan"
    # The default mode (CVaR at the plan's alpha), as a user gets it; smaller sets.
    assert main(["replan", "--quiet", "--census", str(census), "--posterior",
                 str(run / "calibrate"), "--days", "14", "--scenarios", "20",
                 "--held-out", "60", "--min-ess", "5", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["mode"] == "cvar" and s["alpha"] == 0.1
    schedule = Schedule.load(out / "schedule.csv")
    theta = world.params.theta()
    theta[THETA_INDEX["k_ovi"]] *= LOW
    truth = Simulator().run(schedule, theta).egg_mass_mg[-1]
    now, before = s["predicted_egg_mass_mg"], s["prior_predicted_egg_mass_mg"]
    assert s["replanned_from_day"] == 6 and s["update"]["method"] == "importance"
    assert abs(now["mean"] - truth) < 0.5 * abs(before["mean"] - truth)
    assert now["p05"] < now["mean"] < now["p95"]
    assert "egg_mass_mg_posterior_90" not in s["held_out"]  # this cage's, not a new one's
    np.testing.assert_array_equal(schedule.temperature_c[:6], 25.0)
    np.testing.assert_array_equal(schedule.light_h[:6], 16.0)
    assert abs(s["egg_mass_mg"] - now["mean"]) < 0.25 * abs(before["mean"] - now["mean"])
    assert "replanned days 6..13" in capsys.readouterr().out


def test_nominal_replan_plans_on_the_updated_centre(quick_run, tmp_path):
    """--mode nominal plans on the updated posterior's centre, never on the parameter set:
    its one-scenario egg mass under the plan is the updated prediction's, not the prior's."""
    run, _, _ = quick_run
    census = tmp_path / "running.csv"
    running_census(census, 6)
    out = tmp_path / "replan"
    assert main(["replan", "--quiet", "--census", str(census), "--posterior",
                 str(run / "calibrate"), "--mode", "nominal", "--held-out", "60",
                 "--min-ess", "5", "--out", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    now, before = s["predicted_egg_mass_mg"], s["prior_predicted_egg_mass_mg"]
    assert s["mode"] == "nominal" and s["scenario_source"].startswith("centre (mean) of")
    assert abs(s["egg_mass_mg"] - now["mean"]) < 0.25 * abs(before["mean"] - now["mean"])
    schedule = Schedule.load(out / "schedule.csv")
    paper_eggs = Simulator().simulate(schedule, paper_parameters()).egg_mass_mg_final
    assert abs(s["egg_mass_mg"] - paper_eggs) > 0.25 * abs(before["mean"] - now["mean"])


def test_importance_weights_are_the_integrated_likelihood(quick_run, tmp_path):
    """Brute force on a small case: the weight of each of 4 draws is its likelihood with
    the cage effect integrated out, computed here on a fine grid of z (the likelihood is
    peaked in z: Gauss-Hermite nodes miss it) instead of the update's Monte Carlo; the
    effective sample size follows."""
    run, _, _ = quick_run
    census = tmp_path / "running.csv"
    running_census(census, 3, effect=1.0)  # a typical cage: z near 0, where M draws land
    exp = CensusData.load(census).experiments[0]
    draws, noise, _ = replan_module.load_posterior(run / "calibrate")
    pick = np.array([0, 50, 100, 150])
    draws, noise = draws.subset(pick), noise.subset(pick)
    update = replan_module.importance_update(exp, draws, noise, paper_parameters(), 4000, 1)
    nodes = np.linspace(-6.0, 6.0, 2401)
    weights = np.exp(-nodes ** 2 / 2)  # the standard normal density, up to a constant
    log_l = np.array([replan_module.cage_log_likelihood(
        exp, draws.subset(np.full(nodes.size, i)).with_cage_effects(nodes, "quadrature"),
        paper_parameters(), noise.subset(np.full(nodes.size, i))) for i in range(len(draws))])
    log_w = np.log(np.exp(log_l - log_l.max()) @ weights)
    expected = np.exp(log_w - log_w.max())
    expected /= expected.sum()
    np.testing.assert_allclose(update.weights, expected, atol=0.02)
    assert update.effective_sample_size == pytest.approx(1 / (expected ** 2).sum(), rel=0.05)


def test_a_draw_that_cannot_be_simulated_gets_weight_zero(quick_run, tmp_path):
    """One draw with a NaN rate constant (its states are NaN): weight 0, the others' weights
    finite and the update made; every draw NaN is a one-line numerical error."""
    run, _, _ = quick_run
    census = tmp_path / "running.csv"
    running_census(census, 3)
    exp = CensusData.load(census).experiments[0]
    draws, noise, _ = replan_module.load_posterior(run / "calibrate")
    draws, noise = draws.subset(np.arange(40)), noise.subset(np.arange(40))
    values = draws.values.copy()
    values[7, draws.names.index("k1")] = np.nan
    broken = replace(draws, values=values)
    update = replan_module.importance_update(exp, broken, noise, paper_parameters(), 8, 1)
    assert update.weights[7] == 0.0 and np.isfinite(update.weights).all()
    assert update.weights.sum() == pytest.approx(1.0) and 7 not in update.draws.origin
    values[:, draws.names.index("k1")] = np.nan
    with pytest.raises(NumericalError, match="every weight is zero"):
        replan_module.importance_update(exp, replace(draws, values=values), noise,
                                        paper_parameters(), 8, 1)


def test_recalibration_adds_the_cage_to_the_posteriors_own_census(quick_run, tmp_path,
                                                                  monkeypatch):
    """Below --min-ess the calibration reruns on the census posterior.nc carries (equal to
    the shipped file) plus the running cage, with the earlier settings; its cage's own
    posterior is the update (the sampler is faked: orchestration only)."""
    import arviz as az

    from bsf_robust.workflow.stages import calibrate as calibrate_stage
    from bsf_robust.workflow.stages import replanning as replan_stage

    run, _, _ = quick_run
    census = tmp_path / "running.csv"
    running_census(census, 4)
    idata = az.from_netcdf(run / "calibrate" / "posterior.nc")
    shipped = CensusData.load(DATA)
    for mine, theirs in zip(replan_module.census_of(idata), shipped, strict=True):
        assert mine.name == theirs.name and mine.cage == theirs.cage
        np.testing.assert_array_equal(mine.observations(), theirs.observations())
        np.testing.assert_array_equal(mine.schedule.controls(), theirs.schedule.controls())
    seen = {}
    earlier = ParameterDraws.from_idata(idata, "earlier")

    class Fake:  # what run_calibrate returns: a posterior that has the running cage too
        def draws(self):
            effects = np.c_[earlier.cage_effects, np.full(len(earlier), 0.5)]
            return replace(earlier, cage_effects=effects,
                           experiments=(*earlier.experiments, "running_cage"))

    def fake_calibrate(settings, combined, params, provenance, **kwargs):
        seen["settings"], seen["names"] = settings, [e.name for e in combined]
        return Fake()

    monkeypatch.setattr(calibrate_stage, "run_calibrate", fake_calibrate)
    running = CensusData.load(census)
    fast = replan_module.Update(earlier, "importance", 1.0, len(earlier))
    noise = replan_module.load_posterior(run / "calibrate")[1]
    update = replan_stage._recalibrate(running.experiments[0], running,
                                       replan_module.census_of(idata), run / "calibrate",
                                       noise, paper_parameters(),
                                       replan_stage.ReplanSettings(), fast, None)
    k_ovi = earlier.names.index("k_ovi")
    np.testing.assert_allclose(update.draws.values[:, k_ovi], 0.5 * earlier.values[:, k_ovi])
    assert seen["names"] == [*(e.name for e in shipped), "running_cage"]
    assert seen["settings"].draws == json.loads(
        (run / "calibrate" / "manifest.json").read_text())["settings"]["draws"]
    assert update.method == "calibration"


def test_replan_bad_input_is_one_line_exit_2(quick_run, tmp_path, capsys):
    run, _, _ = quick_run
    posterior = str(run / "calibrate")
    several = tmp_path / "several.csv"
    one, two = (tmp_path / f"{k}.csv" for k in ("one", "two"))
    running_census(one, 4, name="cage_a")
    running_census(two, 4, name="cage_b")
    known = tmp_path / "known.csv"  # a cage of the calibration: its census would count twice
    running_census(known, 4, name=CensusData.load(DATA).experiments[0].name)
    CensusData((*CensusData.load(one), *CensusData.load(two))).save(several)
    cases = [
        (["--census", str(several)], "choose the running cage with --experiment"),
        (["--census", str(several), "--experiment", "cage_c"], "'cage_c' is not in the census"),
        (["--census", str(one), "--days", "4"], "nothing is left to plan"),
        (["--census", str(known)], "already in the posterior's census"),
    ]
    for extra, message in cases:
        assert main(["replan", "--quiet", "--posterior", posterior, "--out",
                     str(tmp_path / "x"), *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
    assert not (tmp_path / "x").exists()


def test_a_census_no_model_can_produce_is_refused_in_one_line(quick_run, tmp_path, capsys):
    """Survivors more than were alive the day before (every draw's likelihood would be
    zero): the census check refuses it before any update (exit 2, one line)."""
    run, _, _ = quick_run
    census = tmp_path / "running.csv"
    running_census(census, 4)
    rows = census.read_text().splitlines()
    for row, females in ((-3, 450), (-2, 460)):  # days 2 and 3: 460 survivors of 450
        cells = rows[row].split(",")
        cells[7] = str(females)
        rows[row] = ",".join(cells)
    census.write_text("\n".join(rows) + "\n")
    code = main(["replan", "--quiet", "--census", str(census), "--posterior",
                 str(run / "calibrate"), "--out", str(tmp_path / "x")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert "count rises from 450 to 460" in err
    assert not (tmp_path / "x").exists()



def test_a_beta_binomial_posterior_weighs_a_census_by_each_draws_dispersion(tmp_path):
    """Three draws alike but for their deaths' intra-cage correlation (0.001, 0.03, 0.3) and
    a census drawn with 0.03: the update's weights are the beta-binomial likelihoods of the
    day-to-day survivors, computed here from the model's survival ratios with scipy (the
    egg terms are alike and cancel). Binomial deaths would weigh the three alike."""
    import arviz as az
    from scipy import stats

    rho = np.array([0.001, 0.03, 0.3])
    post = {"k_ovi": np.full((1, 3), 0.79), "egg_sigma_log": np.full((1, 3), 0.1),
            "death_dispersion": rho[None, :]}
    path = tmp_path / "posterior.nc"
    az.from_dict(posterior=post).to_netcdf(str(path), engine="h5netcdf")
    draws, noise, _ = replan_module.load_posterior(path)
    np.testing.assert_array_equal(noise.death_dispersion, rho)
    design = ExperimentDesign("overdispersed", Cage(), Schedule.constant(30.0, 12.0, 8))
    exp = synthesize((design,), seed=4, observation=ObservationNoise(
        likelihood="beta-binomial", death_dispersion=0.03, missing_fraction=0.0)).experiments[0]
    update = replan_module.importance_update(exp, draws, noise, paper_parameters(), 4, 1)
    theta = paper_parameters().theta(exp.cage)
    theta[THETA_INDEX["k_ovi"]] = 0.79
    model = measure(Simulator().run(exp.schedule, theta).states)
    survival = model[1:, :2] / model[:-1, :2]
    counts = np.column_stack([exp.females_alive, exp.males_alive])
    kappa = (1 - rho) / rho
    log_l = np.array([stats.betabinom.logpmf(counts[1:], counts[:-1], survival * k,
                                             (1 - survival) * k).sum() for k in kappa])
    expected = np.exp(log_l - log_l.max()) / np.exp(log_l - log_l.max()).sum()
    np.testing.assert_allclose(update.weights, expected, rtol=1e-6)
    assert update.weights[1] > 0.99  # the census's own; binomial deaths: 1/3 each


def test_refits_and_recalibrations_keep_the_posteriors_likelihood(tmp_path):
    """The calibration settings a posterior's refits rerun (:func:`calibration_of`): with no
    manifest beside it, the likelihood its draws were fitted with (a dispersion:
    beta-binomial); a manifest that agrees gives its own settings; one that says otherwise
    belongs to another posterior and is refused, naming the file."""
    from bsf_robust.core.settings import to_dict
    from bsf_robust.inference.priors import CalibrationSettings
    from bsf_robust.workflow.artefacts import MANIFEST, Manifest
    from bsf_robust.workflow.stages.calibrate import calibration_of

    beta, binomial = (NoiseDraws(np.full(3, 0.1), np.full(3, 0.01)),
                      NoiseDraws(np.full(3, 0.1)))
    path = tmp_path / "posterior.nc"
    assert calibration_of(path, beta).likelihood == "beta-binomial"
    assert calibration_of(path, binomial).likelihood == "binomial"
    manifest = Manifest("calibrate", to_dict(CalibrationSettings(draws=7)), {})
    (tmp_path / MANIFEST).write_text(manifest.to_json())
    assert calibration_of(path, binomial).draws == 7
    with pytest.raises(InputError, match="binomial deaths, the posterior's draws are "
                                         "beta-binomial") as err:
        calibration_of(path, beta)
    assert err.value.file == str(tmp_path / MANIFEST)


@pytest.mark.parametrize("min_ess", ["1", "1e9"])
def test_a_posterior_file_without_its_census_updates_but_cannot_recalibrate(
        tmp_path, capsys, min_ess):
    """A bare posterior.nc (no observed_data; beta-binomial here) replans on the importance
    update; where that is below --min-ess it says in one line that it has no census to
    recalibrate with."""
    import arviz as az

    rng = np.random.default_rng(0)
    post = {"k_ovi": rng.normal(0.79, 0.01, (1, 80)), "egg_sigma_log": np.full((1, 80), 0.1),
            "death_dispersion": np.full((1, 80), 0.01)}
    path = tmp_path / "posterior.nc"
    az.from_dict(posterior=post).to_netcdf(str(path), engine="h5netcdf")
    code = main(["replan", "--quiet", "--census", str(DATA), "--experiment",
                 "base_25C_16h_water", "--days", "20", "--posterior", str(path), "--mode",
                 "mean", "--scenarios", "10", "--min-ess", min_ess, "--out",
                 str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    if min_ess == "1":
        assert code == 0
        update = json.loads((tmp_path / "out" / "summary.json").read_text())["update"]
        assert update["method"] == "importance"
    else:
        assert code == 2 and len(err) == 1 and "no census (observed_data)" in err[0]
        assert str(path) in err[0] and not (tmp_path / "out").exists()
