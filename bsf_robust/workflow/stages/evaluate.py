"""The out-of-sample evaluation stage."""


from __future__ import annotations

import json
from dataclasses import dataclass

from ...core.parallel import Execution
from ...core.progress import Progress
from ...core.settings import Settings, group, option, to_dict
from ...decisions.evaluate import NamedSchedule, evaluate
from ...inference.posterior import ParameterDraws
from ...model.parameters import CageOptions, ParameterSet
from ..artefacts import Artefact, Manifest
from ..plots import (
    plot_decision_sensitivity,
    plot_egg_distributions,
    plot_fan,
    plot_schedules,
    png,
)


@dataclass(frozen=True)
class EvaluateSettings(Settings):
    """Schedules compared on posterior draws that no optimisation used."""

    draws: int | None = option(None, "use N held-out draws (default all)", minimum=2,
                               metavar="N")
    evpi_draws: int = option(20, "draws for the EVPI estimate, one OCP each (0 skips)",
                             minimum=0, metavar="K")
    seed: int = option(0, "seed of the held-out subset and of the EVPI draws")
    cage: CageOptions = group(CageOptions, "cage")
    execution: Execution = group(Execution, "execution (EVPI optima)")


@dataclass(frozen=True, eq=False)
class EvaluationArtefact(Artefact):
    """``evaluation.json`` (SPEC section 4) and ``value_of_information.json``."""

    STAGE = "evaluate"
    FILES = (("stats", "evaluation.json"), ("value_of_information", "value_of_information.json"))
    stats: dict
    value_of_information: dict


def run_evaluate(settings: EvaluateSettings, schedules: list[NamedSchedule],
                 draws: ParameterDraws, params: ParameterSet, provenance: dict[str, str],
                 progress: Progress = None) -> EvaluationArtefact:
    draws = draws.new_cages(settings.seed, stream=2)  # held out: other draws, other cages
    result = evaluate(schedules, draws, params, settings.cage.cage(), settings.draws,
                      settings.seed, settings.evpi_draws, progress=progress,
                      execution=settings.execution)
    figures = {"egg_mass_distributions.png": png(plot_egg_distributions, result),
               "egg_mass_fan.png": png(plot_fan, result),
               "schedules.png": png(plot_schedules, result.schedules)}
    stats = json.loads(result.to_json())
    if any(s.get("decision_sensitivity") for s in stats.values()):
        figures["decision_sensitivity.png"] = png(plot_decision_sensitivity, stats,
                                                  draws.data_temperature_range_c)
    return EvaluationArtefact(Manifest("evaluate", to_dict(settings), provenance), figures,
                              stats,
                              json.loads(result.value_of_information_json(draws.source)))
