"""Calibration geometry with a cage above the data's temperatures (issue 25, SPEC sections 6-7).

Run: `.venv/bin/python benchmarks/calibration_geometry.py [--draws 1000 --tune 1000 --chains 4]
[--hot-c 35] [--cases plain,hot]`. The shipped census, and the same plus ONE cage of its
reference world (data/worlds/reference.toml) at ``--hot-c`` C and 12 h for 14 days (water,
500 + 500, observed with the world's noise), calibrated with the default model (rate
constants, curve limbs, cage effects), side by side in one run: wall time, leapfrog steps per
draw, step size, divergences, the largest R-hat, the smallest bulk ESS (and that of T_let_egg,
dT_egg and the hot cage's effect), and the posterior geometry in the sampler's coordinates:
correlations of the egg limb, k_ovi, cage_sd and the hot cage's effect, how much of each one a
quadratic in the others explains beyond a straight line (a curved ridge), and, through one
posterior draw, the log density's curvature along each coordinate over +-0.05 (the narrowest
coordinates, and how much their curvature changes: what a fixed mass matrix cannot follow).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from bsf_robust.inference.calibrate import calibrate
from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.model.census import CensusData, ExperimentDesign, World, synthesize
from bsf_robust.model.parameters import Cage
from bsf_robust.model.schedule import Schedule

ROOT = Path(__file__).resolve().parents[1]
WORLD = ROOT / "data" / "worlds" / "reference.toml"
DATA = ROOT / "data" / "synthetic" / "census.csv"
HOT = "hot_cage"


def with_hot_cage(census: CensusData, temperature_c: float, seed: int = 7) -> CensusData:
    """The census plus one cage of the reference world at ``temperature_c``, 12 h, 14 days:
    its own fecundity effect drawn from the world's cage sd, observed with its noise."""
    world = World.load(WORLD)
    design = ExperimentDesign(HOT, Cage("water", 500, 500),
                              Schedule.constant(temperature_c, 12.0, 14))
    effect = np.exp(world.cage_sd * np.random.default_rng([seed, 1]).standard_normal(1))
    hot = synthesize((design,), world.params, seed=seed, observation=world.noise,
                     cage_effects=effect)
    return CensusData((*census.experiments, *hot.experiments), census.provenance,
                      f"{census.source} + {HOT} at {temperature_c:g} C")


def geometry(idata) -> dict:
    """Correlations and curvature of the posterior in the sampler's coordinates."""
    post = idata.posterior
    effect = post["cage_effect"]
    cols = {"log_dT_egg": np.log(post["dT_egg"].values.ravel()),
            "log_margin_egg": np.log(post["T_let_egg_margin"].values.ravel()),
            "log_k_ovi": np.log(post["k_ovi"].values.ravel()),
            "log_cage_sd": np.log(post["cage_sd"].values.ravel())}
    if HOT in effect["experiment"].values:
        cols["log_effect_hot"] = np.log(effect.sel(experiment=HOT).values.ravel())
    names = list(cols)
    x = np.column_stack([cols[n] for n in names])
    out = {"names": names, "correlation": np.round(np.corrcoef(x.T), 3).tolist(),
           "r2_linear": {}, "r2_quadratic": {}}
    for k, name in enumerate(names):
        others = np.delete(x, k, axis=1)
        linear = np.column_stack([np.ones(len(x)), others])
        pairs = [others[:, i] * others[:, j] for i in range(others.shape[1])
                 for j in range(i, others.shape[1])]
        quadratic = np.column_stack([linear, *pairs])
        for key, design in (("r2_linear", linear), ("r2_quadratic", quadratic)):
            beta, *_ = np.linalg.lstsq(design, x[:, k], rcond=None)
            out[key][name] = round(float(1 - np.var(x[:, k] - design @ beta) / np.var(x[:, k])), 3)
    return out


def curvatures(cal, idata) -> dict:
    """d^2 logp / dx^2 along each scalar coordinate of the sampler, through the first draw
    of chain 0, at 21 points over +-0.05: (smallest, largest) per coordinate."""
    from pymc.blocking import DictToArrayBijection

    point = dict(cal._initial_point)
    post = idata.posterior
    for name in point:
        base = name.removesuffix("_log__")
        if base in post:
            value = post[base].values[0, 0]
            point[name] = np.log(value) if name.endswith("_log__") else value
    raveled = DictToArrayBijection.map(point)
    out, offset = {}, 0
    for name, _, size, _ in raveled.point_map_info:
        if size == 1:
            grads = []
            for t in np.linspace(-0.05, 0.05, 21):
                x = raveled.data.copy()
                x[offset] += t
                grads.append(cal._logp_dlogp(x)[1][offset])
            curvature = np.gradient(np.array(grads), 0.005)
            out[name] = [round(float(curvature.min()), 1), round(float(curvature.max()), 1)]
        offset += size
    return dict(sorted(out.items(), key=lambda kv: kv[1][0]))


def run(census: CensusData, settings: CalibrationSettings) -> dict:
    start = time.perf_counter()
    idata, _, summary, cal = calibrate(census, settings, progressbar=False)
    seconds = time.perf_counter() - start
    stats = idata.sample_stats
    ess = summary["ess_bulk"]
    hot = f"cage_effect[{HOT}]"
    return {"seconds": round(seconds, 1),
            "steps_per_draw": round(float(stats["n_steps"].mean()), 1),
            "divergences": int(stats["diverging"].sum()),
            "draws": int(stats["diverging"].size),
            "max_r_hat": round(float(summary["r_hat"].max()), 4),
            "min_ess_bulk": round(float(ess.min()), 0),
            "ess_bulk": {n: round(float(ess[n]), 0) for n in ("T_let_egg", "dT_egg", hot)
                         if n in ess.index},
            "T_let_egg": [round(float(idata.posterior["T_let_egg"].mean()), 2),
                          round(float(idata.posterior["T_let_egg"].std()), 2)],
            "dT_egg": [round(float(idata.posterior["dT_egg"].mean()), 2),
                       round(float(idata.posterior["dT_egg"].std()), 2)],
            "step_size": round(float(stats["step_size"].mean()), 4),
            "geometry": geometry(idata), "curvature": curvatures(cal, idata)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=1000)
    parser.add_argument("--tune", type=int, default=1000)
    parser.add_argument("--chains", type=int, default=4)
    parser.add_argument("--hot-c", type=float, default=35.0)
    parser.add_argument("--cases", default="plain,hot")
    parser.add_argument("--out", default="benchmarks/calibration_geometry.json")
    args = parser.parse_args()
    census = CensusData.load(DATA)
    data = {"plain": census, "hot": with_hot_cage(census, args.hot_c)}
    out = Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    for which in args.cases.split(","):
        settings = CalibrationSettings(draws=args.draws, tune=args.tune, chains=args.chains)
        key = f"{which}:{args.chains}x{args.tune}+{args.draws}"
        results[key] = run(data[which], settings)
        r = results[key]
        print(f"{key}: {r['seconds']} s, {r['steps_per_draw']} steps/draw, {r['divergences']} "
              f"divergences of {r['draws']}, max R-hat {r['max_r_hat']}, min bulk ESS "
              f"{r['min_ess_bulk']:.0f} {r['ess_bulk']}; T_let_egg {r['T_let_egg']}, dT_egg "
              f"{r['dT_egg']}; step size {r['step_size']}; narrowest coordinates "
              f"{list(r['curvature'].items())[:3]}", flush=True)
        out.write_text(json.dumps(results, indent=1) + "\n")


if __name__ == "__main__":
    main()
