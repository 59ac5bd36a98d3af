"""A season that learns while it produces (SPEC section 13, issue 39): the season's
posterior and its exact updates, the value of a probe's census, and a season decided cycle
by cycle from outside against the same season simulated whole."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from bsf_robust.decisions.season import (
    Belief,
    Outcomes,
    SeasonDecision,
    SeasonWorld,
    Valuation,
    cage_name,
    decide,
    probe_values,
    run_season,
    season_worlds,
    shifted,
)
from bsf_robust.inference.posterior import ParameterDraws, Posterior
from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.model.census import CensusData, World
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.model.observation import NoiseDraws, ObservationNoise
from bsf_robust.model.schedule import Schedule
from bsf_robust.workflow.cli import main
from bsf_robust.workflow.stages.season import SeasonNextSettings, season_next
from tests.conftest import DATA, REPO

#: Settings small enough for a test: no refit (the fast update is always kept), few draws.
QUICK = dict(particles=60, scenarios=6, outcomes=6, max_probe_cages=1, min_ess=1.0,
             max_khat=100.0)


def _belief(paper, limbs=(38.0, 41.0), n=60, seed=0) -> Belief:
    """Two hypotheses about the egg curve's upper limb (T_let_egg), half the draws each,
    fecundity spread a little; cage sd 0.15, egg noise 0.1."""
    draws = ParameterDraws.from_prior(paper, n, sigma_log=0.03, seed=seed,
                                      names=("k_ovi", "gamma_f", "T_let_egg"))
    values = draws.values.copy()
    values[:, 2] = np.where(np.arange(n) % 2 == 0, *limbs)
    draws = replace(draws, values=values, cage_sd=np.full(n, 0.15))
    return Belief(draws, NoiseDraws(np.full(n, 0.1)), np.zeros(n), ())


def _world(paper, t_let_egg: float) -> SeasonWorld:
    """The paper's parameters with the egg curve's limb at ``t_let_egg``, no blank cells."""
    theta = paper.theta()
    theta[THETA_INDEX["T_let_egg"]] = t_let_egg
    return SeasonWorld(0, theta, 0.15, ObservationNoise(missing_fraction=0.0),
                       Schedule.benchmark(), np.tile(theta, (50, 1)), False)


def test_belief_survives_its_csv_exactly(paper):
    belief = _belief(paper)
    belief = replace(belief, log_weights=np.linspace(-3, 0, 60), seen=("a", "b"), refits=2)
    back = Belief.from_csv_text(belief.to_csv_text(), "belief.csv")
    assert back.draws.names == belief.draws.names and back.seen == ("a", "b")
    assert np.array_equal(back.draws.values, belief.draws.values)
    assert np.array_equal(back.log_weights, belief.log_weights)
    assert (back.refits, back.updates) == (2, 0)
    with pytest.raises(Exception, match="belief"):
        Belief.from_csv_text("nonsense", "belief.csv")


def test_updates_compose_and_hot_cages_find_the_limb_where_cool_ones_cannot(paper):
    """Exact Bayes: two cages at once is one then the other. A hot cage's census (the
    plan +6 C, where the two limbs differ) puts > 0.95 of the weight on the truth's limb;
    cages at 25 C, where the curves agree, leave the two hypotheses near even: data at the
    plan's temperatures alone never learn where the decision lives."""
    settings = SeasonDecision(**QUICK)
    belief = _belief(paper)
    world = _world(paper, 41.0)
    hot = shifted(Schedule.constant(30.0, 16, 14), 4.0)
    cages = [world.census(hot, f"hot{k}", settings, 1, 0, k) for k in range(2)]
    cool = [world.census(Schedule.benchmark(), f"cool{k}", settings, 1, 1, k)
            for k in range(2)]
    cal = CalibrationSettings()
    both, info = belief.updated(CensusData(tuple(cages)), settings, paper, cal, 0)
    one, _ = belief.updated(CensusData(tuple(cages[:1])), settings, paper, cal, 0)
    two, _ = one.updated(CensusData(tuple(cages)), settings, paper, cal, 0)
    assert info["method"] == "importance"
    np.testing.assert_allclose(both.weights, two.weights, atol=1e-12)
    same, nothing = both.updated(CensusData(tuple(cages)), settings, paper, cal, 0)
    assert same is both and nothing["method"] == "none"
    truth_limb = belief.draws.values[:, 2] == 41.0
    assert both.weights[truth_limb].sum() > 0.95
    flat, _ = belief.updated(CensusData(tuple(cool)), settings, paper, cal, 0)
    assert 0.2 < flat.weights[truth_limb].sum() < 0.8


