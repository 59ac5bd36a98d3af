"""Operations (SPEC section 8): the cycle length as a decision, a room of staggered cages and
the feed as a decision, each checked against an independent computation or a property the
true optimum has."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bsf_robust.cli import main
from bsf_robust.control import ObjectiveWeights, OCPSettings, ScheduleOptimizer, optimize
from bsf_robust.model import DYNAMIC_PARAMETER_NAMES, THETA_INDEX
from bsf_robust.operations import FeedCosts, extend, search_cycles
from bsf_robust.parameters import Cage
from bsf_robust.planning import ScenarioPool
from bsf_robust.posterior import ParameterDraws
from bsf_robust.schedule import Schedule
from bsf_robust.simulate import BatchSimulator, Simulator
from bsf_robust.stages import OptimizeSettings, PlanCageOptions, run_optimize

#: Cycle lengths of the tests: the 14-day scenario function is compiled for the other tests
#: too, and the best cycle of the paper's parameters (7 days with one day's turnaround) lies
#: inside.
CYCLE = "5:14"


def cycle_plan(paper, turnaround: int, weights=ObjectiveWeights()) -> dict:
    settings = OptimizeSettings(OCPSettings(weights=weights), cycle=CYCLE,
                                turnaround_days=turnaround)
    return run_optimize(settings, paper, None, {})


def test_reported_throughput_is_the_resimulated_schedules(paper):
    """Eggs per cage-day of the best cycle equal a fresh simulation of the returned schedule
    over its N days (the Simulator, not the NLP's padded function), divided by N + D."""
    plan = cycle_plan(paper, 1)
    n = plan.summary["cycle_days"]
    assert plan.schedule.n_days == n
    final = Simulator().simulate(plan.schedule, paper, Cage()).egg_mass_mg_final
    assert plan.summary["egg_mass_per_cage_day"] == pytest.approx(final / (n + 1), rel=1e-9)
    rows = {r["cycle_days"]: r for r in plan.summary["cycle_search"]}
    bench = Simulator().simulate(Schedule.benchmark(n), paper, Cage()).egg_mass_mg_final
    assert rows[n]["benchmark_egg_mass_per_cage_day"] == pytest.approx(bench / (n + 1),
                                                                       rel=1e-9)
    # The optimised cycle beats the benchmark climate's best cycle (the paper's 25 C / 16 h).
    assert plan.summary["egg_mass_per_cage_day"] > plan.summary["benchmark_cycle"][
        "egg_mass_per_cage_day"]


def test_best_egg_mass_never_falls_as_the_cycle_grows(paper):
    """Without input costs the N-day optimum m*(N) is non-decreasing: eggs are never lost
    (Eq. 21's rate is >= 0), so N + 1 days can repeat the N-day plan and lay more."""
    free = OCPSettings(weights=ObjectiveWeights(R11=0.0, R22=0.0))
    search = search_cycles(paper.theta()[None, :], free, (5, 14))
    eggs = np.array([r.egg_mass_mg[0] for r in search.results])
    assert all(r.success for r in search.results)
    assert np.all(np.diff(eggs) >= -1e-6 * eggs[1:]), eggs
    assert eggs[-1] > eggs[0] * 1.2  # the test sees growth, not a flat line


def test_a_longer_turnaround_never_shortens_the_best_cycle(paper):
    """m(N) / (N + D) has increasing differences in N and D, so the best N cannot fall as
    the turnaround D grows; with these parameters it does move (the test can tell). The
    N-day optima do not depend on D: one search, judged for each D as the plan is."""
    search = search_cycles(paper.theta()[None, :], OCPSettings(), (5, 14))
    best = [int(search.cycle_days[search.best(d)]) for d in (0, 1, 3, 10)]
    assert best == sorted(best), best
    assert best[-1] > best[0], best
    assert best[1] == cycle_plan(paper, 1).summary["cycle_days"]  # as optimize chooses


def test_a_room_of_one_late_cage_is_the_single_cage_ocp(paper):
    """A room whose one cage is stocked on day 2 of 6 lays as a 4-day cage: its days 2..5
    are the 4-day optimum and days 0-1 cost the least effort (ambient 20 C, the 2 h light
    floor: R22 * 2^2 a day), so the objective is the 4-day one plus 2 x 4."""
    theta = paper.theta()[None, :]
    single = optimize(theta, OCPSettings(n_days=4), horizon=6)
    room = optimize(theta, OCPSettings(n_days=6, cage_starts=(2,)),
                    starts=(Schedule(np.r_[20.0, 20.0, single.schedule.temperature_c],
                                     np.r_[16.0, 16.0, single.schedule.light_h]),
                            Schedule.benchmark(6)))
    assert room.objective == pytest.approx(single.objective + 8.0, rel=1e-6)
    np.testing.assert_allclose(room.schedule.temperature_c[2:], single.schedule.temperature_c,
                               atol=0.05)
    np.testing.assert_allclose(room.schedule.temperature_c[:2], 20.0, atol=0.05)
    np.testing.assert_allclose(room.schedule.light_h[:2], 2.0, atol=0.05)
    assert room.egg_mass_mg[0] == pytest.approx(single.egg_mass_mg[0], rel=1e-6)


def test_a_room_is_judged_by_each_cage_simulated_on_its_own(paper):
    """The room's objective and egg mass equal independent simulations of each cage, each
    under the room's climate from its stocking day for its own number of days."""
    settings = OCPSettings(n_days=6, cage_starts=(0, 3))
    room = ScheduleOptimizer(settings).solve(paper.theta()[None, :])
    sim, eggs = Simulator(), []
    for start in (0, 3):
        climate = Schedule(room.schedule.temperature_c[start:], room.schedule.light_h[start:])
        eggs.append(sim.simulate(climate, paper, Cage()).egg_mass_mg)
    q, s = settings.weights.Q, settings.weights.S
    loss = -sum(s * e[-1] + q * e[:-1].sum() for e in eggs) / 1000
    effort = settings.weights.effort(room.schedule.temperature_c, room.schedule.light_h)
    assert room.objective == pytest.approx(loss + effort, rel=1e-9)
    assert room.egg_mass_mg[0] == pytest.approx(eggs[0][-1] + eggs[1][-1], rel=1e-9)
    bench = ScheduleOptimizer(settings).solve(paper.theta()[None, :], Schedule.benchmark(6))
    assert room.success and room.objective <= bench.objective + 1e-6


def feed_plan(paper, costs: FeedCosts):
    settings = OptimizeSettings(OCPSettings(n_days=6), cage=PlanCageOptions(feed="auto"),
                                feed_costs=costs)
    return run_optimize(settings, paper, None, {}).summary


def test_feed_auto_with_equal_costs_picks_the_most_eggs_and_costs_can_overrule(paper):
    """Equal feed costs shift every feed's objective alike, so the best is the feed of the
    most eggs (milk, with Table II's k_fed2); a prohibitive milk price moves the choice."""
    equal = feed_plan(paper, FeedCosts(0.01, 0.01, 0.01, 0.01))
    eggs = {feed: row["egg_mass_mg"] for feed, row in equal["feeds"].items()}
    assert set(eggs) == {"none", "water", "agar", "milk"}
    assert equal["feed"] == max(eggs, key=eggs.get) == "milk"
    dear = feed_plan(paper, FeedCosts(milk=100.0))
    assert dear["feed"] != "milk"
    assert dear["feeds"]["milk"]["objective_with_feed_cost"] > dear["feeds"]["milk"][
        "objective"]


def test_extend_repeats_the_last_day():
    schedule = Schedule(np.array([20.0, 30.0]), np.array([5.0, 10.0]))
    longer = extend(schedule, 4)
    np.testing.assert_array_equal(longer.temperature_c, [20, 30, 30, 30])
    np.testing.assert_array_equal(extend(longer, 1).light_h, [5.0])


@pytest.mark.parametrize("args, words", [
    (["--cycle", "9:6"], "--cycle needs 1 <= MIN <= MAX"),
    (["--cycle", "six"], "--cycle must be MIN:MAX"),
    (["--cage-starts", "0,20"], "--cage-starts must be distinct days 0..13"),
    (["--cage-starts", "0,x"], "--cage-starts must be whole days"),
    (["--cycle", "5:8", "--cage-starts", "0,4"], "--cycle plans one cage"),
    (["--cycle", "5:8", "--mode", "mean", "--scenarios", "auto"], "not auto"),
])
def test_operations_input_errors_are_one_line(tmp_path, capsys, args, words):
    out = tmp_path / "plan"
    assert main(["optimize", *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and "\n" not in err and not out.exists()


def test_cycle_cli_writes_its_summary_rows_and_figure(tmp_path):
    out = tmp_path / "cycle"
    assert main(["optimize", "--cycle", "4:6", "--turnaround", "2", "--quiet", "--out",
                 str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert [r["cycle_days"] for r in summary["cycle_search"]] == [4, 5, 6]
    assert summary["turnaround_days"] == 2
    assert len((out / "schedule.csv").read_text().splitlines()) == summary["cycle_days"] + 1
    assert (out / "cycle.png").stat().st_size > 10_000
    assert summary["weights"]["Q"] == 0.0  # the running egg term is off in a cycle
    # The paper's parameters lay best over 7 days (D = 1): 6 is the end of the range.
    assert summary["cycle_days"] == 6
    assert "widen the range to see whether a longer one" in summary["warnings"][0]


def test_a_scenario_cycle_search_is_validated_on_held_out_cages(paper):
    """Mean mode over new cages (the paper's parameters, cages differing in k_ovi): every N
    is judged on held-out cages too (mean inside its band), and no N's plan is worse on its
    own scenarios than the nominal plan of that N (a warm start of it)."""
    draws = ParameterDraws(DYNAMIC_PARAMETER_NAMES, np.tile(
        [paper.theta()[THETA_INDEX[k]] for k in DYNAMIC_PARAMETER_NAMES], (80, 1)),
        "test draws", cage_sd=np.full(80, 0.3))
    settings = OptimizeSettings(OCPSettings(mode="mean"), scenarios="12", held_out=60,
                                cycle="4:6", turnaround_days=1)
    s = run_optimize(settings, paper, draws, {}).summary
    assert s["n_scenarios"] == 12 and s["held_out"]["draws"] == 60
    pool = ScenarioPool(draws, paper, Cage(), 0, 60, 12)
    theta = pool.scenarios(pool.scenario_index(12))
    for row in s["cycle_search"]:
        low, high = row["held_out"]["egg_mass_per_cage_day_band"]
        assert low <= row["held_out"]["egg_mass_per_cage_day"] <= high
        n = row["cycle_days"]
        plain = OCPSettings(n_days=n, weights=ObjectiveWeights(Q=0.0))
        nominal_n = optimize(paper.theta()[None, :], plain, horizon=6)
        value = plain.judge(nominal_n.schedule, theta, BatchSimulator(n).run)[0].mean()
        assert row["objective"] <= value + 1e-6 * abs(value)
    assert s["cycle_days"] == min(s["cycle_search"], key=lambda r: r[
        "objective_per_cage_day"])["cycle_days"]
