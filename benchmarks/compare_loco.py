"""Leave-one-cage-out warm from the full posterior against exact NUTS refits, on the shipped
census (issue 36, item 8; SPEC section 11).

``compare --method loco`` used to calibrate every model anew without every cage (models x
cages NUTS fits: 32 by default on the shipped census, stopped after 6 of 16 in the
README's run). It now scores each cage by importance sampling from the model's full
posterior (``criticism.importance_loco``) and refits only the cages whose k-hat is above 0.7
(Laplace by default, ``criticism.loco_unit``). This script

1. runs the stage as a user would, ``run_compare`` with the default models and LOCO
   settings but shorter chains (timed: the calibrations and the leave-one-cage-out apart);
2. for ``--check-models`` x ``--cages``, scores each cage by all three engines: importance
   sampling from the stage's posterior, a Laplace refit of the census without it, and an
   exact NUTS refit with the calibration's settings (timed per refit);
3. times ``importance_loco`` on a posterior of the stage's default draws (``compare``'s
   own calibrations, 2 x 500 since issue 36; 4,000 before, as the JSON of that run says; the
   stage's draws tiled: the cost is the simulations', which does not depend on the values),
   so the default run's leave-one-cage-out time is measured, not extrapolated.

Where a NUTS refit's own k-hat is above 0.7 it is no reference either: ``--long
MODEL:CAGE,...`` reruns those refits longer (NUTS with ``--long-factor`` times the draws,
Laplace with as many times its draws) and adds them to the JSON under ``long_check``,
with their own command line, leaving the rest as it was.

Run: ``.venv/bin/python benchmarks/compare_loco.py [--draws 500 --tune 500 --chains 2
--check-models binomial,binomial-pooled --cages cool_20C_12h_none,hot_32C_8h_agar,
base_25C_16h_water]``. Writes benchmarks/compare_loco.json under ``_common``'s header
(commit, source hash, settings, command line).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from _common import ROOT, header, this_tree, write_json

from bsf_robust.inference.criticism import (
    VARIANTS,
    census_laplace,
    importance_loco,
    loco_unit,
    variants,
)
from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.model.census import CensusData
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.workflow.stages import CompareSettings, run_compare
from bsf_robust.workflow.worlds import SHIPPED_CENSUS

#: The draws of compare's default calibrations (2 chains x 500): what the default run weighs.
DEFAULT_DRAWS = CompareSettings().calibration.chains * CompareSettings().calibration.draws


def main() -> None:
    this_tree()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # compare's own calibrations by default: the refits are checked as a user's run makes them.
    default = CompareSettings().calibration
    parser.add_argument("--draws", type=int, default=default.draws)
    parser.add_argument("--tune", type=int, default=default.tune)
    parser.add_argument("--chains", type=int, default=default.chains)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--check-models", default="binomial,binomial-pooled")
    parser.add_argument("--cages", default="cool_20C_12h_none,hot_32C_8h_agar,"
                                           "base_25C_16h_water")
    parser.add_argument("--long", default="", help="MODEL:CAGE pairs to refit longer")
    parser.add_argument("--long-factor", type=int, default=8)
    parser.add_argument("--out", default=str(ROOT / "benchmarks/compare_loco.json"))
    args = parser.parse_args()
    census = CensusData.load(SHIPPED_CENSUS)
    params = paper_parameters()
    calibration = CalibrationSettings(draws=args.draws, tune=args.tune, chains=args.chains,
                                      seed=args.seed)
    settings = CompareSettings(calibration=calibration)
    if args.long:
        long_check(args, census, params, settings)
        return
    marks = []

    def progress(message: str) -> None:
        marks.append((time.perf_counter(), message))
        print(message, flush=True)

    clock = time.perf_counter()
    artefact = run_compare(settings, census, params, {}, None, progress)
    stage_seconds = time.perf_counter() - clock
    loco_start = next(t for t, m in marks if m.startswith("leave-one-cage-out"))
    summary = artefact.summary
    stage = {"seconds": round(stage_seconds, 1),
             "calibration_seconds": round(loco_start - clock, 1),
             "loco_seconds": round(clock + stage_seconds - loco_start, 1),
             "verdict": summary["verdict"], "best": summary["best"],
             "clear": summary["clear"], "preferred": summary["preferred"],
             "models": {m["name"]: {
                 "elpd": m["elpd"], "se": m["se"], "elpd_diff": m["elpd_diff"],
                 "dse": m["dse"], "loco_khat_max": m["loco_khat_max"],
                 "loco_refits": m["loco_refits"], "psis_loo_elpd": m["psis_loo"]["elpd"],
                 "psis_loo_n_high_k": m["n_high_k"],
                 "calibration_max_r_hat": m["max_r_hat"],
                 "per_cage": {c: {k: s[k] for k in ("elpd", "khat", "engine")}
                              for c, s in m["leave_one_cage_out"]["per_cage"].items()}}
                 for m in summary["models"]}}
    print(json.dumps(stage, indent=1), flush=True)

    checks = {}
    cages = args.cages.split(",")
    for variant in variants(tuple(args.check_models.split(","))):
        idata = artefact.posteriors[variant.name].idata
        clock = time.perf_counter()
        fast = importance_loco(census, idata, params, settings.effect_nodes, args.seed)
        importance_seconds = time.perf_counter() - clock
        clock = time.perf_counter()
        whole = census_laplace(variant, census, calibration, params)
        mode_seconds = time.perf_counter() - clock
        rows = {}
        for held in cages:
            laplace = loco_unit(variant, held, census, calibration, params,
                                settings.effect_nodes, "laplace", settings.refit_draws, whole)
            nuts = loco_unit(variant, held, census, calibration, params,
                             settings.effect_nodes, "nuts", settings.refit_draws, None)
            rows[held] = {
                "importance": {k: fast[held][k] for k in ("elpd", "khat")},
                "laplace": {k: laplace[k] for k in ("elpd", "khat", "seconds")},
                "nuts": {k: nuts[k] for k in ("elpd", "khat", "seconds", "max_r_hat",
                                              "divergences")},
                "stage": stage["models"][variant.name]["per_cage"][held]}
            print(held, json.dumps(rows[held]), flush=True)
        checks[variant.name] = {"importance_seconds_all_cages": round(importance_seconds, 1),
                                "census_mode_seconds": round(mode_seconds, 1), "cages": rows}

    # The default run's importance sampling: the same simulations over its draws.
    timing = {}
    for variant in variants(tuple(args.check_models.split(","))):
        idata = artefact.posteriors[variant.name].idata
        n = idata.posterior.sizes["chain"] * idata.posterior.sizes["draw"]
        tiled = idata.isel(draw=np.arange(idata.posterior.sizes["draw"]).repeat(
            int(np.ceil(DEFAULT_DRAWS / n))))
        clock = time.perf_counter()
        importance_loco(census, tiled, params, settings.effect_nodes, args.seed)
        timing[variant.name] = {"draws": int(tiled.posterior.sizes["chain"]
                                             * tiled.posterior.sizes["draw"]),
                                "seconds_all_cages": round(time.perf_counter() - clock, 1)}
        print(variant.name, timing[variant.name], flush=True)

    write_json(args.out, {"stage": stage, "engines_against_nuts": checks,
                          "importance_at_default_draws": timing}, _settings(args, settings))


def _settings(args, settings: CompareSettings) -> dict:
    return vars(args) | {"out": None, "effect_nodes": settings.effect_nodes,
                         "refit_draws": settings.refit_draws, "refit_khat": settings.refit_khat,
                         "models": list(settings.models)}


def long_check(args, census: CensusData, params, settings: CompareSettings) -> None:
    """The ``--long`` refits: each pair's Laplace refit with ``long_factor`` times its draws
    and NUTS with as many times the calibration's draws, timed, under ``long_check``."""
    factor = args.long_factor
    calibration = replace(settings.calibration, draws=settings.calibration.draws * factor)
    rows = {}
    wholes = {}
    for pair in args.long.split(","):
        name, held = pair.split(":")
        variant = next(v for v in VARIANTS if v.name == name)
        if name not in wholes:
            wholes[name] = census_laplace(variant, census, settings.calibration, params)
        laplace = loco_unit(variant, held, census, settings.calibration, params,
                            settings.effect_nodes, "laplace", settings.refit_draws * factor,
                            wholes[name])
        nuts = loco_unit(variant, held, census, calibration, params, settings.effect_nodes,
                         "nuts", 0, None)
        rows[pair] = {"laplace": {k: laplace[k] for k in ("elpd", "khat", "seconds")},
                      "nuts": {k: nuts[k] for k in ("elpd", "khat", "seconds", "max_r_hat",
                                                    "divergences")}}
        print(pair, json.dumps(rows[pair]), flush=True)
    out = Path(args.out)
    doc = json.loads(out.read_text())
    doc["long_check"] = {"header": header(_settings(args, settings)),
                         "laplace_draws": settings.refit_draws * factor,
                         "nuts_draws_per_chain": calibration.draws, "results": rows}
    out.write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