def test_a_probe_is_worth_nothing_where_nothing_is_uncertain(paper):
    """The pre-posterior value of any census is exactly 0 when every draw is the same
    (the analytic limit), and so is its information; where the two limbs are open, a hot
    probe's census is worth more than 0 with confidence and carries information."""
    settings = SeasonDecision(**(QUICK | {"outcomes": 12}))
    sure = _belief(paper, limbs=(40.0, 40.0))
    sure = replace(sure, draws=replace(sure.draws, values=np.tile(sure.draws.values[0], (60, 1))))
    plan = Schedule.constant(31.0, 16, 14)  # where a limb at 36.5 or 41 C changes the best
    menu = [shifted(plan, s) for s in settings.menu_shifts_c]
    value = probe_values(sure, menu[-1], Outcomes.of(sure, plan, settings, paper, [2], 1),
                         Valuation.of(sure, menu, settings, paper, [0]), settings, paper, [1])
    assert value["objective"][0]["mean"] == 0.0
    assert abs(value["information_nats"][0]) < 1e-12  # exactly 0 up to rounding
    open_ = _belief(paper, limbs=(36.5, 41.0))
    value = probe_values(open_, shifted(plan, 4.0), Outcomes.of(open_, plan, settings, paper,
                                                                [2], 1),
                         Valuation.of(open_, menu, settings, paper, [0]), settings, paper, [1])
    assert value["information_nats"][0] > 0.3
    assert value["egg_mass_mg"][0]["ci"][0] > 0


@pytest.mark.slow
def test_a_probes_value_falls_as_the_plan_cages_between_teach_the_same(paper):
    """A cage j cycles on has seen j cycles of plan cages: at 31 C they teach the limb too,
    so a +4 C probe is worth less to the average later cage of an 8-cycle horizon than to
    the next cycle's (measured 1.9 against 6.2 mg, 4.7 and 3.5 over 2 and 4 cycles, the
    same outcomes throughout; the old rule credited every later cage with the next
    cycle's value). Past the lookahead each cycle gets the last computed
    one's: with a lookahead of 1, any horizon is worth exactly the next cycle's value."""
    settings = SeasonDecision(**(QUICK | {"outcomes": 24}))
    belief = _belief(paper, limbs=(36.5, 41.0))
    plan = Schedule.constant(31.0, 16, 14)
    menu = [shifted(plan, s) for s in settings.menu_shifts_c]
    valuation = Valuation.of(belief, menu, settings, paper, [0])

    def value(later: int, s=settings) -> dict:
        outcomes = Outcomes.of(belief, plan, s, paper, [2], later)
        return probe_values(belief, shifted(plan, 4.0), outcomes, valuation, s, paper,
                            [1])["egg_mass_mg"][0]

    next_cycle, horizon = value(1), value(8)
    assert next_cycle["ci"][0] > 0
    assert horizon["mean"] < 0.6 * next_cycle["mean"], (horizon, next_cycle)
    assert value(8, replace(settings, lookahead_cycles=1)) == next_cycle


@pytest.mark.slow
def test_dual_does_not_probe_in_the_last_cycle_and_plan_once_keeps_its_plan(paper):
    settings = SeasonDecision(**QUICK, cages=2)
    belief = _belief(paper)
    last = decide("dual", belief, settings, paper, 3, 1, None, None)
    assert [c["role"] for c in last.cages] == ["plan", "plan"] and not last.probes
    first = decide("plan-once", belief, settings, paper, 0, 5, None, None)
    later = decide("plan-once", _belief(paper, limbs=(36.0, 36.0)), settings, paper, 1, 4,
                   first.plan, first.plan)
    assert all(np.array_equal(u.temperature_c, first.plan.temperature_c)
               for u in later.schedules)
    with pytest.raises(Exception, match="unknown policy"):
        decide("greedy", belief, settings, paper, 0, 2, None, None)
    # A single cage is at most one probe, valued as one: with 200 cycles left the net of
    # two +4 C cages (which a single cage cannot be) exceeds one's, and was taken.
    alone = replace(settings, cages=1, max_probe_cages=2)
    one = decide("dual", _belief(paper, limbs=(36.5, 41.0)), alone, paper, 0, 200, None, None)
    assert len(one.schedules) == 1 and one.cages[0]["role"] == "probe"
    probe = next(p for p in one.probes if p["shift_c"] == one.cages[0]["shift_c"])
    assert one.cages[0]["information_nats"] == \
        probe["value_per_later_cage"]["information_nats"][0]


