"""The main job: data check -> calibration -> sensitivity -> nominal + robust optimisation ->
out-of-sample evaluation -> report, reusing fresh artefacts.

Steps are chained in Python: each step is a stage (:mod:`bsf_robust.workflow.stages`) with its
settings, the files it reads and the steps it builds on. Its key is the manifest key of what it
would write (stage, settings, the hashes of its input files and the keys of its upstream
artefacts, and the hash of the package's source). A step is reused only when its folder's
manifest has that key and every recorded file still has its hash; otherwise it runs, and so does
every step after it that reads it. A failed step stops the pipeline with the step and the
original error named; the steps before it, and the failed step's previous outputs, stay as they
were (artefacts save atomically).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path

from ..core.errors import InputError, NumericalError
from ..core.parallel import Execution
from ..core.progress import steps as progress_steps
from ..core.settings import Settings, option, to_dict
from ..decisions.control import OCPSettings
from ..decisions.design import DesignExecution, DesignOCPSettings, DesignSettings
from ..inference.priors import CalibrationSettings
from .artefacts import Artefact, Manifest, freshness, input_hash
from .registry import Stage, StepInputs, stages
from .report import ReportSettings
from .stages import (
    EvaluateSettings,
    FitSettings,
    OptimizeSettings,
    PlanCageOptions,
    PlanOCPSettings,
    SeasonStudySettings,
    SensitivitySettings,
)


@dataclass(frozen=True)
class PipelineSettings(Settings):
    """``bsf-robust all``: where things are and how big the run is."""

    quick: bool = option(False, "small sample sizes (minutes): 2 chains x 150 draws, Sobol "
                         "N 256, 30 scenarios, 400 held-out draws, 5 EVPI draws")
    data: str = option("data/synthetic/census.csv", "census data", metavar="CSV")
    params: str | None = option(None, "parameter set TOML (default: the paper's)",
                                metavar="TOML")
    out: str | None = option(None, "run folder (off: runs/all, or runs/quick with --quick)",
                             metavar="DIR")
    reports: str | None = option(None, "report folder (off: reports, the committed report of "
                                 "the full run; with --quick the run folder's report/, so a "
                                 "quick run in a checkout leaves the tree clean)", metavar="DIR")
    seed: int = option(0, "seed of every random step")
    min_egg_mass_mg: float = option(200.0, "the chance-constrained plan's target: final egg "
                                    "mass at least M in --confidence of new cages (the "
                                    "shipped census's worst tenth of new cages lays about "
                                    "200-220 mg under the robust plans)",
                                    minimum=0.0, unit="mg", flag="--min-egg-mass",
                                    metavar="M")
    confidence: float = option(0.9, "probability of the chance-constrained plan's target",
                               above=0.0, below=1.0)

    def __post_init__(self):
        super().__post_init__()
        if self.out is None:
            object.__setattr__(self, "out", "runs/quick" if self.quick else "runs/all")
        if self.reports is None:
            object.__setattr__(self, "reports", str(Path(self.out) / "report") if self.quick
                               else "reports")


#: The scenario plans of ``all`` besides the nominal one.
PLANS = ("mean", "cvar", "chance")
#: The operations decisions of ``all`` (SPEC section 8): cycle length, a room, the feed.
OPERATIONS = ("cycle", "room", "feeds")


@dataclass(frozen=True)
class Step:
    """One pipeline step: a stage with its settings, input files and upstream steps."""

    name: str
    stage: str
    settings: object
    files: dict[str, str | None] = field(default_factory=dict)
    after: tuple[str, ...] = ()


def pipeline_steps(settings: PipelineSettings) -> list[Step]:
    """The steps of ``bsf-robust all`` with their settings (quick: minutes; default: more)."""
    quick, seed = settings.quick, settings.seed
    files = {"data": settings.data, "params": settings.params}
    params = {"params": settings.params}
    scenarios = 30 if quick else 100
    # The operations decisions solve a plan per cycle length, cage or feed: quick, the mean
    # over 10 new cages (a fifth of the CVaR multistart's time); default, optimize's default
    # given a posterior, the CVaR plan. Either way over new cages, never the parameter set.
    operations, ops_ocp = ("10", {"mode": "mean"}) if quick else (scenarios, {})
    validation = {"held_out": 200 if quick else 1000, "gap_replications": 2 if quick else 5}
    calibration = CalibrationSettings(draws=150, tune=150, chains=2, seed=seed) if quick else \
        CalibrationSettings(seed=seed)
    steps = [
        Step("data", "fit", FitSettings(parameters=("k_ovi", "gamma_f", "gamma_m"), starts=1),
             files),
        Step("calibrate", "calibrate", calibration, files),
        Step("sensitivity", "sensitivity",
             SensitivitySettings(n=256 if quick else 1024, seed=seed), params),
        Step("nominal", "optimize", OptimizeSettings(), params),
        Step("mean", "optimize", OptimizeSettings(OCPSettings(mode="mean"), scenarios,
                                                  seed=seed, **validation), params, ("calibrate",)),
        Step("cvar", "optimize", OptimizeSettings(OCPSettings(mode="cvar", alpha=0.1),
                                                  scenarios, seed=seed + 1, **validation),
             params, ("calibrate",)),
        Step("chance", "optimize", OptimizeSettings(
            OCPSettings(mode="mean", min_egg_mass_mg=settings.min_egg_mass_mg,
                        confidence=settings.confidence), scenarios, seed=seed + 2,
            **validation),
             params, ("calibrate",)),
        Step("evaluate", "evaluate", EvaluateSettings(draws=400 if quick else None,
                                                      evpi_draws=5 if quick else 20, seed=seed),
             params, ("calibrate", "nominal", *PLANS)),
        # Quick: N up to two weeks; default: up to three weeks.
        Step("cycle", "optimize", OptimizeSettings(
            PlanOCPSettings(**ops_ocp), operations,
            cycle="4:14" if quick else "4:21", seed=seed + 3,
            held_out=validation["held_out"]), params, ("calibrate",)),
        Step("room", "optimize", OptimizeSettings(PlanOCPSettings(cage_starts=(0, 4, 8),
                                                                  **ops_ocp),
                                                  operations, seed=seed + 4,
                                                  held_out=validation["held_out"]),
             params, ("calibrate",)),
        Step("feeds", "optimize", OptimizeSettings(PlanOCPSettings(**ops_ocp), operations,
                                                   cage=PlanCageOptions(feed="auto"),
                                                   seed=seed + 5,
                                                   held_out=validation["held_out"]),
             params, ("calibrate",)),
        # Quick: three outcomes per candidate, serially, and no refits (a refit model's
        # compile and the census's Laplace mode, about 20 s per process, would be most of a
        # quick step's time): the outcomes the full run would refit (its k-hat and ESS
        # rule) are valued on their smoothed weights and counted untrusted;
        # default: 16 outcomes on every core (`bsf-robust design` takes 32).
        Step("design", "design", DesignSettings(
            DesignOCPSettings(mode="mean"), outcomes=3, scenarios=10, draws=200,
            refit=False, plan_replications=1, seed=seed, execution=DesignExecution(workers=1))
            if quick else
             DesignSettings(outcomes=16, seed=seed),
             params, ("calibrate",)),
        # A short season (SPEC section 13) in worlds around the posterior's medians: quick,
        # two worlds of two cycles of two cages, dual against plan-once, oracles over 30
        # cages, and no refits (a refit's compile, 15 s per census, was half the step's
        # 82 s: the fast updates are kept, said untrusted); default, five cycles of four
        # cages in four worlds for dual, passive and plan-once on every core (`bsf-robust
        # season simulate` takes 20 worlds of 10 cycles and every policy).
        Step("season", "season simulate", SeasonStudySettings(
            cages=2, particles=200, scenarios=8, outcomes=8, max_probe_cages=1, refit=False,
            policies=("dual", "plan-once"), cycles=2, worlds=2, oracle_cages=30, seed=seed,
            execution=Execution(workers=1)) if quick else
            SeasonStudySettings(policies=("dual", "passive", "plan-once"), cycles=5, worlds=4,
                                seed=seed),
             params, ("calibrate",)),
        Step("report", "report", ReportSettings(), {},
             ("data", "calibrate", "sensitivity", "nominal", *PLANS, "evaluate",
              *OPERATIONS, "design", "season")),
    ]
    # optimize's --mode default depends on whether a posterior is given (the CVaR plan
    # with one): settle it here, so each step's key is that of the settings it records.
    return [replace(step, settings=step.settings.resolved("calibrate" in step.after))
            if isinstance(step.settings, OptimizeSettings) else step for step in steps]


def step_folder(step: Step, settings: PipelineSettings) -> Path:
    return Path(settings.reports) if step.stage == "report" else Path(settings.out) / step.name


def provenance(step: Step, settings: PipelineSettings) -> dict[str, str]:
    """Input name -> hash: input files by content, upstream steps by their manifest's content
    hash (key and written files)."""
    out = {name: input_hash(path) for name, path in step.files.items()}
    for name in step.after:
        folder = Path(settings.out) / name
        out[name] = Manifest.read(folder).content if (folder / "manifest.json").exists() \
            else "missing"
    return out


def step_key(step: Step, settings: PipelineSettings) -> str:
    return Manifest(step.stage, to_dict(step.settings), provenance(step, settings)).key


Runner = Callable[[Step, PipelineSettings, dict[str, str], Callable[[str], None]], Artefact]


def run_step(step: Step, settings: PipelineSettings, inputs: dict[str, str],
             log: Callable[[str], None]) -> Artefact:
    """Run one step's stage (its registered :attr:`Stage.step`) on its inputs, each opened
    once (the real runner; tests pass fakes)."""
    opened = StepInputs(Path(settings.out), step.files, step.after, inputs)
    return stages()[step.stage].step(step.settings, opened, log)


def run_pipeline(settings: PipelineSettings = PipelineSettings(), runner: Runner = run_step,
                 log: Callable[[str], None] | None = None,
                 steps: list[Step] | None = None) -> dict[str, str]:
    """Run every step that is not fresh; returns step -> 'reused' | 'ran'."""
    log = log or (lambda msg: None)
    steps = steps if steps is not None else pipeline_steps(settings)
    outcome = {}
    with progress_steps(log, len(steps), "pipeline steps") as advance:
        for number, step in enumerate(steps, start=1):
            prefix = f"[{number}/{len(steps)}] {step.name}"
            folder = step_folder(step, settings)
            inputs = provenance(step, settings)
            key = step_key(step, settings)
            fresh, why = freshness(folder, key)
            if fresh:
                log(f"{prefix}: reused (fresh artefacts)")
                outcome[step.name] = "reused"
                advance()  # the bar counts; the lines above say what happened
                continue
            log(f"{prefix}: running ({why}) ...")
            clock = time.perf_counter()
            try:
                artefact = runner(step, settings, inputs, lambda msg, p=prefix: log(f"{p}: {msg}"))
            except InputError as err:
                raise InputError(f"pipeline stopped at step '{step.name}': {err.one_line()}; "
                                 "earlier artefacts are intact") from None
            except NumericalError as err:
                raise NumericalError(f"pipeline stopped at step '{step.name}': {err}; earlier "
                                     "artefacts are intact") from None
            manifest = artefact.save(folder, time.perf_counter() - clock)
            if manifest.key != key:
                raise RuntimeError(f"step '{step.name}' wrote a manifest of other inputs or "
                                   "settings")
            log(f"{prefix}: done in {time.perf_counter() - clock:.0f} s")
            outcome[step.name] = "ran"
            advance()
    return outcome


def all_command(settings: PipelineSettings, args, say) -> None:
    clock = time.perf_counter()
    outcome = run_pipeline(settings, log=say)
    ran = [k for k, v in outcome.items() if v == "ran"]
    print(f"pipeline done in {time.perf_counter() - clock:.0f} s (ran: {', '.join(ran) or 'none'}"
          f"; reused: {', '.join(k for k in outcome if k not in ran) or 'none'}); report: "
          f"{settings.reports}/report.html")


STAGE = Stage(
    "all", "the whole pipeline, then the report",
    "Data check (quick least-squares fit) -> Bayesian calibration -> sensitivity -> "
    "nominal, mean and CVaR optimisation -> out-of-sample evaluation -> report. Steps "
    "whose settings, inputs and code are unchanged and whose artefacts match their "
    "recorded hashes are reused; a corrupt or stale artefact is rebuilt.",
    PipelineSettings, all_command, outputs=())
