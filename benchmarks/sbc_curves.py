"""Simulation-based calibration of the section 7 model: curve upper limbs and cage_sd.

Run: `.venv/bin/python benchmarks/sbc_curves.py [--replicates 20] [--draws 150]`. Each
replicate draws a truth from the prior (rate constants lognormal around the paper, the four
limb parameters from theirs, T_let below its positivity bound by a lognormal margin, cage_sd
half-normal and one fecundity effect per cage), simulates the shipped census design from it
with the observation model, calibrates the section 7 model (the default calibration, 2
chains, quick) and records the rank of the truth among the posterior draws and whether the
central 50 % and 90 % intervals hold it. A calibrated posterior covers 50 % and 90 % of the
time and gives uniform ranks. Replicates are independent units: `--workers N` local
processes, `--scheduler ADDRESS` a Dask cluster, `--store DIR` keeps finished ones (resume).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pymc as pm
from _common import write_json

from bsf_robust.core.parallel import Execution, run_units
from bsf_robust.inference.calibrate import Calibration, calibrate
from bsf_robust.inference.posterior import ParameterDraws
from bsf_robust.inference.priors import CAGE_COORDINATE_NAMES, LIMB_NAMES, CalibrationSettings
from bsf_robust.model.census import default_designs, synthesize
from bsf_robust.model.equations import DYNAMIC_PARAMETER_NAMES
from bsf_robust.model.parameters import paper_parameters

WATCHED = (*LIMB_NAMES, "cage_sd", "k_ovi")


def replicate(r: int, truth: dict, effects: np.ndarray, settings: CalibrationSettings) -> dict:
    """One SBC replicate: census from the truth, calibration, rank and coverage per watched
    parameter (a unit of :func:`bsf_robust.core.parallel.run_units`)."""
    paper, designs = paper_parameters(), default_designs()
    world = paper.with_values({n: truth[n] for n in (*DYNAMIC_PARAMETER_NAMES, *LIMB_NAMES)})
    census = synthesize(designs, world, 1000 + r, cage_effects=effects)
    idata, diag, _, _ = calibrate(census, replace(settings, seed=r), paper, progressbar=False)
    post = ParameterDraws.from_idata(idata)
    out = {"in50": [], "in90": [], "rank": [], "max_r_hat": diag.max_r_hat,
           "divergences": diag.divergences, "seconds": diag.sampling_seconds}
    for name in WATCHED:
        values = (post.cage_sd if name == "cage_sd"
                  else post.values[:, post.names.index(name)])
        q = np.quantile(values, [0.05, 0.25, 0.75, 0.95])
        out["in50"].append(bool(q[1] <= truth[name] <= q[2]))
        out["in90"].append(bool(q[0] <= truth[name] <= q[3]))
        out["rank"].append(float(np.mean(values < truth[name])))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replicates", type=int, default=20)
    parser.add_argument("--draws", type=int, default=150)
    parser.add_argument("--init", default=CalibrationSettings().init)
    parser.add_argument("--limb-coordinates", default=CalibrationSettings().limb_coordinates,
                        choices=("softplus", "log"))
    parser.add_argument("--cage-coordinates", default=CalibrationSettings().cage_coordinates,
                        choices=tuple(CAGE_COORDINATE_NAMES))
    parser.add_argument("--out", default="benchmarks/sbc_curves.json",
                        help="coverage per parameter, added under the run's settings")
    parser.add_argument("--workers", type=int, default=1,
                        help="replicates on N local processes (chains then run one by one)")
    parser.add_argument("--scheduler", help="Dask scheduler address for the replicates")
    parser.add_argument("--store", help="keep finished replicates here (a rerun resumes)")
    args = parser.parse_args()
    paper = paper_parameters()
    spread = args.workers > 1 or args.scheduler
    settings = CalibrationSettings(draws=args.draws, tune=args.draws, chains=2,
                                   cores=1 if spread else 2, init=args.init,
                                   limb_coordinates=args.limb_coordinates,
                                   cage_coordinates=args.cage_coordinates)
    with Calibration(synthesize(default_designs(), paper, 0), settings, paper).model:
        prior = pm.sample_prior_predictive(args.replicates, random_seed=2026,
                                           var_names=[*DYNAMIC_PARAMETER_NAMES, *LIMB_NAMES,
                                                      "cage_sd", "cage_effect"]).prior
    names = (*DYNAMIC_PARAMETER_NAMES, *LIMB_NAMES, "cage_sd")
    truths = [{n: float(prior[n].values.ravel()[r]) for n in names}
              for r in range(args.replicates)]
    # The cages' effects as the prior draws them (whichever coordinates sample them).
    effects = prior["cage_effect"].values.reshape(args.replicates, -1)
    units = [(f"replicate_{r:03d}", (r, truths[r], effects[r], settings))
             for r in range(args.replicates)]
    start = time.perf_counter()
    done = run_units(replicate, units, Execution(args.workers, args.scheduler),
                     Path(args.store) if args.store else None, print)
    rows = list(done.values())
    for r, row in enumerate(rows):
        print(f"replicate {r + 1}: truth (rank among the draws) "
              + ", ".join(f"{n} {truths[r][n]:.3g} ({q:.2f})"
                          for n, q in zip(WATCHED, row["rank"], strict=True)))
        print(f"replicate {r + 1}: 90 % intervals hold {sum(row['in90'])}/{len(WATCHED)}, "
              f"worst R-hat {row['max_r_hat']:.3f}, {row['divergences']} divergences, "
              f"{row['seconds']:.0f} s")
    in50, in90, ranks = (np.array([row[k] for row in rows]) for k in ("in50", "in90", "rank"))
    print(f"\n{args.replicates} replicates in {time.perf_counter() - start:.0f} s")
    print(f"{'parameter':>14} {'50 % cover':>10} {'90 % cover':>10} {'rank mean':>9}")
    for j, name in enumerate(WATCHED):
        print(f"{name:>14} {in50[:, j].mean():>10.0%} {in90[:, j].mean():>10.0%} "
              f"{ranks[:, j].mean():>9.2f}")
    print(f"{'all':>14} {in50.mean():>10.0%} {in90.mean():>10.0%}")
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    results.pop("header", None)  # the file's header is its last run's; the keys name theirs
    # The first runs (non-centred cage effects) keep their keys.
    key = f"{args.limb_coordinates}:{args.replicates}x2x{args.draws}" + (
        "" if args.cage_coordinates == "noncentred" else f":{args.cage_coordinates}")
    results[key] = {
        "seconds": round(time.perf_counter() - start, 1),
        "cover50": {n: float(in50[:, j].mean()) for j, n in enumerate(WATCHED)},
        "cover90": {n: float(in90[:, j].mean()) for j, n in enumerate(WATCHED)},
        "rank_mean": {n: round(float(ranks[:, j].mean()), 3) for j, n in enumerate(WATCHED)},
        "all": [float(in50.mean()), float(in90.mean())],
        "divergences": [row["divergences"] for row in rows],
        "max_r_hat_per_replicate": [round(row["max_r_hat"], 3) for row in rows],
        "truth_cage_sd": [round(t["cage_sd"], 4) for t in truths]}
    write_json(out, results, vars(args))


if __name__ == "__main__":
    main()
