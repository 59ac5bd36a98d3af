"""What the census design lets ANY estimator say of a new cage's level (issue 22's loop: is the
prediction's 5 % error a property of the tool or of eight cages?).

An oracle that knows every parameter of the reference world's truth but the cages' fecundity
distribution, and knows each census cage's effect exactly (no observation noise, no ridge
with k5), infers that distribution as the tool's model has it: log(cage k_ovi) ~
Normal(log k_ovi, cage_sd), with the tool's priors (k_ovi LogNormal(paper's 0.79, 0.3),
cage_sd HalfNormal(0.3); :class:`CalibrationSettings`), on a grid. Its prediction of a plan's
mean egg mass over new cages is that posterior's mean of the Gauss-Hermite integral over a new
cage's effect, against the truth's own integral (cage sd 0.15). The census's counts say
nothing of (k_ovi, cage_sd) beyond the cages' effects and the other parameters, so under the
model's prior no estimator from the counts has a smaller expected squared error; at this one
truth it is no bound (a prior centred nearer it does better), but the Cramer-Rao bound is:
unbiased estimators from the cages' exact effects have an error sd of at least
``cramer_rao_sd`` (written beside; with the level's elasticities to log k_ovi and cage_sd).
The grid is checked against importance sampling from the prior on the shipped census.

1. The loop's eight censuses (benchmarks/loop_coverage.py: the shipped census, seed
   20261213, and seeds 1-7, their cage effects from the generator's streams, the experiment's
   cage from bsf_robust.workflow.worlds' :func:`after_experiment`): the oracle's error with
   the census's 8 cages and with the experiment's 9th, beside the tool's errors
   (loop_coverage.json after the experiment; level_coverage.json, the benchmark schedule
   without it).
2. ``--draws`` censuses of that design (their effects drawn afresh): the oracle's error mean,
   sd and share within 5 %, with the tool's prior and with one flat on log k_ovi (what the
   prior's centre, the paper's k_ovi 13 % above the truth's, adds).

For the benchmark schedule and the world's best plan (bsf_robust.workflow.worlds'
:func:`world_best_plan`): the level moves every plan about equally when the error is the
same for both.

Run: `.venv/bin/python benchmarks/level_oracle.py [--draws 4000]` (a minute). Writes
benchmarks/level_oracle.json.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from _common import this_tree, write_json
from scipy.special import logsumexp

from bsf_robust.decisions.control import EGG
from bsf_robust.inference.priors import CAGE_EFFECT_ON, CalibrationSettings
from bsf_robust.model.census import World
from bsf_robust.model.equations import THETA_INDEX
from bsf_robust.model.parameters import Cage, paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import BatchSimulator
from bsf_robust.workflow.worlds import (
    REFERENCE_WORLD,
    SHIPPED_SEED,
    experiment_log_effect,
    world_best_plan,
)

NODES = 24  # Gauss-Hermite nodes over a new cage's effect: the integrand is smooth


class Oracle:
    """The posterior of (log k_ovi, cage_sd) given the cages' exact log k_ovi on a grid, and
    the level it predicts for a schedule (the equations' k_ovi dependence tabulated once)."""

    def __init__(self, world: World, schedule: Schedule, flat_prior: bool):
        self.truth_k = float(world.params.theta(Cage())[THETA_INDEX[CAGE_EFFECT_ON]])
        settings = CalibrationSettings()
        self.paper_k = float(paper_parameters().theta(Cage())[THETA_INDEX[CAGE_EFFECT_ON]])
        self.log_k = np.log(self.truth_k) + np.linspace(-0.8, 0.8, 321)
        self.sd = np.linspace(0.004, 1.0, 250)
        log_prior_k = (np.zeros_like(self.log_k) if flat_prior else
                       -0.5 * ((self.log_k - np.log(self.paper_k)) / settings.prior_sigma_log) ** 2)
        self.log_prior = (log_prior_k[:, None]
                          - 0.5 * (self.sd[None, :] / settings.cage_sd_prior) ** 2)
        # The plan's mean final egg mass as a function of a cage's k_ovi, the rest the truth's.
        grid = np.exp(np.linspace(np.log(self.truth_k) - 2.5, np.log(self.truth_k) + 2.5, 401))
        theta = np.tile(world.params.theta(Cage()), (grid.size, 1))
        theta[:, THETA_INDEX[CAGE_EFFECT_ON]] = grid
        laid = BatchSimulator(schedule.n_days).run(theta, schedule)[:, -1, EGG]
        z, w = np.polynomial.hermite_e.hermegauss(NODES)
        self.w = w / w.sum()

        def level(log_k: np.ndarray, sd: np.ndarray) -> np.ndarray:
            at = log_k[..., None] + sd[..., None] * z
            return np.interp(at, np.log(grid), laid) @ self.w

        self.level = level
        self.level_grid = level(self.log_k[:, None], self.sd[None, :])
        self.truth = float(level(np.array(np.log(self.truth_k)), np.array(world.cage_sd)))

    def cramer_rao_sd(self, cage_sd: float, n: int, step: float = 1e-3) -> float:
        """The smallest sd of an unbiased estimator of the log level from ``n`` exact log
        effects of Normal(log k_ovi, cage_sd): Fisher information n / sd^2 for the mean and
        2 n / sd^2 for the sd, through the level's derivatives (central differences)."""
        mu = np.log(self.truth_k)

        def log_level(m, s):
            return np.log(float(self.level(np.array(m), np.array(s))))

        d_mu = (log_level(mu + step, cage_sd) - log_level(mu - step, cage_sd)) / (2 * step)
        d_sd = (log_level(mu, cage_sd + step) - log_level(mu, cage_sd - step)) / (2 * step)
        return float(np.sqrt(d_mu ** 2 * cage_sd ** 2 / n + d_sd ** 2 * cage_sd ** 2 / (2 * n)))

    def by_importance_sampling(self, log_effects: np.ndarray, n: int = 2_000_000,
                               seed: int = 0) -> float:
        """The check of :meth:`errors`'s grid: the same posterior by importance sampling from
        the tool's prior (no grid), the level by the same integral."""
        settings, rng = CalibrationSettings(), np.random.default_rng(seed)
        log_k = np.log(self.paper_k) + settings.prior_sigma_log * rng.standard_normal(n)
        sd = np.abs(settings.cage_sd_prior * rng.standard_normal(n))
        x = np.log(self.truth_k) + log_effects
        log_w = (-x.size * np.log(sd)
                 - 0.5 * ((x[None, :] - log_k[:, None]) ** 2).sum(axis=1) / sd ** 2)
        w = np.exp(log_w - log_w.max())
        return float((w * self.level(log_k, sd)).sum() / w.sum()) / self.truth - 1

    def errors(self, log_effects: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per census (rows of log effects on the truth's k_ovi): the oracle's relative error
        of the predicted level, and the truth's quantile in its posterior of the level."""
        x = np.log(self.truth_k) + log_effects
        n, mean = x.shape[1], x.mean(axis=1)
        ss = ((x - mean[:, None]) ** 2).sum(axis=1)
        out, quantile = np.empty(len(x)), np.empty(len(x))
        for i in range(len(x)):
            log_post = (self.log_prior - n * np.log(self.sd)[None, :]
                        - 0.5 * (ss[i] + n * (self.log_k[:, None] - mean[i]) ** 2)
                        / self.sd[None, :] ** 2)
            p = np.exp(log_post - logsumexp(log_post))
            out[i] = float((p * self.level_grid).sum()) / self.truth - 1
            quantile[i] = float(p[self.level_grid < self.truth].sum())
        return out, quantile


def loop_effects(world: World, seeds: tuple[int, ...]) -> np.ndarray:
    """The log cage effects of the loop's censuses (World.synthesize's stream) and of their
    experiment cage (bsf_robust.workflow.worlds.after_experiment's), one row per census."""
    return np.array([np.concatenate([world.cage_log_effects(seed), experiment_log_effect(
        world, k, None if seed == SHIPPED_SEED else seed)]) for k, seed in enumerate(seeds)])


def summary(errors: np.ndarray) -> dict:
    return {"mean": float(errors.mean()), "sd": float(errors.std(ddof=1)),
            "within_5_percent": float(np.mean(np.abs(errors) <= 0.05))}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=4000, help="censuses of the design")
    parser.add_argument("--out", default="benchmarks/level_oracle.json")
    args = parser.parse_args()
    this_tree()
    world = World.load(REFERENCE_WORLD)
    here = Path(__file__).parent
    loop = json.loads((here / "loop_coverage.json").read_text())
    level = json.loads((here / "level_coverage.json").read_text())
    seeds = tuple(r["seed"] for r in loop["censuses"])
    effects = loop_effects(world, seeds)
    fresh = world.cage_sd * np.random.default_rng(2026).standard_normal((args.draws, 9))
    best_plan = world_best_plan(world)
    out = {"censuses": list(seeds),
           "cage_log_effects": effects.round(4).tolist(),
           "tool": {"loop_after": [r["after"]["prediction_error"] for r in loop["censuses"]],
                    "benchmark_without": [r["error"] for r in level["censuses"]]},
           "schedules": {}}
    for label, schedule in {"benchmark": Schedule.benchmark(), "world_best": best_plan}.items():
        row = {}
        for prior in ("tool", "flat_log_k_ovi"):
            oracle = Oracle(world, schedule, flat_prior=prior != "tool")
            census8 = oracle.errors(effects[:, :8])[0]
            census9, q9 = oracle.errors(effects)
            row[prior] = {"truth_mg": oracle.truth,
                          "cramer_rao_sd_8_cages": oracle.cramer_rao_sd(world.cage_sd, 8),
                          "cramer_rao_sd_9_cages": oracle.cramer_rao_sd(world.cage_sd, 9),
                          "loop_censuses_8_cages": census8.tolist(),
                          "loop_censuses_9_cages": census9.tolist(),
                          "truth_quantile_9_cages": q9.tolist(),
                          "design_8_cages": summary(oracle.errors(fresh[:, :8])[0]),
                          "design_9_cages": summary(oracle.errors(fresh)[0])}
            print(label, prior, {k: v for k, v in row[prior].items()
                                 if k.startswith("design") or k == "loop_censuses_9_cages"},
                  flush=True)
        out["schedules"][label] = row
    oracle = Oracle(world, Schedule.benchmark(), flat_prior=False)
    out["check_shipped_9_cages"] = {
        "grid": float(oracle.errors(effects[:1])[0][0]),
        "importance_sampling": oracle.by_importance_sampling(effects[0])}
    print(out["check_shipped_9_cages"])
    write_json(args.out, out, vars(args) | {"world": REFERENCE_WORLD.name})


if __name__ == "__main__":
    main()
