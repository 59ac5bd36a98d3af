"""The stages of the pipeline, one module each: its settings, a ``run`` function and its
artefact.

A stage's settings dataclass is the one source of its defaults, bounds and help text (the
CLI is generated from it, :mod:`bsf_robust.core.settings`). ``run_*(settings, inputs...,
provenance)`` computes from domain objects (a census, a parameter set, posterior draws,
schedules) and returns an artefact that can ``save(folder)`` and ``load(folder)`` itself with
a manifest (:mod:`bsf_robust.workflow.artefacts`). ``provenance`` maps each input's name to
its hash for the manifest. Neither the CLI nor the pipeline knows a file name of another
stage. This package's namespace is the stages' public API.
"""

from .calibrate import PosteriorArtefact, calibrated_folder, run_calibrate
from .closedloop import ClosedLoopArtefact, closed_loop
from .commands import SimulateSettings, SynthSettings
from .compare import CompareArtefact, CompareSettings, run_compare
from .design import DesignArtefact, run_design
from .evaluate import EvaluateSettings, EvaluationArtefact, run_evaluate
from .fit import CurveFitArtefact, FitArtefact, FitSettings, run_curve_fit, run_fit
from .optimize import (
    OptimizeSettings,
    PlanArtefact,
    PlanCageOptions,
    PlanOCPSettings,
    extrapolation,
    run_optimize,
    trust_region,
)
from .replanning import ReplanOCPSettings, ReplanSettings, replan
from .season import (
    SeasonNextArtefact,
    SeasonNextSettings,
    SeasonStudyArtefact,
    SeasonStudySettings,
    season_next,
    season_study,
)
from .sensitivity import (
    SensitivityArtefact,
    SensitivitySettings,
    factor_space,
    run_sensitivity_stage,
)

__all__ = [
    "ClosedLoopArtefact", "CompareArtefact", "CompareSettings", "CurveFitArtefact",
    "DesignArtefact", "EvaluateSettings",
    "EvaluationArtefact", "FitArtefact", "FitSettings", "OptimizeSettings", "PlanArtefact",
    "PlanCageOptions", "PlanOCPSettings", "PosteriorArtefact", "ReplanOCPSettings",
    "ReplanSettings", "SeasonNextArtefact", "SeasonNextSettings", "SeasonStudyArtefact",
    "SeasonStudySettings",
    "SensitivityArtefact", "SensitivitySettings", "SimulateSettings", "SynthSettings",
    "calibrated_folder", "closed_loop", "extrapolation", "factor_space", "replan",
    "run_calibrate", "run_compare", "run_curve_fit", "run_design", "run_evaluate", "run_fit",
    "run_optimize", "run_sensitivity_stage", "season_next", "season_study", "trust_region",
]
