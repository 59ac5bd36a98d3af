"""Census data: the shipped set, the generator, and one failing file per validation rule."""

from __future__ import annotations

import numpy as np
import pytest

from bsf_robust.core.errors import InputError
from bsf_robust.model.census import CENSUS_COLUMNS, CensusData, World, synthesize
from bsf_robust.model.observation import ObservationNoise, measure
from bsf_robust.model.parameters import FEEDS, paper_parameters
from bsf_robust.model.simulate import simulate
from bsf_robust.workflow.cli import main
from tests.conftest import REPO

SHIPPED = REPO / "data" / "synthetic" / "census.csv"
HEADER = ",".join(CENSUS_COLUMNS)


def test_shipped_census_covers_the_design_space():
    census = CensusData.load(SHIPPED)
    assert len(census) >= 6
    assert {e.cage.feed for e in census} == set(FEEDS)
    temps = np.concatenate([e.schedule.temperature_c for e in census])
    lights = np.concatenate([e.schedule.light_h for e in census])
    assert temps.min() <= 20 and temps.max() >= 32
    assert lights.min() <= 4 and lights.max() >= 16
    changing = [e for e in census if np.ptp(e.schedule.temperature_c) > 0
                or np.ptp(e.schedule.light_h) > 0]
    assert len(changing) >= 1
    assert census.provenance and "seed" in census.provenance[0]
    assert "parameter set" in census.provenance[0]


def test_generator_is_seeded_and_follows_the_model(tmp_path):
    a = synthesize(seed=5).to_csv_text()
    assert a == synthesize(seed=5).to_csv_text()
    assert a != synthesize(seed=6).to_csv_text()
    path = tmp_path / "c.csv"
    path.write_text(a)
    assert CensusData.load(path).to_csv_text() == a  # round trip
    # Without noise and blanks the observations are the model's trajectory (counts rounded).
    exact = synthesize(seed=0, observation=ObservationNoise(0.0, 0.0))
    bench = next(e for e in exact if e.name.startswith("base_"))
    traj = simulate()
    np.testing.assert_allclose(bench.egg_mass_mg, traj.egg_mass_mg, atol=1e-3)
    # Binomial survivors: the mean of many seeds approaches the model's survival curve.
    finals = [next(e for e in synthesize(seed=s) if e.name.startswith("base_"))
              for s in range(40)]
    mean_final = np.nanmean([e.females_alive[-1] for e in finals])
    assert mean_final == pytest.approx(traj.females_alive[-1], rel=0.05)


def _rows(*extra_rows: str, base: bool = True) -> str:
    rows = ["e1,0,25,16,water,10,10,10,10,0", "e1,1,25,16,water,10,10,9,10,1.5",
            "e1,2,,,water,10,10,8,9,3"] if base else []
    return "\n".join([HEADER, *rows, *extra_rows]) + "\n"


