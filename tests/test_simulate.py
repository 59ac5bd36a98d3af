"""The fixed-step integrator against a tight adaptive reference; batch equals single runs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import example, given, settings

from bsf_robust.model.compiled import compiler
from bsf_robust.model.equations import N_THETA, THETA_INDEX, ModelOptions
from bsf_robust.model.parameters import Cage, paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import (
    BatchSimulator,
    Integrator,
    Simulator,
    Trajectory,
    reference_trajectory,
)
from tests.strategies import dynamic_parameter_sets, schedules


def range_relative_error(traj: Trajectory, ref: Trajectory) -> float:
    """Max error of each state relative to that state's range (SPEC section 2's measure)."""
    span = np.ptp(ref.states, axis=0)
    span[span == 0] = 1.0
    return float(np.max(np.abs(traj.states - ref.states) / span))


JUMP = Schedule(np.r_[np.full(4, 15.0), 40.0, np.full(9, 15.0)], np.full(14, 2.0))


@settings(max_examples=12)
@given(schedule=schedules(min_days=14, max_days=14), params=dynamic_parameter_sets())
@example(schedule=JUMP, params=paper_parameters().with_dynamic(k4=0.3 * 0.75,
                                                               gamma_f=0.3513 * 1.25))
def test_default_integrator_within_1e5_of_reference(schedule, params):
    """Hypothesis found JUMP, where RK4 with 20 and 24 steps/day exceeds 1e-5."""
    theta = params.theta()
    ref = reference_trajectory(schedule, theta)
    assert range_relative_error(Simulator().run(schedule, theta), ref) < 1e-5


def test_rk4_accuracy_as_spec_reports_and_its_order(paper):
    """SPEC section 2: RK4 at 4 steps/day errs ~2e-3 at 38 C, 20 steps < 1e-5 there."""
    hot = Schedule.constant(38.0, 24.0, 14)
    theta = paper.theta()
    ref = reference_trajectory(hot, theta)
    coarse = range_relative_error(Simulator(integrator=Integrator("rk4", 4)).run(hot, theta), ref)
    fine = range_relative_error(Simulator(integrator=Integrator("rk4", 20)).run(hot, theta), ref)
    assert 5e-4 < coarse < 1e-2
    assert fine < 1e-5
    # RK4 is fourth order: 5x the steps cut the error by roughly 5^4 = 625.
    assert 200 < coarse / fine < 2000


def test_dp5_is_fifth_order(paper):
    theta = paper.theta()
    ref = reference_trajectory(JUMP, theta)
    errors = [range_relative_error(Simulator(integrator=Integrator("dp5", m)).run(JUMP, theta),
                                   ref) for m in (8, 16)]
    assert 16 < errors[0] / errors[1] < 64  # 2x the steps: 2^5 = 32


def test_reference_agrees_with_itself_at_looser_tolerance(paper):
    theta = paper.theta()
    tight = reference_trajectory(Schedule.benchmark(), theta)
    loose = reference_trajectory(Schedule.benchmark(), theta, rtol=1e-9, atol=1e-8)
    assert range_relative_error(loose, tight) < 1e-7


@pytest.mark.parametrize("jit, chunk_size", [(False, 1024), (True, 1024), (False, 2)])
def test_batch_matches_single_runs(paper, jit, chunk_size):
    rng = np.random.default_rng(3)
    theta = np.tile(paper.theta(), (5, 1))
    theta[:, :12] *= rng.uniform(0.7, 1.3, size=(5, 12))
    theta[:, THETA_INDEX["n_female_0"]] = rng.uniform(100, 1000, size=5)
    schedule = Schedule(rng.uniform(15, 40, 14), rng.uniform(2, 24, 14))
    batch = BatchSimulator(14, jit=jit)
    batch.chunk_size = chunk_size  # 2: five sets in chunks 2 + 2 + 1 (padded)
    shared = batch.run(theta, schedule)
    controls = np.stack([Schedule(rng.uniform(15, 40, 14), rng.uniform(2, 24, 14)).controls()
                         for _ in range(5)])
    per_set = batch.run(theta, controls)
    single = Simulator()
    for b in range(5):
        np.testing.assert_allclose(shared[b], single.run(schedule, theta[b]).states,
                                   rtol=1e-12, atol=1e-10)
        own = Schedule(controls[b, 0], controls[b, 1])
        np.testing.assert_allclose(per_set[b], single.run(own, theta[b]).states,
                                   rtol=1e-12, atol=1e-10)


def test_batch_rejects_wrong_shapes(paper):
    from bsf_robust.core.errors import InputError

    batch = BatchSimulator(14, jit=False)
    with pytest.raises(InputError):
        batch.run(np.ones((2, N_THETA - 1)), Schedule.benchmark())
    with pytest.raises(InputError):
        batch.run(np.tile(paper.theta(), (2, 1)), Schedule.benchmark(days=7))


def test_derived_figures_from_known_trajectory():
    states = np.zeros((5, 11))
    states[:, 10] = [0, 100, 250, 400, 420]
    states[:, 0] = [500, 300, 150, 99, 20]
    traj = Trajectory(Schedule.constant(25, 16, 4), states)
    assert traj.day_egg_mass_reaches(400.0) == 3
    assert traj.day_egg_mass_reaches(250.0) == 2
    assert traj.day_egg_mass_reaches(500.0) is None
    assert traj.day_female_young_below(0.2) == 3
    summary = traj.summary()
    assert summary["sum_temperature_cd"] == 100.0 and summary["sum_light_h"] == 64.0


def test_feed_ranks_as_bertinetti(paper):
    """Table II: milk, then agar, give the most eggs; lifespan ranks milk > agar > water > none.

    (Table II's k_fed2 is larger for no feed than for water, so 'none' outlays water in eggs.)
    """
    sim = Simulator()
    final = {feed: sim.simulate(Schedule.benchmark(), paper, Cage(feed=feed)) for feed in
             ("none", "water", "agar", "milk")}
    eggs = {k: v.egg_mass_mg_final for k, v in final.items()}
    assert eggs["milk"] > eggs["agar"] > max(eggs["water"], eggs["none"])
    alive = [final[f].females_alive[-1] for f in ("milk", "agar", "water", "none")]
    assert alive == sorted(alive, reverse=True)


def test_batched_compiled_simulation_honours_the_model_options(paper):
    """The cached, compiled day step is keyed by the options: the raw stage rates reach the
    batched simulator as they reach the single one (and differ from the normalised ones)."""
    raw_options = ModelOptions(normalise_stage_rates=False)
    schedule, theta = Schedule.benchmark(), paper.theta()[None, :]
    normal_batch = BatchSimulator(14).run(theta, schedule)[0, :, -1]
    raw_batch = BatchSimulator(14, raw_options).run(theta, schedule)[0, :, -1]
    raw_single = Simulator(raw_options).simulate(schedule, paper).egg_mass_mg
    np.testing.assert_allclose(raw_batch, raw_single, rtol=1e-10)
    assert raw_batch[4] > 0.95 * raw_batch[-1] and normal_batch[4] < 0.25 * normal_batch[-1]


@pytest.mark.skipif(compiler() is None, reason="no C compiler: nothing is compiled")
def test_processes_meeting_a_new_function_at_once_compile_it_once(tmp_path, monkeypatch):
    """Four threads ask for the same uncompiled function together: gcc runs once (the
    others wait for its shared object), and every caller gets the same working file."""
    import subprocess
    import threading

    import casadi as ca

    from bsf_robust.model import compiled

    monkeypatch.setenv("BSF_ROBUST_CACHE", str(tmp_path))
    calls, run = [], subprocess.run

    def counted(cmd, *args, **kwargs):
        calls.append(cmd)
        return run(cmd, *args, **kwargs)

    monkeypatch.setattr(compiled.subprocess, "run", counted)
    def at_once(fn) -> list:
        """``compiled_path(fn)`` asked by four threads together."""
        paths = []
        threads = [threading.Thread(target=lambda: paths.append(compiled.compiled_path(fn)))
                   for _ in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        return paths

    x = ca.SX.sym("x")
    paths = at_once(ca.Function("square_plus_one", [x], [x * x + 1]))
    assert len(calls) == 1 and len(set(paths)) == 1
    assert float(ca.external("square_plus_one", str(paths[0]))(3.0)) == 10.0
    # A compiler that fails: it runs once, and every caller falls back on CasADi's virtual
    # machine rather than failing again, one after another.
    calls.clear()
    failing = tmp_path / "failing-cc"
    failing.write_text("#!/bin/sh\nsleep 1\nexit 1\n")  # slow: the others arrive meanwhile
    failing.chmod(0o755)
    monkeypatch.setattr(compiled, "compiler", lambda: str(failing))
    with pytest.warns(UserWarning, match="failed"):
        paths = at_once(ca.Function("square_plus_two", [x], [x * x + 2]))
    assert len(calls) == 1 and paths == [None] * 4
