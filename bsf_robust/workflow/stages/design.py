"""The design stage (SPEC section 10): the EVSI of candidate experiments
(:mod:`bsf_robust.decisions.design`) as an artefact: ``design.json``, ``design.csv`` (the
recommended experiment as the sheet a lab fills in) and ``design.png``."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...core.errors import InputError
from ...core.progress import Progress, say
from ...core.settings import to_dict
from ...decisions.design import (
    DesignSettings,
    candidates_of,
    default_candidates,
    study,
)
from ...decisions.replan import census_of, load_posterior
from ...inference.predictive import experiment_of
from ...model.census import CensusData
from ...model.equations import CURVE_GRID_C, logan10_draws
from ...model.parameters import ParameterSet
from ..artefacts import Artefact, Manifest
from ..plots import plot_design, png
from .calibrate import calibration_of


@dataclass(frozen=True, eq=False)
class DesignArtefact(Artefact):
    """``design.json`` (every candidate, ``recommended``), ``design.csv`` (the recommended
    experiment in the census schema, observation cells empty) and ``design.png``."""

    STAGE = "design"
    FILES = (("summary", "design.json"), ("sheet", "design.csv"))
    summary: dict
    sheet: str


def run_design(settings: DesignSettings, posterior: Path, params: ParameterSet,
               candidates: CensusData | None, provenance: dict[str, str],
               store: Path | None = None, progress: Progress = None) -> DesignArtefact:
    """EVSI of the candidates (default: :func:`default_candidates` around the posterior's
    data) for the plan of ``settings.ocp``; refits use the posterior's calibration
    settings (:func:`~bsf_robust.workflow.stages.calibrate.calibration_of`)."""
    draws, noise, idata = load_posterior(posterior)
    census = census_of(idata)
    calibration = calibration_of(posterior, noise, progress)
    designs = (candidates_of(candidates) if candidates is not None
               else default_candidates(settings, draws.data_temperature_range_c))
    for design in designs:
        if design.schedule.n_days < 2:
            raise InputError(f"candidate '{design.name}' runs {design.schedule.n_days} day(s): "
                             "an experiment needs at least 2", candidates.source)
    say(progress, f"{len(designs)} candidates x {settings.outcomes} outcomes"
        + ("" if settings.refit else " (--no-refit: outcomes whose weights are not trusted "
           "are valued on their smoothed weights and counted untrusted)"))
    summary = study(settings, designs, draws, noise, params, census, calibration, store,
                    progress)
    best = summary["recommended"]
    name = best or summary["largest_evsi"]
    chosen = next(d for d in designs if d.name == name)
    row = next(r for r in summary["candidates"] if r["name"] == name)
    evsi, objective = row["evsi_egg_mass_mg"], row["net_value_objective"]
    # An EVSI resting on posteriors that cannot be trusted is said so where it is used.
    caution = (f"; {row['untrusted']} of its {row['outcomes']} outcomes' posteriors could not "
               f"be trusted (k-hat above {settings.max_khat:g} or ESS below "
               f"{settings.min_ess:g}, "
               + ("after the refit" if settings.refit else "not refitted: --no-refit")
               + "): treat its value as uncertain beyond its CI" if row["untrusted"] else "")
    blank = np.full((chosen.schedule.n_days + 1, 3), np.nan)
    sheet = CensusData((experiment_of(chosen, blank),), (
        ("recommended" if best else "NOT recommended (no candidate's net value is above 0 "
         "with confidence), the largest EVSI")
        + f" by bsf-robust design: net value {objective['mean']:.4g} in the expected "
        f"objective for {settings.future_cages} future cages (95 % CI "
        f"{objective['ci'][0]:.4g} .. {objective['ci'][1]:.4g}), EVSI {evsi['mean']:.3g} mg "
        f"per future cage (95 % CI {evsi['ci'][0]:.3g} .. {evsi['ci'][1]:.3g}){caution}",
        "fill in females_alive, males_alive and egg_mass_mg each day, append to the census "
        "and calibrate")).to_csv_text()
    limbs = {n: draws.values[:, draws.names.index(n)] for n in ("T_let_egg", "dT_egg")
             if n in draws.names}
    band = logan10_draws("egg", limbs, params.curve("egg"))
    figure = png(plot_design, summary, CURVE_GRID_C, band, draws.data_temperature_range_c)
    say(progress, f"recommended: {best or 'none (no net value lies above 0 with confidence)'}"
        f"{caution if best else ''}")
    return DesignArtefact(Manifest("design", to_dict(settings), provenance),
                          {"design.png": figure}, summary, sheet)
