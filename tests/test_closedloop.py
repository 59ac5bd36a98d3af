"""Closed-loop studies: no value of replanning without uncertainty, positive value with strong
cage effects, the same results serially, on local processes and on a Dask cluster, resume;
truths from the posterior are no draws the planner holds, the open-loop plan's scenarios a
sample across the posterior, the CI over the cages Student's t."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from bsf_robust.core.errors import InputError
from bsf_robust.core.parallel import Execution, run_units
from bsf_robust.decisions import closedloop
from bsf_robust.decisions.closedloop import (
    ClosedLoopSettings,
    StudyOCPSettings,
    Truths,
    _paired,
    importance_update,
    run_cage,
)
from bsf_robust.decisions.control import optimize
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.model.equations import DYNAMIC_PARAMETER_NAMES, THETA_INDEX
from bsf_robust.model.observation import NoiseDraws, ObservationNoise
from bsf_robust.model.parameters import Cage
from bsf_robust.model.schedule import Schedule
from bsf_robust.workflow.cli import main
from bsf_robust.workflow.stages import closed_loop

DAYS, DRAWS = 6, 60  # a short season (as test_planning's) keeps the studies quick


def study(paper, cages: int, cage_sd: float, **options):
    """Planner and truth share the paper's parameters; cages differ by exp(cage_sd z) in
    k_ovi (the truth), which the planner knows only as a spread (cage_sd), or not at all."""
    values = np.tile([paper.theta()[THETA_INDEX[k]] for k in DYNAMIC_PARAMETER_NAMES],
                     (DRAWS, 1))
    draws = ParameterDraws(DYNAMIC_PARAMETER_NAMES, values, "the truth's parameters",
                           cage_sd=np.full(DRAWS, cage_sd) if cage_sd else None)
    theta = np.tile(paper.theta(), (cages, 1))
    theta[:, THETA_INDEX["k_ovi"]] *= np.exp(
        cage_sd * np.random.default_rng(5).standard_normal(cages))
    settings = ClosedLoopSettings(ocp=StudyOCPSettings(n_days=DAYS), cages=cages,
                                  replan_every=2, scenarios=20, draws=DRAWS, **options)
    return settings, draws, Truths(theta, ObservationNoise(), "test world")


def distinct(paper, n: int) -> ParameterDraws:
    """n draws near the paper's parameters, every one different: a row names its draw."""
    return ParameterDraws.from_prior(paper, n, sigma_log=0.05, seed=3)


def rows(theta: np.ndarray) -> set[tuple[float, ...]]:
    return {tuple(row) for row in theta}


def test_posterior_truths_are_no_draws_the_planner_holds(paper, monkeypatch):
    """The truths of a posterior study and the draws the planner holds (its updates and
    scenarios) share no draw, checked on the draws themselves; the open-loop plan optimises
    over a sample across the planner's draws, not its first S (chain 0's); the summary says
    how many draws the planner kept."""
    settings, _, _ = study(paper, 3, 0.0)
    draws, cage = distinct(paper, DRAWS), settings.cage.cage()
    truths = Truths.of_posterior(draws, paper, settings.cages, settings.seed, cage,
                                 NoiseDraws(np.full(DRAWS, 0.1)))
    held, optimised = [], []

    def spy_units(fn, units, *args):
        held.extend(unit[5] for _, unit in units)
        return run_units(fn, units, *args)

    def spy_optimize(theta, *args, **kwargs):
        optimised.append(theta)
        return optimize(theta, *args, **kwargs)

    monkeypatch.setattr(closedloop, "run_units", spy_units)
    monkeypatch.setattr(closedloop, "optimize", spy_optimize)
    s = closed_loop(settings, draws, NoiseDraws(np.full(DRAWS, 0.1)), paper, truths, {}).summary
    planner = held[0].theta(paper, cage)
    assert len(rows(draws.theta(paper, cage))) == DRAWS
    assert len(rows(truths.theta)) == settings.cages
    assert not rows(truths.theta) & rows(planner)
    assert rows(truths.theta) == rows(draws.theta(paper, cage, truths.origins))
    assert len(planner) == DRAWS - settings.cages
    scenarios = rows(optimised[0])  # the open-loop plan's: optimised before any cage runs
    assert len(scenarios) == settings.scenarios and scenarios <= rows(planner)
    assert not scenarios <= rows(planner[: settings.scenarios])
    assert s["planner_draws"] == DRAWS - settings.cages
    assert s["truth_draws_held_by_planner"] == 0
    assert len(s["notes"]) == 1
    assert f"holds {DRAWS - settings.cages} of the {DRAWS} draws" in s["notes"][0]


