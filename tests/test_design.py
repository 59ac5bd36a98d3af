"""The design step (SPEC section 10): the experiment's integrated likelihood against brute
force, Pareto smoothing against a known tail, weighted risk, the blank sheet, and EVSI in
worlds where the answer is known (slow: real OCP solves)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from bsf_robust.core.errors import InputError
from bsf_robust.decisions.control import risk_measure
from bsf_robust.decisions.design import (
    Context,
    DesignOCPSettings,
    DesignSettings,
    default_candidates,
    draw_outcome,
    outcome_value,
    psis,
    recommend,
    study,
    summarise,
)
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.inference.predictive import EffectIntegral, experiment_of
from bsf_robust.model.census import CensusData, ExperimentDesign
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.model.observation import NoiseDraws, ObservationNoise, ObservationPairs, measure
from bsf_robust.model.parameters import Cage, paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import BatchSimulator

NAMES = ("k_ovi", "T_let_egg", "dT_egg")


def toy_draws(n: int, seed: int, t_let_sd: float = 1.5, dt_sd: float = 0.3) -> ParameterDraws:
    """Draws of a toy posterior: k_ovi +-10 %, the egg limb's T_let and dT as uncertain as
    asked (0: known), cage sd 0.2 (the paper's other parameters fixed)."""
    rng = np.random.default_rng(seed)
    paper = paper_parameters()
    k_ovi = paper.theta()[THETA_INDEX["k_ovi"]]
    values = np.column_stack([k_ovi * np.exp(0.1 * rng.standard_normal(n)),
                              39.5 + t_let_sd * rng.standard_normal(n),
                              2.0 * np.exp(dt_sd * rng.standard_normal(n))])
    draws = ParameterDraws(NAMES, values, "toy", np.full(n, 0.2), np.ones((n, 1)), ("c",),
                           (20.0, 32.0))
    return draws.subset(np.flatnonzero(draws.valid(paper)))


def outcome(design: ExperimentDesign, draws: ParameterDraws, row: int, z: float, seed: int
            ) -> np.ndarray:
    cage = draws.subset([row]).with_cage_effects(np.array([z]), "truth")
    states = BatchSimulator(design.schedule.n_days).run(
        cage.theta(paper_parameters(), design.cage), design.schedule)
    return ObservationNoise(missing_fraction=0.0).sample(
        measure(states), np.random.default_rng(seed), np.array([0.1]), blanks=False)[0]


def test_an_outcomes_deaths_have_its_draws_dispersion():
    """The predictive's census of a new cage (:func:`draw_outcome`) under a beta-binomial
    posterior whose draws differ only in their dispersion (two at 0.05, three at 0.001):
    the share of 1,000 outcomes with no female death on day 1 is the mixture of the draws'
    beta-binomial probabilities of it, each outcome on a draw picked at random (0.86 here;
    every draw at 0.05: 0.96, at 0.001: 0.78, binomial: 0.74), within 3 binomial sd."""
    from scipy import stats

    design = ExperimentDesign("hot", Cage(), Schedule.constant(36.0, 12.0, 2))
    draws = ParameterDraws(("k_ovi",), np.full((5, 1), 0.79), "toy")
    rho = np.array([0.05, 0.05, 0.001, 0.001, 0.001])
    noise = NoiseDraws(np.full(5, 0.1), rho)
    rng = np.random.default_rng(3)
    outcomes = 1000
    kept = np.array([draw_outcome(design, draws, noise, paper_parameters(), rng)[0][1, 0]
                     for _ in range(outcomes)])
    states = BatchSimulator(2).run(draws.subset([0]).theta(paper_parameters(), design.cage),
                                   design.schedule)
    n, alive = measure(states)[0, :2, 0]
    survival, kappa = alive / n, (1 - rho) / rho
    expected = stats.betabinom.pmf(n, n, survival * kappa, (1 - survival) * kappa).mean()
    share = np.mean(kept == n)
    assert abs(share - expected) < 3 * np.sqrt(expected * (1 - expected) / outcomes), (
        share, expected)


def test_an_outcomes_weights_use_each_weighted_draws_dispersion():
    """A unit's importance weights (its k-hat and ESS) are the outcome's integrated
    likelihood under each weighted draw's OWN dispersion: the toy posterior's dispersion is
    a function of its k_ovi, so the expected weights are computed from the weighted draws'
    values alone, whichever rows the study's split gave them; binomial deaths or the
    dispersions of other rows give another ESS."""
    settings = DesignSettings(DesignOCPSettings(mode="mean"), outcomes=2, scenarios=10,
                              draws=60, days=6)
    draws = toy_draws(150, 4)
    k_ovi = draws.values[:, 0]

    def rho_of(k):
        return 0.001 + 0.2 * (k - k_ovi.min()) / np.ptp(k_ovi)

    noise = NoiseDraws(np.full(len(draws), 0.1), rho_of(k_ovi))
    ctx = Context.of(settings, draws, noise, paper_parameters(), None, None)
    design = ExperimentDesign("hot", Cage(), Schedule.constant(36.0, 12.0, 6))
    unit = outcome_value(ctx, 0, design, 0)
    observed, _ = draw_outcome(design, ctx.outcome_draws, ctx.outcome_noise,
                               paper_parameters(), np.random.default_rng([settings.seed, 24, 0, 0]))
    integral = EffectIntegral.of(design, ctx.weighted, paper_parameters(), settings.effect_nodes)
    sigma, rho = np.full(len(ctx.weighted), 0.1), rho_of(ctx.weighted.values[:, 0])
    _, khat, ess = psis(integral.log_likelihood(observed, sigma, rho))
    assert unit["khat"] == pytest.approx(khat, rel=1e-9)
    assert unit["ess"] == pytest.approx(ess, rel=1e-9)
    # Binomial deaths, or the dispersions on other rows, give other weights.
    for other in (None, rho[::-1]):
        assert abs(psis(integral.log_likelihood(observed, sigma, other))[2] - ess) > 1e-3 * ess


@pytest.mark.parametrize("z", [0.3, -3.0])
def test_the_integrated_likelihood_is_the_brute_force_quadrature(z):
    """Each draw's likelihood of a hot cage's census with its effect integrated out: the
    spline over 9 simulated effects against the census simulated at 2,401 effects and
    integrated directly, for a typical cage and an outlying one (z = -3, where Monte Carlo
    over the prior's effects is worst)."""
    design = ExperimentDesign("hot", Cage(), Schedule.constant(35.0, 12.0, 8))
    draws = toy_draws(6, 1)
    observed = outcome(design, draws, 2, z, 5)
    sigma = np.full(len(draws), 0.1)
    fast = EffectIntegral.of(design, draws, paper_parameters(), 9).log_likelihood(observed,
                                                                                sigma)
    grid = np.linspace(-6.0, 6.0, 2401)
    pairs = ObservationPairs.of(CensusData((experiment_of(design, observed),)))
    exact = []
    for i in range(len(draws)):
        cages = draws.subset(np.full(grid.size, i)).with_cage_effects(grid, "grid")
        states = BatchSimulator(8).run(cages.theta(paper_parameters(), design.cage),
                                       design.schedule)
        log_l = pairs.log_likelihood(measure(states).reshape(grid.size, -1),
                                     np.full(grid.size, 0.1))
        exact.append(np.log(np.trapezoid(np.exp(log_l - log_l.max()) * stats.norm.pdf(grid),
                                         grid)) + log_l.max())
    exact = np.array(exact)
    w_fast, w_exact = (np.exp(v - v.max()) / np.exp(v - v.max()).sum() for v in (fast, exact))
    np.testing.assert_allclose(w_fast, w_exact, atol=1e-3)
    np.testing.assert_allclose(fast, exact, atol=0.01)


def test_pareto_smoothing_finds_the_known_tail():
    """Importance weights of a normal target of sd s under a standard normal proposal have a
    Pareto tail of shape k = 1 - 1/s^2 (s > 1), none for s < 1: k-hat below 0.5 for s = 0.8,
    about 0.75 (over the 0.7 that triggers a refit) for s = 2; the ESS of the light case is
    near its analytic value n / E[w^2] (normalised w)."""
    x = np.random.default_rng(3).standard_normal(20_000)
    for s, low, high in ((0.8, -np.inf, 0.5), (2.0, 0.7, 0.85)):
        log_w = stats.norm.logpdf(x, scale=s) - stats.norm.logpdf(x)
        w, khat, ess = psis(log_w)
        assert low < khat < high, (s, khat)
        assert w.sum() == pytest.approx(1.0)
    # s = 0.8: E_q[w^2] = 1 / (s^2 sqrt(2 / s^2 - 1)) for a N(0, s^2) target
    s = 0.8
    w, _, ess = psis(stats.norm.logpdf(x, scale=s) - stats.norm.logpdf(x))
    assert ess == pytest.approx(x.size * s ** 2 * np.sqrt(2 / s ** 2 - 1), rel=0.05)


def test_a_weighted_risk_is_the_risk_of_the_replicated_sample():
    rng = np.random.default_rng(0)
    losses = rng.normal(size=41)
    counts = rng.integers(1, 5, size=41)
    for mode, alpha in (("mean", 0.1), ("cvar", 0.1), ("cvar", 0.37), ("worst", 0.1)):
        assert risk_measure(losses, mode, alpha, counts) == pytest.approx(
            risk_measure(np.repeat(losses, counts), mode, alpha), rel=1e-12)
    zero = counts.copy()
    zero[np.argmax(losses)] = 0
    assert risk_measure(losses, "worst", weights=zero) == np.sort(losses)[-2]


def test_the_blank_sheet_reads_back_as_the_design(tmp_path):
    """design.csv's form: the census schema with the observation cells empty, which the
    census reader takes (as --candidates does) with the climate, feed and N0 intact."""
    designs = default_candidates(DesignSettings(days=10), (20.0, 32.0))
    temps = [max(d.schedule.temperature_c) for d in designs]
    assert min(temps) <= 32.0 and max(temps) > 32.0 and len(set(d.name for d in designs)) == \
        len(designs)
    design = designs[-1]
    path = tmp_path / "design.csv"
    path.write_text(CensusData((experiment_of(design, np.full((11, 3), np.nan)),)).to_csv_text())
    back = CensusData.load(path).experiments[0]
    np.testing.assert_array_equal(back.schedule.temperature_c, design.schedule.temperature_c)
    np.testing.assert_array_equal(back.schedule.light_h, design.schedule.light_h)
    assert back.cage == design.cage and np.isnan(back.egg_mass_mg).all()


def test_the_net_value_and_the_ranking_are_in_the_expected_objective():
    """summarise's net value against hand arithmetic (K x the expected objective's EVSI
    less the cost: the experiment cage's objective less a production cage's over as many
    days), and the ranking by it: a candidate whose mean egg mass or whose CVaR gains but
    whose expected objective's net value is not above 0 with confidence is not
    recommended over one whose is. A room of cages has no design step."""
    settings = DesignSettings(future_cages=10)
    design = ExperimentDesign("x", Cage(), Schedule.constant(36.0, 12.0, 7))  # half a plan
    rows = [{"evsi_egg_mass_mg": -1.0, "evsi_objective": 900.0, "evsi_mean_objective": m,
             "experiment_egg_mass_mg": eggs, "experiment_objective": cost,
             "information_gain": {}, "ess": 10.0, "khat": 0.5, "refit": False,
             "refit_khat": None, "failed_plan": None}
            for m, eggs, cost in ((100.0, 40.0, -2000.0), (300.0, 60.0, -4000.0))]
    line = summarise(design, rows, settings, 300.0, -40000.0, {})
    assert line["cost_egg_mass_mg"] == pytest.approx(150.0 - 50.0)
    assert line["cost_objective"] == pytest.approx(-3000.0 + 20000.0)
    half = 12.706204736 * 141.4213562 / np.sqrt(2)  # t(0.975, 1) x sd / sqrt(n)
    assert line["net_value_objective"]["mean"] == pytest.approx(2000.0 - 17000.0)
    assert line["net_value_objective"]["ci"][1] == pytest.approx(10 * (200.0 + half) - 17000.0)
    assert line["evsi_objective"]["mean"] == 900.0

    def fake(name, net_objective, evsi):
        return {"name": name, "net_value_objective": net_objective,
                "evsi_mean_objective": {"mean": evsi}}

    unsure = fake("unsure", {"mean": 5.0, "ci": [-1.0, 11.0]}, 900.0)
    sure = fake("sure", {"mean": 3.0, "ci": [1.0, 5.0]}, 10.0)
    assert recommend([unsure, sure]) == ("sure", "unsure")
    assert recommend([unsure]) == (None, "unsure")
    with pytest.raises(InputError, match="single cages"):
        DesignSettings(DesignOCPSettings(cage_starts=(0, 4)))


@pytest.mark.slow
def test_evsi_is_nil_where_the_limb_is_known_and_largest_above_the_data():
    """Two toy posteriors. With the egg limb known (T_let and dT fixed), no experiment can
    change the plan: EVSI's 95 % CI includes 0 for a hot cage (the scenarios are common
    random numbers: without them the noise of fitting another sample made it -0.05 mg, CI
    -0.09 .. -0.02). With the limb uncertain (T_let sd 1.5 C), a cage at 36 C is worth more
    than one at 25 C, inside the data, and teaches T_let_egg (the mild one does not)."""
    settings = DesignSettings(DesignOCPSettings(mode="mean"), outcomes=10, scenarios=40,
                              draws=400, days=8)
    cage = Cage()
    hot = ExperimentDesign("hot_36C", cage, Schedule.constant(36.0, 12.0, 8))
    mild = ExperimentDesign("mild_25C", cage, Schedule.constant(25.0, 12.0, 8))
    noise = NoiseDraws(np.full(700, 0.1))
    known = toy_draws(700, 2, t_let_sd=0.0, dt_sd=0.0)
    result = study(settings, (hot,), known, noise.subset(slice(len(known))),
                   paper_parameters(), None, None)
    lo, hi = result["candidates"][0]["evsi_egg_mass_mg"]["ci"]
    assert lo <= 0.0 <= hi, (lo, hi)
    uncertain = toy_draws(700, 2)
    result = study(settings, (hot, mild), uncertain, noise.subset(slice(len(uncertain))),
                   paper_parameters(), None, None)
    rows = {r["name"]: r for r in result["candidates"]}
    value = {k: r["evsi_egg_mass_mg"]["mean"] for k, r in rows.items()}
    assert value["hot_36C"] > value["mild_25C"] + 1.0, value
    gain = {k: r["information_gain"]["T_let_egg"] for k, r in rows.items()}
    assert gain["hot_36C"] > 0.2 > 0.05 > gain["mild_25C"], gain
    best = result["recommended"]
    assert best is None or rows[best]["net_value_objective"]["ci"][0] > 0
    for r in rows.values():  # in mean mode the plan's risk measure is the expectation
        assert r["evsi_mean_objective"]["mean"] == pytest.approx(r["evsi_objective"]["mean"],
                                                                 rel=1e-9, abs=1e-6)


def test_design_bad_input_is_one_line_exit_2(tmp_path, capsys):
    """No posterior, or a candidates file that is no census: exit 2 and one line naming the
    file (and the line)."""
    from bsf_robust.workflow.cli import main

    assert main(["design", "--posterior", str(tmp_path / "none"), "--out",
                 str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none" in err[0] and "not found" in err[0]
    bad = tmp_path / "candidates.csv"
    bad.write_text("experiment,day,temperature_c\nx,0,25\n")
    assert main(["design", "--posterior", str(tmp_path / "none"), "--candidates", str(bad),
                 "--out", str(tmp_path / "out"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "candidates.csv:1:" in err[0] and "header" in err[0]
    assert not (tmp_path / "out").exists()


def test_the_quick_run_designs_an_experiment_and_reports_it(quick_run):
    """``all``'s design step: design.json in SPEC section 10's names, the sheet of the
    recommended (or largest-EVSI) experiment readable as a census of its climate, and the
    report's section."""
    import json

    run, reports, _ = quick_run
    doc = json.loads((run / "design" / "design.json").read_text())
    keys = {"name", "temperature_c", "light_h", "feed", "n0", "days", "evsi_egg_mass_mg",
            "evsi_objective", "information_gain", "expected_egg_mass_mg", "cost_egg_mass_mg",
            "net_value_egg_mass_mg", "cost_objective", "net_value_objective",
            "evsi_mean_objective", "future_cages",
            "outcomes", "min_ess", "max_khat", "refits"}
    assert all(keys <= set(c) for c in doc["candidates"])
    assert doc["recommended"] in (None, *(c["name"] for c in doc["candidates"]))
    chosen = doc["recommended"] or doc["largest_evsi"]
    row = next(c for c in doc["candidates"] if c["name"] == chosen)
    sheet = CensusData.load(run / "design" / "design.csv").experiments[0]
    assert sheet.name == chosen and sheet.schedule.temperature_c.tolist() == row["temperature_c"]
    assert all(c["outcomes"] == 3 for c in doc["candidates"])
    for c in doc["candidates"]:  # a NaN would drop a candidate from the ranking unseen
        assert np.isfinite([c["evsi_egg_mass_mg"]["mean"], c["evsi_objective"]["mean"],
                            c["net_value_egg_mass_mg"]["mean"],
                            c["net_value_objective"]["mean"]]).all()
        assert 0 <= c["refits"] <= c["outcomes"] and 0 <= c["untrusted"] <= c["outcomes"]
    md = (reports / "report.md").read_text()
    assert "## Which experiment next: the value of sample information" in md


def test_the_loop_closes_in_the_reference_world(quick_run, tmp_path):
    """Issue 22's validation, as a user of ``all --quick`` runs the loop: the quick run's
    design sheet (its recommendation, else its largest EVSI) filled in by the shipped
    census's own world (data/worlds/reference.toml: a cage with an effect of its own, the
    world's noise), appended to the census, ``calibrate`` as in the quick run and
    ``optimize --mode cvar`` with its defaults. On 2,000 new cages of the truth the plan
    lays more than the quick run's CVaR plan (0.89 x the world's best, its mean plan over
    100 other new cages of the truth) and at least 0.98 x the world's best (1.007 x). Its
    prediction, 25 % above the truth's mean over all its new cages before, is 1.8 % above it
    (356.6 against 350.2 mg), inside the plan's posterior 90 % interval of that mean (330 ..
    408 mg). The rest is the level nine cages leave open: an oracle that knows every
    parameter and each cage's effect is 4.5 % high on this census
    (benchmarks/level_oracle.py), so the issue's "within 5 %" is not asserted on one census
    (with posteriors of 2,000-4,000 draws this loop's prediction was 3.5-4.8 % above the
    population mean, 4.0-5.3 % above the judge's cages: benchmarks/design_loop.json,
    loop_coverage.json)."""
    import json

    from bsf_robust.decisions.closedloop import Truths
    from bsf_robust.decisions.control import EGG, OCPSettings, optimize
    from bsf_robust.decisions.planning import level_draws
    from bsf_robust.model.census import World, synthesize
    from bsf_robust.workflow.cli import main

    from .conftest import DATA, REPO

    run, _, _ = quick_run
    world = World.load(REPO / "data" / "worlds" / "reference.toml")
    sheet = CensusData.load(run / "design" / "design.csv").experiments[0]
    effect = np.exp(world.cage_sd * np.random.default_rng([3, 1]).standard_normal(1))
    filled = synthesize((ExperimentDesign(sheet.name, sheet.cage, sheet.schedule),),
                        world.params, seed=[3, 2], observation=world.noise, cage_effects=effect)
    census = CensusData.load(DATA)
    CensusData((*census.experiments, *filled.experiments), census.provenance,
               "census + the filled sheet").save(tmp_path / "census.csv")
    assert main(["calibrate", "--data", str(tmp_path / "census.csv"), "--out",
                 str(tmp_path / "calibrate"), "--draws", "150", "--tune", "150", "--chains",
                 "2", "--quiet"]) == 0
    assert main(["optimize", "--posterior", str(tmp_path / "calibrate"), "--out",
                 str(tmp_path / "cvar"), "--mode", "cvar", "--alpha", "0.1", "--quiet"]) == 0

    judge = Truths.of_world(world, 2000, 1, Cage()).theta
    best = optimize(Truths.of_world(world, 100, 2, Cage()).theta, OCPSettings(mode="mean"))
    simulator = BatchSimulator(14)
    k_ovi = world.params.theta(Cage())[THETA_INDEX["k_ovi"]]
    truth = ParameterDraws(("k_ovi",), np.array([[k_ovi]]), "truth",
                           cage_sd=np.array([world.cage_sd]))

    def judged(folder):
        plan = Schedule.load(folder / "schedule.csv")
        population = level_draws(truth, world.params, Cage(), plan, OCPSettings(),
                                 np.array([0]), 24)[0]
        return (float(simulator.run(judge, plan)[:, -1, EGG].mean()), population,
                json.loads((folder / "summary.json").read_text())["held_out"])

    top = float(simulator.run(judge, best.schedule)[:, -1, EGG].mean())
    before, before_truth, before_out = judged(run / "cvar")
    after, after_truth, after_out = judged(tmp_path / "cvar")
    assert before < after and after >= 0.98 * top, (before / top, after / top)
    low, high = after_out["egg_mass_mg_posterior_90"]
    assert low <= after_truth <= high, (low, after_truth, high)
    error = {"before": before_out["egg_mass_mg"] / before_truth - 1,
             "after": after_out["egg_mass_mg"] / after_truth - 1}
    assert abs(error["after"]) < abs(error["before"]) / 2, error
