"""The model's adult-fly figures for the literature comparison (issue 14): against an
independent integrator, the issue's figure for the paper's parameters, and Table II."""

from __future__ import annotations

import numpy as np
import pytest

from bsf_robust.inference.plausibility import LIFETIME_DAYS, PUBLISHED, figures, plausibility
from bsf_robust.model.parameters import Cage
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import reference_trajectory


def test_figures_match_an_independent_integrator(paper):
    """Longevity and eggs per female from CVODES (BDF, tight tolerances) instead of the
    fixed-step integrator."""
    ours = figures(paper, "water")
    schedule = Schedule.constant(25.0, 16.0, LIFETIME_DAYS)
    exact = reference_trajectory(schedule, paper.theta(Cage("water")))
    assert ours["eggs_per_female_mg"] == pytest.approx(exact.egg_mass_mg[-1] / 500, rel=1e-4)
    longevity = np.trapezoid(exact.females_alive / 500, exact.days)
    assert ours["female_longevity_d"] == pytest.approx(longevity, rel=1e-4)


def test_paper_parameters_lay_about_a_milligram_per_female_and_none_beats_water(paper):
    """The issue's figure (about 0.9 mg per female in 14 days with water, far below the
    13-27 mg published), and Table II's k_fed2 ordering none > water showing in the eggs."""
    found = plausibility(paper)
    water, none = found["model"]["water"], found["model"]["none"]
    assert 0.85 < water["eggs_per_female_cycle_mg"] < 0.95
    assert water["eggs_per_female_mg"] < PUBLISHED[0].low / 10
    assert paper.feeds["none"].k_fed2 > paper.feeds["water"].k_fed2
    assert none["eggs_per_female_mg"] > water["eggs_per_female_mg"]
    assert water["females_alive_at_end"] < 1e-6  # the lifetime horizon covers a life
