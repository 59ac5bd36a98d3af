"""The compare stage (SPEC section 11): model variants calibrated on one census and ranked
by how well they predict what they were not fitted to (:mod:`bsf_robust.inference.criticism`):
``compare.json``, ``compare.png`` and each model's posterior folder under ``models/``.

Leave-one-cage-out runs warm from each model's full posterior (importance sampling per cage)
and refits only the cages whose k-hat says its draws cannot stand in for the posterior
without them; a verdict is clear only where no score it rests on has a k-hat above 0.7."""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ...core.errors import InputError
from ...core.parallel import Execution, run_units, study_key
from ...core.progress import Progress, say
from ...core.settings import Settings, group, option, to_dict
from ...inference.criticism import (
    HIGH_KHAT,
    REFITS,
    SIMPLEST_FIRST,
    VARIANTS,
    census_laplace,
    importance_loco,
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
from ..registry import Stage, params_of, provenance_of
from .calibrate import PosteriorArtefact, run_calibrate

#: The ranking scores of ``--method``.
METHODS = {"loco": "leave-one-cage-out", "loo": "psis-loo"}


@dataclass(frozen=True)
class CompareCalibrationSettings(CalibrationSettings):
    """The calibrations of ``compare``: shorter chains than ``calibrate``'s 4 x 1000 (issue
    36). The ranking needs elpd differences and their SE, not 4,000 draws: on the shipped
    census 2 x 500 after 500 tuning steps gave each model a bulk ESS of 274-792, R-hat at
    most 1.014 and the verdict of the longer runs (not clear) in a quarter of the sampling
    steps: the whole default run took 484 s on 2 cores, 291 s of it the four calibrations
    (benchmarks/compare_default.json)."""

    draws: int = option(500, "draws per chain (compare's calibrations: 2 x 500 estimate "
                        "the elpd differences; calibrate's default is 4 x 1000)", minimum=1)
    tune: int = option(500, "tuning steps per chain", minimum=0)
    chains: int = option(2, "chains", minimum=1)


@dataclass(frozen=True)
class CompareSettings(Settings):
    """Which models to calibrate and how to score them (SPEC section 11)."""

    models: tuple[str, ...] = option(tuple(v.name for v in VARIANTS), "comma-separated "
                                     "models: binomial or beta-binomial deaths, with cage "
                                     "effects or '-pooled'", metavar="NAMES")
    method: str = option("loco", "the score that ranks: 'loco' leaves each cage out (the "
                         "honest score for the next cage; warm from each model's posterior, "
                         "see --loco-refit), 'loo' PSIS-LOO over census cells only "
                         "(optimistic about a new cage)", choices=tuple(METHODS))
    loco_refit: str = option("laplace", "how leave-one-cage-out refits a cage whose score by "
                             "importance sampling from the full posterior has a k-hat above "
                             "--refit-khat: 'laplace' fits the census without it by the "
                             "calibration's Laplace approximation, importance-corrected "
                             "(seconds), 'nuts' calibrates it anew (the exact refit; minutes "
                             "each)", choices=REFITS)
    refit_khat: float = option(HIGH_KHAT, "k-hat of a cage's importance-sampling score above "
                               "which leave-one-cage-out refits it (0 refits every cage: with "
                               "--loco-refit nuts the exact loop of models x cages "
                               "calibrations)", minimum=0.0)
    refit_draws: int = option(2000, "draws of a Laplace refit's importance sampling (on a "
                              "test world 1,000 left k-hats up to 0.72, 2,000 up to 0.62)",
                              minimum=50)
    effect_nodes: int = option(25, "cage effects at which a held-out cage's likelihood is "
                               "simulated and interpolated over +-8 sd (17 leave about 0.007 "
                               "nats where the cage's eggs pin its effect tightly; a refit "
                               "costs far more)",
                               minimum=5)
    calibration: CompareCalibrationSettings = group(
        CompareCalibrationSettings, "calibration (of every model; --likelihood and "
        "--cage-effects are set per model by --models)")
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
    band's coverage), then with ``method="loco"`` score each cage left out, warm from each
    posterior (:func:`_leave_one_cage_out`), and rank: ``clear`` only where the runner-up
    is more than 2 SE behind and no model's ranking score has a k-hat above 0.7, and
    ``preferred`` only a model whose score has none."""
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
        fit = diag["misfit"]
        rows.append({"name": variant.name, "likelihood": variant.likelihood,
                     "cage_effects": variant.cage_effects, "psis_loo": loo[variant.name],
                     "coverage90": diag["predictive_coverage_90"],
                     "coverage90_by_kind": fit["coverage"],
                     "misfit": {"verdict": fit["verdict"], "not_followed": fit["not_followed"],
                                "scales_beyond": [c["name"] for c in fit["scales"]
                                                  if c["beyond"]]},
                     "max_r_hat": diag["max_r_hat"], "divergences": diag["divergences"]})
    if settings.method == "loco":
        cages = _leave_one_cage_out(settings, models, census, params, posteriors, store,
                                    progress)
        for row in rows:
            row["leave_one_cage_out"] = cages[row["name"]]
    score = "leave_one_cage_out" if settings.method == "loco" else "psis_loo"
    for row in rows:
        main = row[score]
        row.update({k: main[k] for k in ("elpd", "se", "elpd_diff", "dse")})
        row.update({k: row["psis_loo"][k] for k in ("pareto_k_max", "n_high_k")})
        loco = row.get("leave_one_cage_out")
        row["loco_khat_max"] = None if loco is None else loco["khat_max"]
        row["loco_refits"] = None if loco is None else loco["refits"]
    rows.sort(key=lambda r: -r["elpd"])
    doubts = {r["name"]: d for r in rows if (d := _doubt(r, settings.method))}
    for row in rows:
        row["reliable"] = row["name"] not in doubts
    best, runner = rows[0], rows[1]
    # An unreliable score (a k-hat above 0.7) tells nothing apart, so nothing is clear.
    clear = bool(runner["elpd_diff"] > 2 * runner["dse"]) and not doubts
    # Those the score cannot tell from the best (within 2 SE of the difference): the
    # simplest of them scored reliably is the one to use; if none is, the best-ranked
    # model scored reliably (None: none is).
    tied = [r for r in rows if r["elpd_diff"] <= 2 * r["dse"] and r["reliable"]]
    if tied:
        preferred = min((r["name"] for r in tied), key=SIMPLEST_FIRST.index)
    else:
        preferred = next((r["name"] for r in rows if r["reliable"]), None)
    summary = {"method": METHODS[settings.method], "best": best["name"],
               "clear": clear, "preferred": preferred, "data": census.source,
               "cages": len(census), "cells": loo[best["name"]]["n"], "models": rows,
               "verdict": _verdict(rows, clear, preferred, doubts, settings, len(census)),
               **_follows_better(rows, len(census))}
    if settings.method == "loco":
        summary["loco_engine"] = (f"importance sampling from each model's posterior; "
                                  f"{settings.loco_refit} refits of the cages of k-hat above "
                                  f"{settings.refit_khat:g}")
    say(progress, summary["verdict"])
    say(progress, summary["fit"])
    figure = png(plot_compare, summary)
    return CompareArtefact(Manifest("compare", to_dict(settings), provenance),
                           {"compare.png": figure}, summary, posteriors)


def _leave_one_cage_out(settings: CompareSettings, models, census: CensusData,
                        params: ParameterSet, posteriors: dict, store: Path | None,
                        progress: Progress) -> dict[str, dict]:
    """Each model's leave-one-cage-out score: every cage by importance sampling from the
    model's posterior (:func:`importance_loco`), then the cages of k-hat above
    ``refit_khat`` refitted (:func:`loco_unit`, units on
    :func:`~bsf_robust.core.parallel.run_units`, resumable from ``store``); of a cage's two
    scores the one of the lower k-hat stands (a refit that finds no usable draw leaves the
    importance score). The model's elpd, se, elpd_diff, dse (:func:`pointwise_scores`),
    its held-out band coverage, ``per_cage``, ``khat_max``, ``n_high_k``, ``refits`` and,
    for NUTS refits, their worst R-hat and divergences."""
    say(progress, f"leave-one-cage-out: {len(census)} cages x {len(models)} models by "
                  "importance sampling from each model's posterior")
    scores = {v.name: importance_loco(census, posteriors[v.name].idata, params,
                                      settings.effect_nodes, settings.calibration.seed)
              for v in models}
    todo = [(v, e.name) for v in models for e in census
            if scores[v.name][e.name]["khat"] > settings.refit_khat]
    if todo:
        # A NUTS refit's chains in parallel only on the cores its worker is left (2 workers
        # x 2 chain processes on 2 cores oversubscribe); PyMC's draws do not depend on it.
        refit = replace(settings.calibration, cores=settings.execution.unit_threads(
            settings.calibration.cores))
        wholes = {} if settings.loco_refit == "nuts" else {
            v.name: census_laplace(v, census, settings.calibration, params)
            for v in models if any(u is v for u, _ in todo)}
        units = [(f"{v.name}__{held}", (v, held, census, refit, params, settings.effect_nodes,
                                        settings.loco_refit, settings.refit_draws,
                                        wholes.get(v.name)))
                 for v, held in todo]
        say(progress, f"leave-one-cage-out: {len(units)} {settings.loco_refit} refits of "
                      f"cages of k-hat above {settings.refit_khat:g}")
        folder = None if store is None else store / settings.unit_key(census, params)
        done = run_units(loco_unit, units, settings.execution, folder,
                         None if progress is None else lambda m: say(progress, m))
        for v, held in todo:
            fast, refitted = scores[v.name][held], done[f"{v.name}__{held}"]
            better = (refitted if np.isfinite(refitted["elpd"])
                      and refitted["khat"] <= fast["khat"] else fast)
            scores[v.name][held] = better | {
                "importance_elpd": fast["elpd"], "importance_khat": fast["khat"],
                "refit_elpd": refitted["elpd"], "refit_khat": refitted["khat"],
                "refit_seconds": refitted["seconds"]}
    totals = pointwise_scores({v.name: np.array([scores[v.name][e.name]["elpd"]
                                                 for e in census]) for v in models})
    out = {}
    for v in models:
        cages = scores[v.name]
        nuts = [c for c in cages.values() if c["engine"] == "nuts"]
        out[v.name] = totals[v.name] | {
            "coverage90": float(np.mean([c["coverage90"] for c in cages.values()])),
            "per_cage": cages, "khat_max": max(c["khat"] for c in cages.values()),
            "n_high_k": sum(c["khat"] > HIGH_KHAT for c in cages.values()),
            "refits": sum(c["engine"] != "importance" for c in cages.values()),
            "max_r_hat": max((c["max_r_hat"] for c in nuts), default=None),
            "divergences": sum(c["divergences"] for c in nuts) if nuts else None}
    return out


def _follows_better(rows: list[dict], cages: int) -> dict:
    """Which model follows the record better (SPEC section 12), beside which predicts
    better: fewest cages not followed, then fewest scales beyond what the measurement can
    have, then the predictive band's coverage nearest its nominal 90 % (a band that holds
    more is as wrong as one that holds less: a noise scale that absorbs the misfit widens
    it). ``follows_better`` is None where the models do not differ in the first two, or
    where several tie for the best in them (coverage alone does not tell them apart)."""
    def key(row):
        fit = row["misfit"]
        return len(fit["not_followed"]), len(fit["scales_beyond"]), abs(row["coverage90"] - 0.9)

    def said(row):
        fit = row["misfit"]
        return (f"{row['name']} {fit['verdict']} ({len(fit['not_followed'])} of {cages} cages "
                f"not followed" + (f"; {', '.join(fit['scales_beyond'])} beyond the "
                                   "measurement" if fit["scales_beyond"] else "") + ")")

    ranked = sorted(rows, key=key)
    if key(ranked[0])[:2] == key(ranked[-1])[:2]:
        return {"follows_better": None,
                "fit": "the models do not differ in how they follow the record: "
                       + "; ".join(map(said, ranked))}
    best = [r["name"] for r in ranked if key(r)[:2] == key(ranked[0])[:2]]
    if len(best) > 1:
        return {"follows_better": None,
                "fit": f"{' and '.join(best)} follow the record alike, better than the "
                       "others: " + "; ".join(map(said, ranked))}
    return {"follows_better": ranked[0]["name"],
            "fit": f"{ranked[0]['name']} follows the record better: "
                   + "; ".join(map(said, ranked))}


def _doubt(row: dict, method: str) -> str | None:
    """Why the model's ranking score is unreliable (a k-hat above 0.7), None if it is not."""
    if method == "loo":
        n = row["psis_loo"]["n_high_k"]
        return f"PSIS-LOO k-hat > {HIGH_KHAT:g} in {n} census cells" if n else None
    high = [c for c, s in row["leave_one_cage_out"]["per_cage"].items()
            if s["khat"] > HIGH_KHAT]
    return f"k-hat > {HIGH_KHAT:g} at {', '.join(high)}" if high else None