def test_posterior_truths_of_a_beta_binomial_posterior_die_overdispersed(paper):
    """A posterior's virtual cages draw their censuses with its median noise: the egg
    noise, and the deaths beta-binomial at the median dispersion where it has one; their
    day-1 deaths then are as often none as the beta-binomial says (within 3 binomial sd;
    binomial deaths: 0.74 against 0.96), drawn day by day (:meth:`ObservationNoise.extend`)."""
    from scipy import stats

    draws = distinct(paper, 40)
    sigma, rho = np.linspace(0.05, 0.15, 40), np.linspace(0.01, 0.09, 40)
    truths = Truths.of_posterior(draws, paper, 3, 0, Cage(), NoiseDraws(sigma, rho))
    noise = truths.noise
    assert (noise.egg_sigma_log, noise.likelihood, noise.death_dispersion) == (
        pytest.approx(0.1), "beta-binomial", pytest.approx(0.05))
    assert "beta-binomial, dispersion 0.05" in truths.label
    binomial = Truths.of_posterior(draws, paper, 3, 0, Cage(), NoiseDraws(sigma)).noise
    assert (binomial.egg_sigma_log, binomial.dispersion()) == (pytest.approx(0.1), None)
    levels = np.array([[500.0, 500.0, 0.0], [499.7, 499.7, 10.0]])  # survival 0.9994
    rng, n = np.random.default_rng(2), 1000
    kept = np.array([truths.noise.extend(np.zeros((0, 3)), levels, rng)[1, 0]
                     for _ in range(n)])
    kappa = (1 - 0.05) / 0.05
    expected = stats.betabinom.pmf(500, 500, 0.9994 * kappa, 0.0006 * kappa)
    share = np.mean(kept == 500)
    assert abs(share - expected) < 3 * np.sqrt(expected * (1 - expected) / n), (share, expected)


def test_a_replanning_cage_is_weighed_with_the_planners_noise(paper, monkeypatch):
    """Each replan of a closed-loop cage weighs its census with the planner draws' noise
    (their dispersion), not the truth's."""
    settings, draws, truths = study(paper, 1, 0.0)
    planner = NoiseDraws(np.full(DRAWS, 0.1), np.full(DRAWS, 0.02))
    seen = []

    def spy(exp, weighed, noise, *args):
        seen.append(noise)
        return importance_update(exp, weighed, noise, *args)

    monkeypatch.setattr(closedloop, "importance_update", spy)
    run_cage(0, truths.theta[0], truths.noise, settings, Schedule.benchmark(DAYS), draws,
             planner, paper)
    assert seen and all(noise is planner for noise in seen)


def test_a_short_posterior_shares_its_truths_or_is_refused(paper):
    """Too few draws for a truth each beside the planner's 10: the cages share the draws
    the planner does not need (each its own cage effect); too few for even that, or truths
    that leave the planner fewer than 10, is an input error."""
    few = replace(distinct(paper, 15), cage_sd=np.full(15, 0.3))
    truths = Truths.of_posterior(few, paper, 8, 0, Cage(), NoiseDraws(np.full(15, 0.1)))
    assert len(truths.origins) == 8 and np.unique(truths.origins).size == 5
    assert len(rows(truths.theta)) == 8
    with pytest.raises(InputError, match="too few for virtual cages"):
        Truths.of_posterior(distinct(paper, 10), paper, 1, 0, Cage(),
                            NoiseDraws(np.full(10, 0.1)))
    settings, draws, world = study(paper, 2, 0.0)
    crowded = replace(world, origins=np.arange(DRAWS - 9))
    with pytest.raises(InputError, match="the planner needs 10"):
        closed_loop(settings, draws, NoiseDraws(np.full(DRAWS, 0.1)), paper, crowded, {})


