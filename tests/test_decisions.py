"""Decision quality in worlds with a known truth (issue 12): calibrate on a census of the
world, plan, and judge the plans on new cages of the WORLD (not of the posterior).

- A world whose egg and energy curves fall off lower than the paper's, census only up to
  32 C: the paper's nominal plan (34-36 C for a week) collapses there; the CVaR plan from the
  calibrated posterior hedges: it stays within 10 % of the benchmark (which is close to the
  best plan in that world), beats the nominal plan by at least 35 %, and the tool's own
  5-95 % predictive interval for it holds the world's mean.
- The paper's world: the robust plan lays at least 13 % more than the benchmark on at least
  90 % of new cages.
"""

from __future__ import annotations

import numpy as np
import pytest

from bsf_robust.calibrate import calibrate
from bsf_robust.control import EGG, OCPSettings
from bsf_robust.data import World
from bsf_robust.model import THETA_INDEX
from bsf_robust.observation import ObservationNoise
from bsf_robust.parameters import Cage, paper_parameters
from bsf_robust.posterior import ParameterDraws
from bsf_robust.priors import CalibrationSettings
from bsf_robust.schedule import Schedule
from bsf_robust.simulate import BatchSimulator
from bsf_robust.stages import OptimizeSettings, run_optimize

QUICK = CalibrationSettings(draws=150, tune=150, chains=2, seed=3)


def new_cages_of(world: World, n: int, seed: int) -> np.ndarray:
    """theta of n new cages of the world: its parameters, k_ovi times a fresh effect."""
    theta = np.tile(world.params.theta(Cage()), (n, 1))
    effects = np.exp(world.cage_sd * np.random.default_rng(seed).standard_normal(n))
    theta[:, THETA_INDEX["k_ovi"]] *= effects
    return theta


def plans_in(world: World, census_seed: int, mode: str) -> dict:
    census = world.synthesize(census_seed)
    idata, *_ = calibrate(census, QUICK, progressbar=False)
    draws = ParameterDraws.from_idata(idata)
    paper = paper_parameters()  # the plans start from the paper's set, as a user's would
    robust = run_optimize(OptimizeSettings(OCPSettings(mode=mode, alpha=0.2), scenarios=40,
                                           held_out=200), paper, draws, {})
    nominal = run_optimize(OptimizeSettings(), paper, None, {})
    truth = new_cages_of(world, 500, seed=census_seed + 1)
    sim = BatchSimulator(14)
    finals = {name: sim.run(truth, schedule)[:, -1, EGG] for name, schedule in (
        ("benchmark", Schedule.benchmark()), ("nominal", nominal.schedule),
        ("robust", robust.schedule))}
    return {"finals": finals, "robust": robust}


@pytest.fixture(scope="module")
def low_limbs(paper):
    world = World(paper.with_values({"T_let_egg": 36.5, "dT_egg": 1.8, "T_let_energy": 37.0,
                                     "dT_energy": 9.0}), cage_sd=0.2,
                  noise=ObservationNoise(), label="low limbs (test)")
    return plans_in(world, 41, "cvar")


def test_cvar_plan_hedges_where_the_data_stop(low_limbs):
    f = low_limbs["finals"]
    bench, nominal, robust = f["benchmark"], f["nominal"], f["robust"]
    assert robust.mean() >= 0.9 * bench.mean()
    assert np.percentile(robust, 5) >= 0.9 * np.percentile(bench, 5)
    assert robust.mean() >= 1.35 * nominal.mean()
    band = low_limbs["robust"].summary["held_out"]["egg_mass_mg_band"]
    assert band[0] <= robust.mean() <= band[1]


@pytest.fixture(scope="module")
def paper_world(paper):
    return plans_in(World(paper, cage_sd=0.1, label="paper (test)"), 43, "cvar")


def test_robust_plan_beats_the_benchmark_in_the_papers_world(paper_world):
    f = paper_world["finals"]
    assert np.mean(f["robust"] >= 1.13 * f["benchmark"]) >= 0.9