def _verdict(rows: list[dict], clear: bool, preferred: str | None, doubts: dict[str, str],
             settings: CompareSettings, cages: int) -> str:
    best, runner = rows[0], rows[1]
    method = settings.method
    gap = f"{runner['elpd_diff']:.1f} nats (SE {runner['dse']:.1f}"
    gap += f" over {cages} cages, a rough SE)" if method == "loco" else ")"
    if doubts:
        remedy = ("rank by --method loco, or sample more --draws" if method == "loo" else
                  "--loco-refit nuts refits those cages exactly" if settings.loco_refit ==
                  "laplace" else "more --draws for the refits")
        choice = (f"preferred on a reliable score: {preferred}" if preferred else
                  "no model is scored reliably")
        return (f"not clear: {best['name']} ranks first by {METHODS[method]}, {gap} ahead "
                f"of {runner['name']}, but "
                + "; ".join(f"{name}'s score is unreliable, {why}" for name, why in
                            doubts.items())
                + f" ({remedy}); {choice}")
    if clear:
        return (f"{best['name']} predicts best by {METHODS[method]}: ahead of "
                f"{runner['name']} by {gap}, more than 2 SE")
    return (f"{best['name']} and {runner['name']} are not told apart by {METHODS[method]} "
            f"({gap}, within 2 SE): use the simplest of those within 2 SE, {preferred}")


