"""`bsf-robust compare` on the shipped census and on an overdispersed census of the same
world (issue 23): does the comparison find the overdispersion, raise no false alarm on the
binomial data, and what does leave-one-cage-out say next to PSIS-LOO?

The overdispersed census is the reference world (`data/worlds/reference.toml`, the shipped
census's own truth and seed) with beta-binomial deaths of intra-cage correlation 0.01. Both
are compared with the same settings, side by side in one run.

Run: `.venv/bin/python benchmarks/compare_worlds.py [--method loo|loco --draws 1000
--tune 1000 --chains 4 --models binomial,beta-binomial]`. Writes
benchmarks/compare_worlds.json (and the compare folders under runs/compare_worlds/).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

from _common import ROOT, write_json

from bsf_robust.core.io import current_source
from bsf_robust.core.parallel import Execution, partial_store
from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.model.census import CensusData, World
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.workflow.stages import CompareSettings, run_compare
from bsf_robust.workflow.worlds import REFERENCE_WORLD, SHIPPED_CENSUS, SHIPPED_SEED

#: The overdispersed census's intra-cage correlation of one day's deaths (about 6 x the
#: binomial variance at 500 flies).
DISPERSION = 0.01


def censuses() -> dict[str, CensusData]:
    world = World.load(REFERENCE_WORLD)
    over = replace(world, noise=replace(world.noise, likelihood="beta-binomial",
                                        death_dispersion=DISPERSION))
    return {"shipped (binomial)": CensusData.load(SHIPPED_CENSUS),
            "overdispersed (beta-binomial 0.01)": over.synthesize(SHIPPED_SEED)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--method", default="loo", choices=("loo", "loco"))
    parser.add_argument("--models", default="binomial,beta-binomial")
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--tune", type=int, default=1000)
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--censuses", default="shipped,overdispersed",
                        help="which of the two (comma-separated)")
    parser.add_argument("--out", default=str(ROOT / "benchmarks/compare_worlds.json"))
    args = parser.parse_args()
    calibration = CalibrationSettings(draws=args.draws, tune=args.tune, chains=args.chains)
    settings = CompareSettings(models=tuple(args.models.split(",")), method=args.method,
                               calibration=calibration,
                               execution=Execution(workers=args.workers))
    results = {}
    chosen = args.censuses.split(",")
    for label, census in censuses().items():
        if label.split()[0] not in chosen:
            continue
        folder = ROOT / "runs/compare_worlds" / label.split()[0]
        clock = time.perf_counter()
        artefact = run_compare(settings, census, paper_parameters(), {}, partial_store(folder),
                               print)
        artefact.save(folder)
        s = artefact.summary
        results[label] = {
            "seconds": round(time.perf_counter() - clock, 1), "best": s["best"],
            "clear": s["clear"], "verdict": s["verdict"], "cells": s["cells"],
            "models": {m["name"]: {k: m[k] for k in ("elpd", "se", "elpd_diff", "dse",
                                                     "pareto_k_max", "n_high_k", "coverage90",
                                                     "max_r_hat", "divergences")}
                       | {"psis_loo": {k: m["psis_loo"][k] for k in ("elpd", "se",
                                                                     "elpd_diff", "dse")}}
                       | ({"loco_coverage90": m["leave_one_cage_out"]["coverage90"]}
                          if "leave_one_cage_out" in m else {})
                       for m in s["models"]}}
        print(json.dumps(results[label], indent=1))
    out, settings = Path(args.out), vars(args) | {"death_dispersion": DISPERSION}
    # Other censuses' results of an earlier run with the same settings and code are kept.
    earlier = json.loads(out.read_text()) if out.exists() else {"header": {}}
    anywhere = {"out": None, "censuses": None}
    if ((earlier["header"].get("settings") or {}) | anywhere, earlier["header"].get("source")) \
            == (settings | anywhere, current_source()):
        results = earlier["results"] | results
    write_json(out, {"results": results}, settings)


if __name__ == "__main__":
    main()
