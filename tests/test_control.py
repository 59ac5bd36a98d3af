"""Optimal control: paper objective, scenario OCP identities, KKT, out-of-sample evaluation."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from bsf_robust.core.errors import NumericalError
from bsf_robust.decisions.control import (
    CHANCE_VIOLATED,
    NON_FINITE_START,
    ControlBox,
    Economics,
    OCPSettings,
    ScheduleOptimizer,
    chance_excess,
    default_starts,
    optimize,
    paper_objective,
)
from bsf_robust.decisions.evaluate import NamedSchedule, PairedDifference, evaluate
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import Simulator
from bsf_robust.workflow.cli import main
from bsf_robust.workflow.worlds import egg_tail_scenarios


@pytest.fixture(scope="module")
def nominal(paper):
    return optimize(paper.theta()[None, :], OCPSettings())


@pytest.fixture(scope="module")
def draws(paper):
    return ParameterDraws.from_prior(paper, 400, sigma_log=0.2, seed=5)


def simulated_objective(schedule, paper):
    traj = Simulator().simulate(schedule, paper)
    return float(paper_objective(traj.egg_mass_mg, schedule)), traj


def test_nominal_beats_benchmark_like_the_paper(nominal, paper):
    j_opt, traj = simulated_objective(nominal.schedule, paper)
    j_bench, bench = simulated_objective(Schedule.benchmark(), paper)
    assert j_opt < j_bench
    assert traj.egg_mass_mg_final > 1.1 * bench.egg_mass_mg_final  # paper: +13 %
    assert nominal.schedule.sum_light_h < 0.5 * 224  # paper: 72 h vs 224 h
    assert traj.day_egg_mass_reaches(400) <= 7 < bench.day_egg_mass_reaches(400)  # paper: 6 d
    # The reported objective is the simulated one: the NLP and the simulator agree.
    assert nominal.objective == pytest.approx(j_opt, rel=1e-8)


def test_optimum_respects_bounds_and_kkt(nominal, paper):
    sch = nominal.schedule
    # IPOPT's own control variables (scaled to [0, 1], before any clipping) respect the box
    # up to its bound relaxation (1e-8 relative); some sit on it (light at 2 h).
    v = nominal.scaled_controls
    assert v.min() >= -1e-7 and v.max() <= 1 + 1e-7
    assert np.isclose(v[1], 0.0, atol=1e-6).any()
    np.testing.assert_allclose(sch.controls(), np.vstack([15 + 25 * v[0], 2 + 22 * v[1]]),
                               atol=1e-5)
    assert nominal.kkt["dual_infeasibility"] < 1e-5
    # Independent check by finite differences of the simulated objective: interior controls
    # have ~zero gradient, controls at a bound are pushed against it.
    h = 1e-4
    for row, (lo, hi) in ((0, (15, 40)), (1, (2, 24))):
        for k in range(sch.n_days):
            values = sch.controls().copy()
            x = values[row, k]
            up, down = values.copy(), values.copy()
            up[row, k] = min(x + h, hi)
            down[row, k] = max(x - h, lo)
            j_up = simulated_objective(Schedule(*up), paper)[0]
            j_down = simulated_objective(Schedule(*down), paper)[0]
            grad = (j_up - j_down) / (up[row, k] - down[row, k])
            if x - lo < 1e-3:
                assert grad > -1.0, (row, k, grad)  # at the lower bound: J rises inward
            elif hi - x < 1e-3:
                assert grad < 1.0, (row, k, grad)
            else:
                assert abs(grad) < 5.0, (row, k, grad)  # |J| ~ 1e5: stationary


def test_one_scenario_equals_nominal(nominal, paper):
    one = optimize(paper.theta()[None, :], OCPSettings(mode="mean"))
    np.testing.assert_allclose(one.schedule.controls(), nominal.schedule.controls(), atol=1e-3)
    assert one.objective == pytest.approx(nominal.objective, rel=1e-8)


@pytest.mark.slow
def test_identical_scenarios_all_modes_agree(nominal, paper):
    """Same optimal value in every mode. (The optimum is flat in the late-day temperatures,
    so the schedules themselves may differ by a degree there at equal objective.)"""
    # Four, not three: with three identical scenarios the mean mode from the benchmark start
    # reaches the optimum but its dual infeasibility stalls at 2.8e-8 (tolerance 1e-8) until
    # the iteration limit, 3 s a solve; the other start converges, so the result is the same.
    theta = np.tile(paper.theta(), (4, 1))
    for mode in ("mean", "cvar", "worst"):
        result = optimize(theta, OCPSettings(mode=mode, alpha=0.3))
        assert result.objective == pytest.approx(nominal.objective, rel=1e-6), mode
        assert simulated_objective(result.schedule, paper)[0] == pytest.approx(
            nominal.objective, rel=1e-6), mode
        np.testing.assert_allclose(result.schedule.light_h, nominal.schedule.light_h, atol=0.5)


@pytest.mark.slow
def test_cvar_at_alpha_one_is_the_mean(paper, draws):
    theta = draws.theta(paper, index=np.arange(8))
    mean = optimize(theta, OCPSettings(mode="mean"))
    cvar = optimize(theta, OCPSettings(mode="cvar", alpha=1.0))
    assert cvar.objective == pytest.approx(mean.objective, rel=1e-6)
    assert cvar.scenario_objectives.mean() == pytest.approx(mean.objective, rel=1e-6)
    # Risk ordering of the optimal values: mean <= CVaR_0.25 <= worst case.
    cvar25 = optimize(theta, OCPSettings(mode="cvar", alpha=0.25))
    worst = optimize(theta, OCPSettings(mode="worst"))
    assert mean.objective <= cvar25.objective + 1e-6 <= worst.objective + 2e-6
    # At its optimum the worst-case objective is the largest scenario objective.
    assert worst.objective == pytest.approx(worst.scenario_objectives.max(), rel=1e-6)


def test_multiple_shooting_is_consistent(paper):
    result = ScheduleOptimizer(OCPSettings(transcription="multiple"), 1).solve(
        paper.theta()[None, :])
    assert result.success
    assert result.objective == pytest.approx(simulated_objective(result.schedule, paper)[0],
                                             rel=1e-6)


def test_ipopt_failure_is_a_numerical_error(paper):
    with pytest.raises(NumericalError, match="Maximum_Iterations_Exceeded"):
        optimize(paper.theta()[None, :], OCPSettings(max_iter=2))


def test_profit_objective_and_economics(paper):
    econ = Economics()
    assert econ.heating_kwh([20.0])[0] == 0.0
    assert econ.heating_kwh([30.0])[0] == pytest.approx(1.5 * 10 * 24 / 1000)
    assert econ.heating_kwh([15.0])[0] == pytest.approx(1.5 * 5 / 3 * 24 / 1000)
    result = optimize(paper.theta()[None, :], OCPSettings(objective="profit"))
    bench = Schedule.benchmark()
    traj = Simulator().simulate(result.schedule, paper)
    profit = econ.report(result.schedule, traj.egg_mass_mg_final)["profit_eur"]
    bench_profit = econ.report(bench, Simulator().simulate(bench, paper).egg_mass_mg_final)
    assert profit > bench_profit["profit_eur"]


def test_robust_schedule_beats_benchmark_out_of_sample(paper, draws):
    used = np.arange(20)
    robust = optimize(draws.theta(paper, index=used), OCPSettings(mode="mean"))
    entry = NamedSchedule("mean", robust.schedule, tuple(used.tolist()), "mean")
    result = evaluate([entry], draws, paper, limit=200, seed=1, evpi_draws=3)
    assert not set(result.held_out.tolist()) & set(used.tolist())  # disjoint
    assert result.held_out.size == 200
    assert result.stats["mean"].mean > result.stats["benchmark"].mean
    assert result.stats["mean"].prob_beats_benchmark > 0.9
    # The batched held-out statistics equal one-by-one simulations of the same draws.
    sim = Simulator()
    some = result.held_out[:5]
    for name, schedule in (("benchmark", Schedule.benchmark()), ("mean", robust.schedule)):
        finals = [sim.run(schedule, th).egg_mass_mg_final for th in draws.theta(paper,
                                                                                index=some)]
        np.testing.assert_allclose(result.egg_trajectories[name][:5, -1], finals, rtol=1e-9)
    # EVPI draws are a seeded random subset of the held-out draws, not the first ones.
    assert set(result.evpi_draws) <= set(result.held_out)
    assert list(result.evpi_draws) != list(result.held_out[:3])
    evpi = result.evpi["mean"]
    assert evpi.mean >= -1e-3 * abs(result.stats["mean"].paper_objective_mean)


def test_evpi_over_the_quick_runs_five_draws_covers_at_its_rate():
    """Issue 36 item 9: EVPI over 5 draws (the quick run's) had a normal interval, 29 %
    too narrow at n = 5 (it held the true mean in about 88 % of studies). 2,000 studies of
    5 skewed paired differences (per-draw EVPIs are >= 0 with a long tail), mean known:
    Student's t holds it in 93 % (the skew costs t a little), the normal in 87 %."""
    rng = np.random.default_rng(7)
    values = rng.gamma(4.0, 1.0, (2000, 5))  # mean 4
    hits = [(d := PairedDifference.of(v)).ci_low <= 4.0 <= d.ci_high for v in values]
    assert 0.91 <= np.mean(hits) <= 0.97
    normal = [abs(v.mean() - 4.0) <= 1.96 * v.std(ddof=1) / np.sqrt(5) for v in values]
    assert np.mean(normal) < 0.9


@pytest.mark.slow
def test_optimize_and_evaluate_cli(tmp_path, capsys, monkeypatch):
    out_nom, out_mean, out_eval = tmp_path / "nom", tmp_path / "mean", tmp_path / "eval"
    assert main(["optimize", "--mode", "nominal", "--out", str(out_nom)]) == 0
    assert main(["optimize", "--mode", "mean", "--scenarios", "10", "--out", str(out_mean)]) == 0
    summary = json.loads((out_mean / "summary.json").read_text())
    for key in ("mode", "solver_status", "objective", "sum_temperature_cd", "sum_light_h",
                "egg_mass_mg", "scenarios_used", "solve_seconds"):
        assert key in summary
    assert len(summary["scenarios_used"]) == 10
    assert main(["evaluate", "--schedule", str(out_nom / "schedule.csv"), "--schedule",
                 str(out_mean / "schedule.csv"), "--draws", "100", "--evpi-draws", "0",
                 "--out", str(out_eval)]) == 0
    evaluation = json.loads((out_eval / "evaluation.json").read_text())
    assert set(evaluation) == {"benchmark", "nominal", "mean"}
    for key in ("mean", "sd", "p05", "p50", "p95", "cvar05", "prob_beats_benchmark",
                "sum_temperature_cd", "sum_light_h"):
        assert key in evaluation["mean"]
    # IPOPT failure -> exit code 1 with the status.
    import bsf_robust.workflow.stages.optimize as stages

    def failing(*args, **kwargs):
        raise NumericalError("IPOPT failed: Infeasible_Problem_Detected")

    monkeypatch.setattr(stages, "optimize", failing)
    assert main(["optimize", "--mode", "nominal", "--out", str(tmp_path / "x")]) == 1
    assert "Infeasible_Problem_Detected" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.slow
def test_smooth_cvar_form_reaches_the_exact_epigraph_optimum(paper, draws):
    """The softplus CVaR (default) and the exact epigraph form reach the same optimal CVaR
    (exactly re-evaluated) from the same start, and the same chance-constrained plan."""
    theta = draws.theta(paper, index=np.arange(40))
    for extra in ({"mode": "cvar", "alpha": 0.2},
                  {"mode": "mean", "min_egg_mass_mg": 300.0, "confidence": 0.8}):
        smooth, exact = (ScheduleOptimizer(OCPSettings(**extra, cvar_form=form), 40).solve(
            theta, Schedule.constant(33.0, 10.0, 14)) for form in ("smooth", "epigraph"))
        assert smooth.success and exact.success, extra
        assert smooth.objective == pytest.approx(exact.objective, rel=1e-4), extra
        np.testing.assert_allclose(smooth.schedule.temperature_c,
                                   exact.schedule.temperature_c, atol=0.5)


@pytest.mark.slow
def test_mean_and_cvar_converge_on_a_heavy_tailed_scenario_set(paper):
    """The issue's failing case: new cages whose egg curve falls off anywhere from about 36 C
    (T_let_egg ~ N(40, 1.75), dT_egg lognormal) spread the losses of one schedule over a
    factor of 5. With IPOPT's default quasi-Newton memory of 6 the mean mode ends at the
    iteration limit on such sets (benchmarks/ocp_heavy_tails.py); with the full-rank memory
    both modes converge from both warm starts, to the same optimum."""
    theta = egg_tail_scenarios(paper, 100, seed=2)
    spread = np.ptp(np.log(-ScheduleOptimizer(OCPSettings(mode="mean"), len(theta))
                           .solve(theta).scenario_objectives))
    assert spread > np.log(3)  # heavy-tailed indeed
    for mode in ("mean", "cvar"):
        optimizer = ScheduleOptimizer(OCPSettings(mode=mode), len(theta))
        results = [optimizer.solve(theta, start) for start in default_starts(14)]
        assert all(r.status == "Solve_Succeeded" for r in results), mode
        assert all(r.iterations < 150 for r in results), mode
        assert results[0].objective == pytest.approx(results[1].objective, rel=2e-3), mode


def test_a_warm_start_where_states_overflow_is_reported_not_solved(paper):
    """A cage whose energy curve falls off at 26 C (dT 4 C) loses its reserves faster at
    35 C than the integrator can follow (its states are NaN): that warm start is reported
    with its own status, and optimize names the cause when no start is left."""
    collapsing = paper.theta().copy()
    collapsing[THETA_INDEX["T_let_energy"]], collapsing[THETA_INDEX["dT_energy"]] = 26.0, 4.0
    theta = np.vstack([paper.theta(), collapsing])
    hot = Schedule.constant(35.0, 8.0, 14)
    result = ScheduleOptimizer(OCPSettings(mode="mean"), 2).solve(theta, hot)
    assert result.status == NON_FINITE_START and not result.success
    with pytest.raises(NumericalError, match="--max-extrapolation"):
        optimize(theta, OCPSettings(mode="mean"), starts=(hot,))


def test_one_scenario_cvar_warm_start_gives_each_variable_its_role(paper):
    """The smoothed CVaR has one auxiliary variable, eta, started at the loss (the VaR of one
    scenario); the epigraph t of the worst case starts at the worst loss."""
    optimizer = ScheduleOptimizer(OCPSettings(mode="cvar", alpha=0.5), 1)
    warm = optimizer.warm_start(paper.theta()[None, :], Schedule.benchmark())
    roles = warm["roles"]
    assert list(np.unique(roles)) == ["controls", "eta"]
    eta = warm["x0"][roles == "eta"]
    assert eta.size == 1
    assert eta[0] == pytest.approx(-1.0)  # the loss in units of the warm start's loss
    assert np.all(warm["lbx"] <= warm["x0"]) and np.all(warm["x0"] <= warm["ubx"])
    # The exact epigraph form adds z (the excess over VaR), started at max(L - eta, 0) = 0,
    # also when there is one scenario and z has the size of eta.
    epigraph = ScheduleOptimizer(OCPSettings(mode="cvar", alpha=0.5, cvar_form="epigraph"), 1)
    warm = epigraph.warm_start(paper.theta()[None, :], Schedule.benchmark())
    assert warm["x0"][warm["roles"] == "eta"] == pytest.approx(-1.0)
    assert warm["x0"][warm["roles"] == "z"] == 0.0
    worst = ScheduleOptimizer(OCPSettings(mode="worst"), 3).warm_start(
        np.tile(paper.theta(), (3, 1)), Schedule.benchmark())
    assert worst["x0"][worst["roles"] == "t"] == pytest.approx(-1.0)


def test_the_warm_start_is_judged_where_ipopt_starts_inside_the_trust_region(paper):
    """A start at 40 C with a trust region up to 33 C: IPOPT starts from the clipped
    schedule, so its loss scale (and the non-finite check) is that schedule's, not 40 C's."""
    optimizer = ScheduleOptimizer(OCPSettings(n_days=6), 1)
    theta = paper.theta()[None, :]
    box = ControlBox((20.0, 33.0))
    warm = optimizer.warm_start(theta, Schedule.constant(40.0, 12.0, 6), box)
    clipped = Schedule.constant(33.0, 12.0, 6)

    def egg_loss(schedule):
        eggs = Simulator().simulate(schedule, paper).egg_mass_mg[None, :]
        return abs(OCPSettings(n_days=6).objectives(schedule, eggs)[0] - OCPSettings(
            n_days=6).input_cost(schedule.temperature_c, schedule.light_h))

    assert float(warm["loss_scale"]) == pytest.approx(egg_loss(clipped), rel=1e-9)
    # Days already applied stay as applied, even outside the model's box (a dark day).
    applied = Schedule(np.array([25.0, 25.0]), np.array([0.0, 16.0]))
    warm = optimizer.warm_start(theta, Schedule.constant(40.0, 12.0, 6),
                                ControlBox((20.0, 33.0), applied))
    expected = egg_loss(Schedule(np.r_[25.0, 25.0, np.full(4, 33.0)],
                                 np.r_[0.0, 16.0, np.full(4, 12.0)]))
    assert float(warm["loss_scale"]) == pytest.approx(expected, rel=1e-9)


def test_the_chance_variable_starts_inside_its_box_for_any_target(paper, draws):
    """The chance constraint's shortfall is in units of the larger of M and the mean egg
    mass: with M = 1 mg (cages lay hundreds) its CVaR variable still starts inside its box
    (in units of M it started at about -300 against a box of +-50)."""
    theta = draws.theta(paper)[:20]
    optimizer = ScheduleOptimizer(OCPSettings(n_days=6, mode="mean", min_egg_mass_mg=1.0), 20)
    warm = optimizer.warm_start(theta, Schedule.benchmark(6))
    eta = warm["x0"][warm["roles"] == "eta_c"]
    low, high = warm["lbx"][warm["roles"] == "eta_c"], warm["ubx"][warm["roles"] == "eta_c"]
    assert low <= eta <= high and abs(eta[0]) < 1.0


def test_a_returned_schedule_that_breaks_the_chance_constraint_is_a_failure(paper, draws):
    """IPOPT's acceptable level admits a violated constraint: the exact CVaR form is checked
    on the returned schedule (IPOPT faked to stop 'acceptably' at the benchmark, which no
    cage turns into 10 g of eggs)."""
    theta = draws.theta(paper)[:5]
    settings = OCPSettings(n_days=6, mode="mean", min_egg_mass_mg=10_000.0)
    optimizer = ScheduleOptimizer(settings, 5)
    warm = optimizer.warm_start(theta, Schedule.benchmark(6))

    class AcceptableStop:
        def __call__(self, **kwargs):
            return {"x": warm["x0"]}

        def stats(self):
            return {"return_status": "Solved_To_Acceptable_Level", "success": True,
                    "iter_count": 3}

    optimizer.solver = AcceptableStop()
    result = optimizer.solve(theta, Schedule.benchmark(6))
    assert result.status == CHANCE_VIOLATED and not result.success
    assert chance_excess(settings, result.egg_mass_mg, 10_000.0) > 0.9


def test_the_ramp_limit_binds_only_from_the_first_free_day(paper):
    """A running cage whose census climate jumped 25 -> 35 C between two applied days, with
    --max-ramp 1: the plan is feasible (the applied jump is history), its first free day is
    within 1 C of the last applied one and every later step within 1 C."""
    applied = Schedule(np.array([25.0, 25.0, 35.0]), np.array([16.0, 16.0, 16.0]))
    settings = OCPSettings(n_days=6, max_ramp_c=1.0)
    result = optimize(paper.theta()[None, :], settings, box=ControlBox(applied=applied))
    temps = result.schedule.temperature_c
    np.testing.assert_array_equal(temps[:3], applied.temperature_c)
    assert np.abs(np.diff(temps[2:])).max() <= 1.0 + 1e-6
    assert result.success


def test_ipopt_prints_no_banner():
    """--quiet means quiet: IPOPT's banner (printed on the first solve of a process) is off."""
    code = ("from bsf_robust.decisions.control import OCPSettings, optimize\n"
            "from bsf_robust.model.parameters import paper_parameters\n"
            "optimize(paper_parameters().theta()[None, :], OCPSettings(n_days=6))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert "Ipopt" not in out.stdout + out.stderr, out.stdout


def test_every_planning_setting_says_what_it_means():
    """The report's settings table and --help take the meaning from each option: none is
    blank (economics and threads were)."""
    from bsf_robust.core.settings import describe
    from bsf_robust.workflow.stages import OptimizeSettings

    blank = [name for name, _, meaning in describe(OptimizeSettings()) if not meaning]
    assert not blank, blank