def compare_command(settings: CompareSettings, args, say) -> None:
    from ...core.parallel import discard_partial, partial_store

    clock = time.perf_counter()
    census = CensusData.load(args.data)
    artefact = run_compare(settings, census, params_of(args),
                           provenance_of(args, "data", "params"),
                           partial_store(Path(args.out)), say)
    artefact.save(args.out, time.perf_counter() - clock)
    discard_partial(Path(args.out))
    s = artefact.summary
    # k>0.7: PSIS-LOO's cells; LOCO k: the largest k-hat of a held-out cage's score (and how
    # many cages were refitted); a row whose ranking score has a k-hat above 0.7 is marked.
    # 90% band: the share of every cell inside the predictive band, then of the live
    # females, males and eggs (F/M/E; "-" where the census has none); follows: the misfit
    # verdict and how many cages the model does not follow.
    print(f"{'model':>22} {'elpd':>9} {'se':>6} {'diff':>7} {'dse':>6} {'k>0.7':>5} "
          f"{'LOCO k':>6} {'refits':>6} {'90% band':>8} {'F/M/E':>11} {'follows':>7}   "
          f"({s['method']}; PSIS-LOO's k over {s['cells']} cells)")
    for m in s["models"]:
        loco = ("     -      -" if m["loco_khat_max"] is None else
                f"{m['loco_khat_max']:6.2f} {m['loco_refits']:6d}")
        kinds = "/".join("-" if v is None else f"{v * 100:.0f}"
                         for v in m["coverage90_by_kind"].values())
        fit = m["misfit"]
        follows = "yes" if fit["verdict"] == "follows" else f"no ({len(fit['not_followed'])})"
        print(f"{m['name']:>22} {m['elpd']:9.1f} {m['se']:6.1f} {m['elpd_diff']:7.1f} "
              f"{m['dse']:6.1f} {m['n_high_k']:5d} {loco} {m['coverage90']:8.0%} {kinds:>11} "
              f"{follows:>7}" + ("" if m["reliable"] else "   unreliable"))
    print(f"{s['verdict']}; {s['fit']}; wrote {args.out}/")


STAGE = Stage(
    "compare", "model criticism: which observation model the census supports",
    "Calibrate model variants on one census (binomial or beta-binomial deaths, with "
    "or without cage effects) and rank them by the expected log predictive density "
    "of data they were not fitted to: PSIS-LOO over census cells, and "
    "leave-one-cage-out (the honest score for the next cage), warm from each "
    "model's posterior, refitting only the cages whose k-hat says its draws cannot "
    "stand in. A verdict resting on a k-hat above 0.7 is never clear. Writes "
    "compare.json (per model: elpd, se, elpd_diff, dse, Pareto k, LOCO k-hat, the "
    "90 % band's coverage; best; method), compare.png (az.plot_compare) and each "
    "model's posterior folder under models/ (SPEC section 11). Refits run serially, "
    "on --workers or on --scheduler; finished ones wait in <out>.partial/.",
    CompareSettings, compare_command, {"data": True, "params": False},
    artefact=CompareArtefact,
    epilog="Example:\n  bsf-robust compare --data data/synthetic/census.csv --out "
    "runs/compare\n  (4 calibrations of 2 x 500 draws, about 5 minutes on 2 cores, "
    "then leave-one-cage-out, about 3 more; benchmarks/compare_default.json)")