def test_the_ci_over_the_cages_covers_at_its_rate_for_few_cages():
    """K = 5 cages: the CI holds the true mean (0) in about 95 % of 2,000 repeated studies
    of normal differences (the normal interval held about 88 %)."""
    rng = np.random.default_rng(3)
    hits = 0
    for _ in range(2000):
        low, high = _paired(rng.standard_normal(5))["ci"]
        hits += low <= 0.0 <= high
    assert 0.935 <= hits / 2000 <= 0.965


def test_perfect_information_leaves_nothing_to_replan(paper):
    """No parameter uncertainty and identical cages: the update changes nothing, so the
    replanned schedule is the open-loop one and the value of replanning is zero."""
    settings, draws, truths = study(paper, 3, 0.0)
    s = closed_loop(settings, draws, NoiseDraws(np.full(DRAWS, 0.1)), paper, truths, {}).summary
    scale = abs(s["objective"]["open_loop"]["mean"])
    assert abs(s["value_of_replanning"]["mean"]) < 1e-6 * scale
    assert s["effective_sample_size_min"] == pytest.approx(DRAWS)


@pytest.mark.slow
def test_strong_cage_effects_make_replanning_pay(paper):
    """Cages whose fecundity differs by a factor exp(0.5 z): what a cage's first days show
    changes what is worth spending on its remaining days; the value of replanning is
    positive with its 95 % CI above 0."""
    settings, draws, truths = study(paper, 6, 0.5)
    s = closed_loop(settings, draws, NoiseDraws(np.full(DRAWS, 0.1)), paper, truths, {}).summary
    assert s["value_of_replanning"]["ci"][0] > 0, s["value_of_replanning"]


@pytest.mark.slow
def test_serial_local_processes_and_dask_give_the_same_study(paper, tmp_path):
    """The same seeds give the same cages whether they run here, on 2 local processes or on
    a Dask LocalCluster of 2 workers."""
    from dask.distributed import LocalCluster

    settings, draws, truths = study(paper, 2, 0.5)
    runs = {"serial": settings}
    runs["workers"] = replace(settings, execution=Execution(workers=2))
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None) as cluster:
        runs["dask"] = replace(settings,
                               execution=Execution(scheduler=cluster.scheduler_address))
        noise = NoiseDraws(np.full(DRAWS, 0.1))
        cages = {name: closed_loop(s, draws, noise, paper, truths, {}).cages
                 for name, s in runs.items()}
    assert cages["workers"] == cages["serial"] == cages["dask"]
    assert runs["dask"].unit_key() == runs["serial"].unit_key()


def test_study_keys_follow_the_settings_inputs_and_code_not_where_units_run(monkeypatch,
                                                                              paper):
    """A study's partial units are keyed by its settings (not ``execution``), its inputs and
    the code: units of other inputs or of another version of the code are not resumed.
    The design's key covers every input a unit reads (draws, their noise and cage sd, the
    parameter set, the census and calibration settings of the refits)."""
    import bsf_robust.core.parallel as parallel
    from bsf_robust.decisions.design import DesignSettings, inputs_key
    from bsf_robust.inference.priors import CalibrationSettings
    from bsf_robust.model.census import default_designs, synthesize

    for settings in (ClosedLoopSettings(), DesignSettings()):
        key = settings.unit_key("inputs")
        assert replace(settings, execution=Execution(workers=2)).unit_key("inputs") == key
        assert replace(settings, seed=1).unit_key("inputs") != key
        assert settings.unit_key("other inputs") != key
        monkeypatch.setattr(parallel, "current_source", lambda: "another version")
        assert settings.unit_key("inputs") != key
        monkeypatch.undo()
    # Units on local workers map over at most the cores each is left, on a cluster over one
    # (the results do not depend on it: the serial, local and Dask studies above agree with
    # 2 threads against 1).
    for cores, threads in ((2, 1), (16, 2), (None, 1)):
        monkeypatch.setattr(parallel.os, "cpu_count", lambda c=cores: c)
        assert Execution().unit_threads(2) == 2
        assert Execution(workers=2).unit_threads(2) == threads
        assert Execution(scheduler="tcp://x:1").unit_threads(2) == 1
    monkeypatch.undo()
    rng = np.random.default_rng(0)
    draws = ParameterDraws(("k_ovi",), rng.random((5, 1)), "test", rng.random(5),
                           rng.random((5, 2)), ("a", "b"))
    noise, census = NoiseDraws(rng.random(5)), synthesize(default_designs()[:1], paper, seed=1)
    args = (DesignSettings(), draws, noise, paper, census, CalibrationSettings())
    key = inputs_key(*args)
    assert inputs_key(*args) == key
    changed = [(1, replace(draws, cage_sd=draws.cage_sd + 1)),
               (2, NoiseDraws(noise.egg_sigma_log + 1)),
               (2, NoiseDraws(noise.egg_sigma_log, rng.random(5))),  # a dispersion
               (3, replace(paper, T_ref_stage=26.0)),
               (4, synthesize(default_designs()[:1], paper, seed=2)),
               (5, CalibrationSettings(seed=1))]
    for position, value in changed:
        other = list(args)
        other[position] = value
        assert inputs_key(*other) != key, position