BAD = {
    "header_missing_column": (HEADER.replace(",feed", "") + "\n", 1, None, "header must be"),
    "header_wrong_order": (",".join(["day", "experiment", *CENSUS_COLUMNS[2:]]) + "\n", 1,
                           None, "wrong order"),
    "comments_only": ("# just a note\n", 2, None, "no header"),
    "no_rows": (HEADER + "\n", 2, None, "no data rows"),
    "cell_count": (_rows("e2,0,25,16,water,10,10,10,10"), 5, None, "cells"),
    "empty_name": (_rows(",0,25,16,water,10,10,10,10,0"), 5, "experiment", "empty"),
    "not_contiguous": (_rows("e2,0,25,16,water,10,10,10,10,0", "e2,1,,,water,10,10,10,10,0",
                             "e1,3,25,16,water,10,10,8,9,3"), 7, "experiment", "contiguous"),
    "unknown_feed": (_rows("e2,0,25,16,soup,10,10,10,10,0"), 5, "feed", "unknown feed"),
    "feed_changes": (_rows(base=False) + "e1,0,25,16,water,10,10,10,10,0\n"
                     "e1,1,25,16,milk,10,10,10,10,0\n", 3, "feed", "feed changes"),
    "n0_zero": (_rows("e2,0,25,16,water,0,10,0,10,0"), 5, "n_female_0", "positive integer"),
    "n0_fraction": (_rows("e2,0,25,16,water,10,2.5,10,2,0"), 5, "n_male_0", "positive integer"),
    "n0_changes": (_rows(base=False) + "e1,0,25,16,water,10,10,10,10,0\n"
                   "e1,1,25,16,water,10,12,10,10,0\n", 3, "n_male_0", "changes"),
    "day_not_zero": (_rows("e2,1,25,16,water,10,10,10,10,0"), 5, "day", "expected"),
    "day_gap": (_rows(base=False) + "e1,0,25,16,water,10,10,10,10,0\n"
                "e1,2,25,16,water,10,10,10,10,0\n", 3, "day", "without gaps"),
    "day_not_integer": (_rows("e2,0.5,25,16,water,10,10,10,10,0"), 5, "day", "integer"),
    "temperature_high": (_rows("e2,0,41,16,water,10,10,10,10,0", "e2,1,,,water,10,10,10,10,0"),
                         5, "temperature_c", "domain"),
    "temperature_low": (_rows("e2,0,14,16,water,10,10,10,10,0", "e2,1,,,water,10,10,10,10,0"),
                        5, "temperature_c", "domain"),
    "light_high": (_rows("e2,0,25,25,water,10,10,10,10,0", "e2,1,,,water,10,10,10,10,0"),
                   5, "light_h", "domain"),
    "climate_half_blank": (_rows("e2,0,25,,water,10,10,10,10,0", "e2,1,,,water,10,10,10,10,0"),
                           5, "light_h", "blank climate"),
    "climate_blank_before_end": (_rows("e2,0,,,water,10,10,10,10,0",
                                       "e2,1,,,water,10,10,10,10,0"), 5, "temperature_c",
                                 "only the last day"),
    "not_a_number": (_rows("e2,0,warm,16,water,10,10,10,10,0"), 5, "temperature_c",
                     "not a number"),
    "not_finite": (_rows("e2,0,25,16,water,10,10,inf,10,0"), 5, "females_alive", "finite"),
    "negative_count": (_rows("e2,0,25,16,water,10,10,-1,10,0"), 5, "females_alive", "negative"),
    "fractional_count": (_rows("e2,0,25,16,water,10,10,9.5,10,0"), 5, "females_alive",
                         "whole number"),
    "count_above_start": (_rows("e2,0,25,16,water,10,10,11,10,0"), 5, "females_alive",
                          "exceeds the start count"),
    "count_rises": (_rows("e2,0,25,16,water,10,10,10,8,0", "e2,1,25,16,water,10,10,10,,0",
                          "e2,2,,,water,10,10,10,9,0"), 7, "males_alive", "never rise"),
    "egg_mass_falls": (_rows("e2,0,25,16,water,10,10,10,10,2", "e2,1,,,water,10,10,10,10,1"),
                       6, "egg_mass_mg", "cumulative"),
    "negative_egg_mass": (_rows("e2,0,25,16,water,10,10,10,10,-0.1"), 5, "egg_mass_mg",
                          "negative"),
    "single_day": (_rows("e2,0,25,16,water,10,10,10,10,0"), 5, None, "single day"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_each_rule_rejects_a_bad_file(tmp_path, case):
    text, line, column, rule = BAD[case]
    path = tmp_path / f"{case}.csv"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        CensusData.load(path)
    message = err.value.one_line()
    assert f"{path}:{line}" in message, message
    if column:
        assert f"column '{column}'" in message, message
    assert rule in message, message


@pytest.mark.parametrize("case", ["count_rises", "unknown_feed", "header_missing_column"])
def test_cli_reports_bad_census_in_one_line_and_writes_nothing(tmp_path, capsys, case):
    text, line, _, rule = BAD[case]
    path = tmp_path / "bad.csv"
    path.write_text(text)
    out = tmp_path / "fit"
    assert main(["fit", "--data", str(path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and f"{path}:{line}" in err and rule in err
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


def test_missing_cells_are_allowed(tmp_path):
    path = tmp_path / "gaps.csv"
    path.write_text(_rows("e2,0,25,16,agar,10,10,10,,0", "e2,1,25,16,agar,10,10,,,",
                          "e2,2,,,agar,10,10,7,6,2"))
    census = CensusData.load(path)
    gaps = census.experiments[1]
    assert np.isnan(gaps.males_alive[0]) and np.isnan(gaps.egg_mass_mg[1])
    assert gaps.females_alive[2] == 7 and gaps.cage.feed == "agar"


def test_synth_cli_writes_a_loadable_file(tmp_path):
    out = tmp_path / "s.csv"
    assert main(["synth", "--out", str(out), "--seed", "3"]) == 0
    assert len(CensusData.load(out)) == 8
    assert main(["synth", "--out", str(out), "--seed", "3", "--missing", "2"]) == 2
    assert len(CensusData.load(out)) == 8  # still the earlier file


def test_world_toml_draws_cages_with_their_own_fecundity(tmp_path):
    world_file = tmp_path / "world.toml"
    world_file.write_text(
        'parameters = "%s"\n[values]\nk_ovi = 0.5\nT_let_egg = 37.0\n[cages]\nsd = 0.3\n'
        '[observation]\negg_sigma_log = 0.0\nmissing_fraction = 0.0\n'
        '[[experiment]]\nname = "a"\nfeed = "water"\nn0 = 200\ndays = 5\n'
        'temperature_c = [25, 26, 27, 28, 29]\nlight_h = 12\n'
        '[[experiment]]\nname = "b"\nfeed = "milk"\nn0 = 100\ndays = 3\n'
        'temperature_c = 30\nlight_h = 16\n' % (REPO / "data/parameters/paper.toml"))
    world = World.load(world_file)
    assert world.params.dynamic()["k_ovi"] == 0.5 and world.params.logan_egg.T_let == 37.0
    census = world.synthesize(seed=3)
    assert census.to_csv_text() == world.synthesize(seed=3).to_csv_text()
    assert [e.name for e in census] == ["a", "b"]
    # Without noise the eggs are the model's with the cage's own k_ovi (egg mass is linear
    # in k_ovi): the recorded effect times the world's k_ovi reproduces them.
    effects = dict(part.rsplit(" ", 1) for part in census.provenance[-1].split(": ", 2)[2]
                   .split(", "))
    for exp in census:
        scaled = world.params.with_dynamic(k_ovi=0.5 * float(effects[exp.name]))
        traj = simulate(exp.schedule, scaled, exp.cage)
        np.testing.assert_allclose(exp.egg_mass_mg, traj.egg_mass_mg, rtol=1e-3, atol=2e-3)


@pytest.mark.parametrize("values, problem", [
    ("T_let_energy = 60.0", "the energy Logan-10 curve is not positive"),
    ("k_nope = 1.0", "unknown parameter 'k_nope'"),
    ("k_ovi = 'high'", "k_ovi must be a number"),
])
def test_bad_world_is_one_line_exit_2(tmp_path, capsys, values, problem):
    world = tmp_path / "world.toml"
    world.write_text(f"[values]\n{values}\n")
    out = tmp_path / "census.csv"
    assert main(["synth", "--world", str(world), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.splitlines() == [f"bsf-robust: error: {world}: {err.split(': ', 3)[-1]}"]
    assert problem in err and not out.exists()


def test_beta_binomial_deaths_have_the_variance_of_their_formula():
    """Known moments: survivors of n flies at survival S with intra-cage correlation rho
    have mean n S and variance n S (1 - S) (1 + (n - 1) rho); the binomial (the default)
    keeps its n S (1 - S) and its random numbers (the shipped census is unchanged)."""
    n, survival, rho = 500, 0.9, 0.02
    levels = np.zeros((40_000, 2, 3))
    levels[:, 0, :2], levels[:, 1, :2] = n, n * survival
    levels[:, 1, 2] = 1.0
    rng = np.random.default_rng(0)
    over = ObservationNoise(likelihood="beta-binomial", death_dispersion=rho).sample(
        levels, rng, blanks=False)[:, 1, 0]
    plain = ObservationNoise().sample(levels, rng, blanks=False)[:, 1, 0]
    assert over.mean() == pytest.approx(n * survival, rel=2e-3)
    binomial = n * survival * (1 - survival)
    assert over.var() == pytest.approx(binomial * (1 + (n - 1) * rho), rel=0.04)
    assert plain.var() == pytest.approx(binomial, rel=0.04)


def test_an_overdispersed_world_from_toml_and_the_command_line(tmp_path):
    """[observation] likelihood and death_dispersion (and synth's --likelihood) make
    overdispersed censuses: the day-to-day deaths vary more than in the binomial world of
    the same seed, the provenance says how they were drawn, and a bad value is one line."""
    world_file = tmp_path / "world.toml"
    world_file.write_text('[observation]\nlikelihood = "beta-binomial"\n'
                          'death_dispersion = 0.05\n')
    world = World.load(world_file)
    assert world.noise.dispersion() == 0.05
    over = world.synthesize(seed=5)
    assert "beta-binomial" in over.provenance[1]
    plain_file = tmp_path / "plain.csv"
    assert main(["synth", "--out", str(plain_file), "--seed", "5", "--missing", "0"]) == 0
    over_file = tmp_path / "over.csv"
    assert main(["synth", "--out", str(over_file), "--seed", "5", "--missing", "0",
                 "--likelihood", "beta-binomial", "--death-dispersion", "0.05"]) == 0

    def pearson(census):
        """Mean squared Pearson residual of the daily female survivors against the
        binomial at the model's survival: about 1 for binomial deaths."""
        terms = []
        for exp in census:
            model = measure(simulate(exp.schedule, paper_parameters(), exp.cage).states)[:, 0]
            survival = model[1:] / model[:-1]
            alive = exp.females_alive
            mean = alive[:-1] * survival
            terms.append((alive[1:] - mean) ** 2 / (mean * (1 - survival) + 1.0))
        return float(np.concatenate(terms).mean())

    assert 0.6 < pearson(CensusData.load(plain_file)) < 1.5
    assert pearson(CensusData.load(over_file)) > 5
    assert main(["synth", "--out", str(over_file), "--likelihood", "beta-binomial",
                 "--death-dispersion", "1.5"]) == 2
