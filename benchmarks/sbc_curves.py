"""Simulation-based calibration of the section 7 model: curve upper limbs and cage_sd.

Run: `.venv/bin/python benchmarks/sbc_curves.py [--replicates 20] [--draws 150]`. Each
replicate draws a truth from the prior (rate constants lognormal around the paper, the four
limb parameters from theirs, T_let below its positivity bound by a lognormal margin, cage_sd
half-normal and one fecundity effect per cage), simulates the shipped census design from it
with the observation model, calibrates the section 7 model (the default calibration, 2
chains, quick) and records the rank of the truth among the posterior draws and whether the
central 50 % and 90 % intervals hold it. A calibrated posterior covers 50 % and 90 % of the
time and gives uniform ranks.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import pymc as pm

from bsf_robust.calibrate import Calibration, calibrate
from bsf_robust.data import default_designs, synthesize
from bsf_robust.model import DYNAMIC_PARAMETER_NAMES
from bsf_robust.parameters import paper_parameters
from bsf_robust.posterior import ParameterDraws
from bsf_robust.priors import LIMB_NAMES, CalibrationSettings

WATCHED = (*LIMB_NAMES, "cage_sd", "k_ovi")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--replicates", type=int, default=20)
    parser.add_argument("--draws", type=int, default=150)
    parser.add_argument("--init", default=CalibrationSettings().init)
    args = parser.parse_args()
    paper = paper_parameters()
    designs = default_designs()
    settings = CalibrationSettings(draws=args.draws, tune=args.draws, chains=2, cores=2,
                                   init=args.init)
    with Calibration(synthesize(designs, paper, 0), settings, paper).model:
        prior = pm.sample_prior_predictive(args.replicates, random_seed=2026,
                                           var_names=[*DYNAMIC_PARAMETER_NAMES, *LIMB_NAMES,
                                                      "cage_sd", "cage_z"]).prior
    in50, in90, ranks = [], [], []
    start = time.perf_counter()
    for r in range(args.replicates):
        truth = {n: float(prior[n].values.ravel()[r]) for n in (*DYNAMIC_PARAMETER_NAMES,
                                                                 *LIMB_NAMES, "cage_sd")}
        effects = np.exp(truth["cage_sd"] * prior["cage_z"].values.reshape(
            args.replicates, -1)[r])
        world = paper.with_values({n: truth[n] for n in (*DYNAMIC_PARAMETER_NAMES, *LIMB_NAMES)})
        census = synthesize(designs, world, 1000 + r, cage_effects=effects)
        idata, diag, _, _ = calibrate(census, CalibrationSettings(
            **{**settings.__dict__, "seed": r}), paper, progressbar=False)
        post = ParameterDraws.from_idata(idata)
        row50, row90, row_rank = [], [], []
        for name in WATCHED:
            values = (post.cage_sd if name == "cage_sd"
                      else post.values[:, post.names.index(name)])
            q = np.quantile(values, [0.05, 0.25, 0.75, 0.95])
            row50.append(q[1] <= truth[name] <= q[2])
            row90.append(q[0] <= truth[name] <= q[3])
            row_rank.append(float(np.mean(values < truth[name])))
        in50.append(row50)
        in90.append(row90)
        ranks.append(row_rank)
        print(f"replicate {r + 1}: truth (rank among the draws) "
              + ", ".join(f"{n} {truth[n]:.3g} ({q:.2f})" for n, q in zip(WATCHED, row_rank,
                                                                      strict=True)))
        print(f"replicate {r + 1}: 90 % intervals hold {sum(row90)}/{len(WATCHED)}, worst R-hat "
              f"{diag.max_r_hat:.3f}, {diag.divergences} divergences, "
              f"{diag.sampling_seconds:.0f} s; so far 50 % / 90 % coverage "
              + ", ".join(f"{n} {np.mean(np.array(in50)[:, j]):.0%}/"
                          f"{np.mean(np.array(in90)[:, j]):.0%}"
                          for j, n in enumerate(WATCHED)), flush=True)
    in50, in90, ranks = np.array(in50), np.array(in90), np.array(ranks)
    print(f"\n{args.replicates} replicates in {time.perf_counter() - start:.0f} s")
    print(f"{'parameter':>14} {'50 % cover':>10} {'90 % cover':>10} {'rank mean':>9}")
    for j, name in enumerate(WATCHED):
        print(f"{name:>14} {in50[:, j].mean():>10.0%} {in90[:, j].mean():>10.0%} "
              f"{ranks[:, j].mean():>9.2f}")
    print(f"{'all':>14} {in50.mean():>10.0%} {in90.mean():>10.0%}")


if __name__ == "__main__":
    main()
