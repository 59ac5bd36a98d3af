"""The model against the paper's reference numbers, analytic limits and invariants."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bsf_robust.model.equations import (
    FEMALE_STATES,
    MALE_STATES,
    N_STATES,
    STATE_INDEX,
    ModelOptions,
    build_rhs,
    light_factor,
    logan10,
)
from bsf_robust.model.parameters import FEEDS, Cage, paper_parameters, positive_logan_mask
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import Simulator, simulate
from tests.strategies import dynamic_parameter_sets, schedules

SIM = Simulator()


def test_benchmark_reproduces_reference_egg_mass():
    traj = simulate()
    # SPEC section 2: independent implementation 444.4 mg; the paper prints 447.6 mg.
    assert traj.egg_mass_mg_final == pytest.approx(444.4, rel=0.01)
    assert traj.egg_mass_mg_final == pytest.approx(447.6, rel=0.01)
    assert traj.schedule.sum_temperature_cd == 350.0
    assert traj.schedule.sum_light_h == 224.0
    # Paper: the benchmark needs more than 10 days to reach 400 mg.
    assert traj.day_egg_mass_reaches(400.0) > 10


def test_printed_curves_at_25c():
    paper = paper_parameters()
    # SPEC section 2: the printed Logan-10 stage curve is 5.5 at 25 C.
    assert paper.logan_stage(25.0) == pytest.approx(5.505, abs=2e-3)
    # Energy curve close to 1 at 25 C, so Table III's beta/gamma are ~25 C values.
    assert paper.logan_energy(25.0) == pytest.approx(0.08 / (1 - 0.9753 * np.exp(0.157)
                                                           + np.exp(-1.5)))
    assert light_factor(16.0, 1.8825, 0.3711) == pytest.approx(1.8825 * (1 - np.exp(-5.9376)))
    # The symbolic and numeric evaluation of Logan-10 agree.
    import casadi as ca

    temp = ca.SX.sym("T")
    fn = ca.Function("r", [temp], [logan10(temp, 2.3823, -0.6729, -0.0329, 40, 15, 15)])
    assert float(fn(31.7)) == pytest.approx(paper.logan_stage(31.7), rel=1e-14)


def test_raw_stage_rates_lay_all_eggs_by_day_4():
    """SPEC section 2: raw stage rates lay all eggs by day 4 at ~0.25 mg per female."""
    raw = Simulator(ModelOptions(normalise_stage_rates=False)).simulate(Schedule.benchmark())
    per_female = raw.egg_mass_mg / 500.0
    assert per_female[-1] == pytest.approx(0.25, abs=0.01)
    assert per_female[4] > 0.95 * per_female[-1]
    normalised = simulate()
    assert normalised.egg_mass_mg[4] < 0.25 * normalised.egg_mass_mg_final
    assert normalised.egg_mass_mg_final > 3 * raw.egg_mass_mg_final


def test_without_energy_use_the_model_is_a_linear_chain(paper):
    """beta = gamma = eps = 0: no deaths, populations conserved, young decay as exp(-k1 t)."""
    params = paper.with_dynamic(beta_f=0, beta_m=0, gamma_f=0, gamma_m=0, eps_f=0, eps_m=0)
    temp = 31.0
    traj = SIM.simulate(Schedule.constant(temp, 10.0, 10), params)
    k1 = 0.34 * paper.logan_stage(temp) / paper.logan_stage(25.0)
    k2 = 0.35 * paper.logan_stage(temp) / paper.logan_stage(25.0)
    days = traj.days
    np.testing.assert_allclose(traj.state("N_f_young"), 500 * np.exp(-k1 * days), rtol=1e-8)
    np.testing.assert_allclose(traj.state("N_m_young"), 500 * np.exp(-k2 * days), rtol=1e-8)
    np.testing.assert_allclose(traj.females_alive, 500.0, rtol=1e-12)
    np.testing.assert_allclose(traj.males_alive, 500.0, rtol=1e-12)
    np.testing.assert_allclose(traj.state("E_f"), 500.0, rtol=1e-12)


def test_egg_mass_equals_oviposition_integral(paper):
    """Eggs come from N_fert only (Eq. 21): none without k_ovi, linear in it without eps_f."""
    fine = Simulator()
    schedule = Schedule.constant(28.0, 12.0, 14)
    traj = fine.simulate(schedule, paper)
    # Only N_fert feeds the egg state; with k_ovi = 0 no eggs at all.
    none = fine.simulate(schedule, paper.with_dynamic(k_ovi=0.0))
    assert np.all(none.egg_mass_mg == 0.0)
    # Linear in k_ovi up to the female energy feedback (eps_f): with eps_f = 0 exact doubling.
    base = paper.with_dynamic(eps_f=0.0)
    doubled = base.with_dynamic(k_ovi=2 * base.stage_rates.k_ovi)
    np.testing.assert_allclose(fine.simulate(schedule, doubled).egg_mass_mg,
                               2 * fine.simulate(schedule, base).egg_mass_mg, rtol=1e-12)
    assert traj.egg_mass_mg_final > 0


@given(schedule=schedules(), params=dynamic_parameter_sets(),
       feed=st.sampled_from(FEEDS))
def test_invariants_on_random_schedules(schedule, params, feed):
    traj = SIM.simulate(schedule, params, Cage(feed=feed))
    populations = traj.states[:, :8]
    assert np.all(populations >= -1e-9)
    tol = 1e-9 * 500
    assert np.all(np.diff(traj.females_alive) <= tol)
    assert np.all(np.diff(traj.males_alive) <= tol)
    assert np.all(np.diff(traj.egg_mass_mg) >= -tol)
    assert np.all(np.diff(traj.state("E_f")) <= tol)
    assert np.all(np.diff(traj.state("E_m")) <= tol)


@given(temp=st.floats(15, 40), light=st.floats(2, 24), params=dynamic_parameter_sets(),
       fractions=st.lists(st.floats(0, 1), min_size=N_STATES, max_size=N_STATES))
def test_rhs_signs_at_random_states(temp, light, params, fractions):
    """Pointwise: live flies and reserves never rise, eggs never fall, compartments stay >= 0."""
    rhs = build_rhs()
    theta = params.theta()
    x = np.array(fractions) * 500.0
    dx = np.array(rhs(x, [temp, light], theta)).ravel()
    assert sum(dx[STATE_INDEX[s]] for s in FEMALE_STATES) <= 1e-9
    assert sum(dx[STATE_INDEX[s]] for s in MALE_STATES) <= 1e-9
    assert dx[STATE_INDEX["egg_mass_mg"]] >= 0
    assert dx[STATE_INDEX["E_f"]] <= 0 and dx[STATE_INDEX["E_m"]] <= 0
    # A compartment at zero has no outflow, so it cannot go negative.
    for i in range(8):
        x0 = x.copy()
        x0[i] = 0.0
        assert np.array(rhs(x0, [temp, light], theta)).ravel()[i] >= -1e-12


@given(schedule=schedules(max_days=10), scale=st.floats(0.01, 100.0),
       feed=st.sampled_from(FEEDS))
def test_homogeneous_of_degree_one_in_n0(schedule, scale, feed, paper):
    base = SIM.simulate(schedule, paper, Cage(feed=feed))
    scaled = SIM.simulate(schedule, paper, Cage(feed=feed, n_female_0=500 * scale,
                                                  n_male_0=500 * scale))
    np.testing.assert_allclose(scaled.states, scale * base.states, rtol=1e-10, atol=1e-9 * scale)


def test_light_only_acts_through_mating(paper):
    """Light enters only k3: with k3 = 0 the schedule's light hours change nothing."""
    params = paper.with_dynamic(k3=0.0)
    dark = SIM.simulate(Schedule.constant(25, 2, 14), params)
    bright = SIM.simulate(Schedule.constant(25, 24, 14), params)
    np.testing.assert_array_equal(dark.states, bright.states)
    assert dark.egg_mass_mg_final == 0.0
    # With mating on, more light gives more eggs early (paper: partner finding, Hoc 2019).
    assert (SIM.simulate(Schedule.constant(25, 24, 6), paper).egg_mass_mg_final
            > SIM.simulate(Schedule.constant(25, 2, 6), paper).egg_mass_mg_final)