@pytest.mark.slow
def test_season_next_driven_from_outside_decides_as_the_simulated_season(paper, tmp_path):
    """Issue 39's check: ``season next`` called cycle by cycle, each cycle's census appended
    by hand (through the CSV a user keeps) and ``--from`` the last folder, gives the same
    schedules as ``run_season`` (what ``season simulate`` runs) for the same world and
    seeds."""
    census = CensusData.load(DATA)
    belief = _belief(paper)
    posterior = Posterior(None, belief.draws, belief.noise, census, CalibrationSettings(),
                          "test posterior")
    settings = SeasonNextSettings(**QUICK, cages=2, cycles_left=2, policy="dual")
    first = Belief.of_draws(belief.draws, belief.noise, tuple(e.name for e in census), paper,
                            settings.particles, settings.seed)
    world = season_worlds(World.load(REPO / "data" / "worlds" / "reference.toml").params, 0.15,
                          ObservationNoise(), first, paper, 1, 2.0, 0.0, 4.0, settings, 3,
                          100)[0]
    season = run_season(world, "dual", first, census, settings, paper, CalibrationSettings(),
                        2)
    data, previous = tmp_path / "census.csv", None
    census.save(data)
    for cycle in range(2):
        step = replace(settings, cycles_left=2 - cycle)
        artefact = season_next(step, CensusData.load(data), paper, posterior, previous, {})
        out = tmp_path / f"c{cycle:02d}"
        artefact.save(out)
        expected = season["cycles"][cycle]["schedules"]
        for cage, want in zip(artefact.summary["cages"], expected, strict=True):
            np.testing.assert_allclose(cage["temperature_c"], want["temperature_c"],
                                       atol=1e-6)
        sheet = CensusData.load(out / "next_cycle.csv")
        filled = tuple(world.census(e.schedule, e.name, settings, settings.seed, cycle, k)
                       for k, e in enumerate(sheet))
        assert [e.name for e in filled] == [cage_name(cycle, k) for k in range(2)]
        CensusData((*CensusData.load(data).experiments, *filled), census.provenance).save(data)
        previous = out


def test_season_commands_refuse_bad_input_in_one_line(tmp_path, capsys):
    code = main(["season", "next", "--data", str(DATA), "--from", str(tmp_path / "none"),
                 "--out", str(tmp_path / "out"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1 and "none" in err
    code = main(["season", "simulate", "--world", str(REPO / "data" / "worlds" /
                                                     "reference.toml"),
                 "--policies", "greedy", "--out", str(tmp_path / "s"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "--policies" in err and len(err.strip().splitlines()) == 1


def test_the_season_study_of_all_runs_common_cages_from_a_common_first_plan(quick_run):
    """``all``'s season step (quick: dual against plan-once): in each world both policies
    face the same oracle, run the same first plan on their plan cages in cycle 0 (so those
    cages lay the same eggs in the truth), plan-once repeats it every cycle (its share of
    the oracle is constant), dual probes only while cycles are left, and the report shows
    the study."""
    import json

    run, reports, _ = quick_run
    doc = json.loads((run / "season" / "season.json").read_text())
    seasons = {(s["world"], s["policy"]): s for s in doc["seasons"]}
    assert set(doc["policies"]) == {"dual", "plan-once"} and doc["worlds"] == 2
    for world in range(doc["worlds"]):
        dual, once = seasons[world, "dual"], seasons[world, "plan-once"]
        assert dual["oracle_egg_mass_mg"] == once["oracle_egg_mass_mg"]
        first = once["cycles"][0]
        k = dual["cycles"][0]["probes"]
        # Probes come first among a cycle's cages; the rest run the plan.
        assert dual["cycles"][0]["egg_mass_mg"][k:] == first["egg_mass_mg"][k:]
        assert dual["cycles"][0]["schedules"][k:] == first["schedules"][k:]
        assert len({c["ratio_to_oracle"] for c in once["cycles"]}) == 1
        assert dual["cycles"][-1]["probes"] == 0
    assert "A season that learns while it produces" in (reports / "report.md").read_text()


def test_a_blank_sheet_is_refused_not_marked_seen(paper):
    """A cage appended before its record is filled in would be marked seen with no
    likelihood, and its record never read once filled in: refused in one line instead."""
    from bsf_robust.decisions.season import Decision, next_cycle_census

    settings = SeasonDecision(**QUICK, cages=1)
    belief = _belief(paper)
    plan = Schedule.benchmark()
    sheet = next_cycle_census(Decision((plan,), ({"role": "plan"},), plan), settings, 0,
                              CensusData(()))
    with pytest.raises(Exception, match="hold no observations"):
        belief.updated(sheet, settings, paper, CalibrationSettings(), 0)


def test_the_study_pairs_policies_by_world_and_refuses_unpaired_seasons():
    """Regret differences are paired by world: known shares give known differences, and a
    policy missing a world's season is refused rather than paired with another world."""
    from bsf_robust.decisions.season import summarise

    def season(world, policy, share):
        cycles = [{"ratio_to_oracle": share, "probes": 0}] * 2
        return {"world": world, "policy": policy, "share_of_oracle": share, "cycles": cycles,
                "refits": 0}

    results = [season(0, "dual", 0.99), season(1, "dual", 0.97),
               season(0, "plan-once", 0.90), season(1, "plan-once", 0.95)]
    s = summarise(results, ("dual", "plan-once"), 2)
    diff = s["dual_against"]["plan-once"]["regret_difference"]
    assert diff["mean"] == pytest.approx(((0.10 - 0.01) + (0.05 - 0.03)) / 2)
    assert s["dual_against"]["plan-once"]["relative"] == pytest.approx(0.055 / 0.075)
    with pytest.raises(Exception, match="different worlds"):
        summarise(results[:3], ("dual", "plan-once"), 2)