def test_an_interrupted_study_keeps_its_finished_units(tmp_path):
    """Units finished before a failure are on disk; the rerun runs only the others."""
    calls, failed = [], []

    def flaky(k):
        calls.append(k)
        if k == 3 and not failed:
            failed.append(k)
            raise RuntimeError("interrupted")
        return {"k": k, "square": k * k}

    units = [(f"u{k}", (k,)) for k in range(5)]
    with pytest.raises(RuntimeError):
        run_units(flaky, units, store=tmp_path)
    assert sorted(p.stem for p in tmp_path.glob("*.json")) == ["u0", "u1", "u2"]
    calls.clear()
    out = run_units(flaky, units, store=tmp_path)
    assert calls == [3, 4]
    assert [out[f"u{k}"]["square"] for k in range(5)] == [0, 1, 4, 9, 16]
    assert json.loads((tmp_path / "u4.json").read_text()) == {"k": 4, "square": 16}


def test_closed_loop_cli_rejects_a_nominal_study(tmp_path, capsys):
    assert main(["closed-loop", "--posterior", str(tmp_path), "--mode", "nominal", "--out",
                 str(tmp_path / "x")]) == 2
    assert "--mode" in capsys.readouterr().err


UNITS_SCRIPT = """
import os, sys, time
from pathlib import Path
from bsf_robust.core.parallel import Execution, run_units

def unit(folder, k):
    Path(folder, f"{k}.tmp").write_text(str(os.getpid()))
    os.replace(Path(folder, f"{k}.tmp"), Path(folder, f"{k}.pid"))  # never read half-written
    time.sleep(120)
    return {}

if __name__ == "__main__":
    run_units(unit, [(str(k), (sys.argv[1], k)) for k in range(6)], Execution(workers=2))
"""


@pytest.mark.slow
def test_a_terminated_study_ends_its_worker_processes(tmp_path):
    """SIGTERM to a study on 2 local processes ends them too: killed outright, the parent
    left loky's workers running the queued units (for over an hour in a season study)."""
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "units.py"
    script.write_text(UNITS_SCRIPT)
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path)])
    deadline = time.monotonic() + 120
    while len(list(tmp_path.glob("*.pid"))) < 2:
        assert time.monotonic() < deadline and parent.poll() is None, "no unit started"
        time.sleep(0.2)
    workers = [int(p.read_text()) for p in tmp_path.glob("*.pid")]
    parent.send_signal(signal.SIGTERM)
    assert parent.wait(timeout=60) != 0

    def alive(pid: int) -> bool:
        """Running, not a zombie waiting for its reaper."""
        try:
            stat = Path(f"/proc/{pid}/stat").read_text()
        except FileNotFoundError:
            return False
        return stat.rsplit(")", 1)[1].split()[0] != "Z"

    deadline = time.monotonic() + 30
    while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.5)
    assert not any(alive(pid) for pid in workers), workers