def test_logan_positivity_guard(paper):
    theta = np.tile(paper.theta(), (3, 1))
    from bsf_robust.model.equations import THETA_INDEX

    theta[1, THETA_INDEX["k_L_energy"]] = -1.1  # 1 - 1.1*1.17 + 0.22 < 0 at 25 C
    theta[2, THETA_INDEX["k_L_egg"]] = -0.2342 * 1.01  # tiny change, still positive
    assert positive_logan_mask(theta).tolist() == [True, False, True]
    assert paper.logan_min_denominator() > 0


@pytest.mark.parametrize("curve", ["egg", "energy", "stage"])
@pytest.mark.parametrize("dT", [1.0, 2.0, 5.0, 10.0])
def test_t_let_max_is_the_positivity_boundary(curve, dT):
    """Just below the bound every denominator on the guard grid is positive, just above one
    is not (the same grid as the guard)."""
    from bsf_robust.model.equations import GUARD_TEMPERATURES_C, logan_denominator, logan_t_let_max

    c = paper_parameters().curve(curve)
    bound = float(logan_t_let_max(c.k_L, c.p, c.T_R, dT))
    assert 15.0 < bound < 100.0  # a narrow fall-off must start lower
    below = logan_denominator(GUARD_TEMPERATURES_C, c.k_L, c.p, bound - 1e-6, c.T_R, dT)
    above = logan_denominator(GUARD_TEMPERATURES_C, c.k_L, c.p, bound + 1e-6, c.T_R, dT)
    assert below.min() > 0 > above.min()
