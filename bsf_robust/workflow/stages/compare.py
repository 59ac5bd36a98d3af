"""The compare stage (SPEC section 11): model variants calibrated on one census and ranked
by how well they predict what they were not fitted to (:mod:`bsf_robust.inference.criticism`):
``compare.json``, ``compare.png`` and each model's posterior folder under ``models/``."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ...core.errors import InputError
from ...core.parallel import Execution, run_units, study_key
from ...core.progress import Progress, say
from ...core.settings import Settings, group, option, to_dict
from ...inference.criticism import (
    HIGH_KHAT,
    SIMPLEST_FIRST,
    VARIANTS,
    loco_unit,
    loo_scores,
    pointwise_scores,
    variants,
)
from ...inference.priors import CalibrationSettings
from ...model.census import CensusData
from ...model.parameters import ParameterSet
from ..artefacts import Artefact, Manifest
from ..plots import plot_compare, png
from .calibrate import PosteriorArtefact, run_calibrate

#: The ranking scores of ``--method``.
METHODS = {"loco": "leave-one-cage-out", "loo": "psis-loo"}


@dataclass(frozen=True)
class CompareSettings(Settings):
    """Which models to calibrate and how to score them (SPEC section 11)."""

    models: tuple[str, ...] = option(tuple(v.name for v in VARIANTS), "comma-separated "
                                     "models: binomial or beta-binomial deaths, with cage "
                                     "effects or '-pooled'", metavar="NAMES")
    method: str = option("loco", "the score that ranks: 'loco' leaves each cage out and "
                         "refits (the honest score for the next cage; one calibration per "
                         "model and cage), 'loo' PSIS-LOO over census cells only (one "
                         "calibration per model; optimistic about a new cage)",
                         choices=tuple(METHODS))
    effect_nodes: int = option(17, "cage effects at which a held-out cage's likelihood is "
                               "simulated and interpolated (9 leave about 0.01 nats where the "
                               "cage's eggs pin its effect tightly; a refit costs far more)",
                               minimum=5)
    calibration: CalibrationSettings = group(CalibrationSettings, "calibration (of every "
                                             "model; --likelihood and --cage-effects are "
                                             "set per model by --models)")
    execution: Execution = group(Execution, "execution of the leave-one-cage-out refits")

    def __post_init__(self):
        super().__post_init__()
        variants(self.models)
        base = CalibrationSettings()
        if (self.calibration.likelihood, self.calibration.cage_effects) != (
                base.likelihood, base.cage_effects):
            raise InputError("compare sets --likelihood and --cage-effects per model: choose "
                             "the models with --models")
        if "k_ovi" not in self.calibration.names and any(
                v.cage_effects for v in variants(self.models)):
            raise InputError("models with cage effects need k_ovi in --parameters")

    def unit_key(self, census: CensusData, params: ParameterSet) -> str:
        """Hash of what a refit depends on: the settings (not where they run), the census's
        numbers, the parameter set the priors centre on and the code."""
        return study_key(self, census.to_csv_text(), params.theta().tobytes().hex())


@dataclass(frozen=True, eq=False)
class CompareArtefact(Artefact):
    """``compare.json`` (``models``, ``best``, ``method``), ``compare.png`` and
    ``models/<name>/`` (each model's calibration, as ``calibrate`` writes it)."""

    STAGE = "compare"
    FILES = (("summary", "compare.json"),)
    summary: dict
    posteriors: dict = field(default_factory=dict, repr=False)

    def write_files(self, out: Path) -> None:
        super().write_files(out)
        for name, posterior in self.posteriors.items():
            posterior.save(out / "models" / name)


def run_compare(settings: CompareSettings, census: CensusData, params: ParameterSet,
                provenance: dict[str, str], store: Path | None = None,
                progress: Progress = None) -> CompareArtefact:
    """Calibrate every model on the whole census (its posterior folder, PSIS-LOO, the 90 %
    band's coverage), then with ``method="loco"`` refit each without each cage in turn
    (units on :func:`~bsf_robust.core.parallel.run_units`, resumable from ``store``)."""
    models = variants(settings.models)
    if settings.method == "loco" and len(census) < 2:
        raise InputError("leave-one-cage-out needs at least two experiments (or --method "
                         "loo)", census.source)
    posteriors: dict[str, PosteriorArtefact] = {}
    for k, variant in enumerate(models, 1):
        say(progress, f"model {k}/{len(models)}: {variant.name}")
        posteriors[variant.name] = run_calibrate(
            variant.settings(settings.calibration), census, params, provenance,
            progressbar=False, progress=progress, figures=False)
    loo = loo_scores({name: p.idata for name, p in posteriors.items()})
    rows = []
    for variant in models:
        diag = posteriors[variant.name].diagnostics
        rows.append({"name": variant.name, "likelihood": variant.likelihood,
                     "cage_effects": variant.cage_effects, "psis_loo": loo[variant.name],
                     "coverage90": diag["predictive_coverage_90"],
                     "max_r_hat": diag["max_r_hat"], "divergences": diag["divergences"]})
    if settings.method == "loco":
        # A refit's chains in parallel only on the cores its worker is left (2 workers x 2
        # chain processes on 2 cores oversubscribe); PyMC's draws do not depend on it.
        refit = replace(settings.calibration, cores=settings.execution.unit_threads(
            settings.calibration.cores))
        units = [(f"{v.name}__{e.name}", (v, e.name, census, refit, params,
                                          settings.effect_nodes))
                 for v in models for e in census]
        say(progress, f"leave-one-cage-out: {len(units)} refits ({len(models)} models x "
                      f"{len(census)} cages)")
        folder = None if store is None else store / settings.unit_key(census, params)
        done = run_units(loco_unit, units, settings.execution, folder,
                         None if progress is None else lambda m: say(progress, m))
        pointwise = {v.name: np.array([done[f"{v.name}__{e.name}"]["elpd"] for e in census])
                     for v in models}
        scores = pointwise_scores(pointwise)
        for row in rows:
            cages = {e.name: done[f"{row['name']}__{e.name}"] for e in census}
            held = [c["coverage90"] for c in cages.values()]
            row["leave_one_cage_out"] = scores[row["name"]] | {
                "coverage90": float(np.mean(held)), "per_cage": cages,
                "khat_max": max(c["khat"] for c in cages.values()),
                "n_high_k": sum(c["khat"] > HIGH_KHAT for c in cages.values()),
                "max_r_hat": max(c["max_r_hat"] for c in cages.values()),
                "divergences": sum(c["divergences"] for c in cages.values())}
    score = "leave_one_cage_out" if settings.method == "loco" else "psis_loo"
    for row in rows:
        main = row[score]
        row.update({k: main[k] for k in ("elpd", "se", "elpd_diff", "dse")})
        row.update({k: row["psis_loo"][k] for k in ("pareto_k_max", "n_high_k")})
    rows.sort(key=lambda r: -r["elpd"])
    best, runner = rows[0], rows[1]
    clear = bool(runner["elpd_diff"] > 2 * runner["dse"])
    # Those the score cannot tell from the best (within 2 SE of the difference): the
    # simplest of them is the one to use.
    tied = [r["name"] for r in rows if r["elpd_diff"] <= 2 * r["dse"]]
    preferred = min(tied, key=SIMPLEST_FIRST.index)
    summary = {"method": METHODS[settings.method], "best": best["name"],
               "clear": clear, "preferred": preferred, "data": census.source,
               "cages": len(census), "cells": loo[best["name"]]["n"], "models": rows,
               "verdict": _verdict(best, runner, clear, preferred, settings.method,
                                   len(census))}
    say(progress, summary["verdict"])
    figure = png(plot_compare, summary)
    return CompareArtefact(Manifest("compare", to_dict(settings), provenance),
                           {"compare.png": figure}, summary, posteriors)


def _verdict(best: dict, runner: dict, clear: bool, preferred: str, method: str,
             cages: int) -> str:
    gap = f"{runner['elpd_diff']:.1f} nats (SE {runner['dse']:.1f}"
    gap += f" over {cages} cages, a rough SE)" if method == "loco" else ")"
    if clear:
        return (f"{best['name']} predicts best by {METHODS[method]}: ahead of "
                f"{runner['name']} by {gap}, more than 2 SE")
    return (f"{best['name']} and {runner['name']} are not told apart by {METHODS[method]} "
            f"({gap}, within 2 SE): use the simplest of those within 2 SE, {preferred}")
