# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: -all
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
# ---

# %% [markdown]
# # 10 A season that learns
#
# **The question.** A producer never stops production to run an experiment: every cycle a
# room of K cages runs, and every cage's census is data. Should each cycle's cages all run
# the plan the posterior recommends now, or should one of them run a slightly different
# schedule whose census teaches the cycles still to come something the plan needs?
#
# **The method** (SPEC section 13; dual control, Wieland's "learning by doing"). The season's
# posterior is a set of weighted draws. After each cycle, the cycle's censuses reweight it
# exactly, with each cage's own fecundity effect integrated out. Where those weights cannot
# be trusted (too few effective draws, a Pareto k-hat above 0.7), the whole census is
# refitted instead. The default policy, `dual`, gives a cage to a *probe* (the plan moved by
# a few degrees) only where the pre-posterior value of its census is worth more than the
# eggs it costs. That value is what the census is expected to change in the plan of the
# K x (N-1) cages still to come. Probing fades as the posterior contracts and the cycles
# run out. `passive` updates and replans but never probes; `plan-once` never updates.
#
# Here we read `bsf-robust all`'s short season study (or run one), then decide one real
# cycle with `season next` and read its reasons.

# %%
import os
from pathlib import Path

from bsf_robust.model.parameters import paper_parameters
from bsf_robust.workflow.pipeline import PipelineSettings, pipeline_steps
from bsf_robust.workflow.plots import plot_season_next, plot_season_study, show
from bsf_robust.workflow.registry import open_posterior
from bsf_robust.workflow.stages import (
    SeasonNextSettings,
    SeasonStudyArtefact,
    calibrated_folder,
    season_next,
    season_study,
)
from bsf_robust.workflow.stages.season import posterior_world

QUICK = True

paper = paper_parameters()
# `make run`'s calibration (or $BSF_POSTERIOR); without one, a quick one of the shipped census.
POSTERIOR = calibrated_folder(Path(os.environ.get("BSF_POSTERIOR", "../runs/all/calibrate")),
                              Path("../data/synthetic/census.csv"), paper)
print("posterior:", POSTERIOR)
posterior = open_posterior(POSTERIOR)

# %% [markdown]
# ## Seasons in known worlds
# `bsf-robust all` runs a short study (step `season`): truths drawn around the posterior's
# medians, wider than the posterior, and the same cages and noise for every policy (common
# random numbers). Each season is judged against its world's oracle, the best plan for
# that truth. We reuse that study when it is there; otherwise we run it with the settings
# `all` gives its step (quick: two worlds of two cycles of two cages without refits, about
# a minute; otherwise four worlds of five cycles of four cages).

# %%
folder = POSTERIOR.parent / "season"
if (folder / "season.json").exists():
    study = SeasonStudyArtefact.load(folder)
else:
    settings = next(step.settings for step in pipeline_steps(PipelineSettings(quick=QUICK))
                    if step.name == "season")
    study = season_study(settings, posterior_world(posterior, paper), paper, posterior, {})
s = study.summary
for policy, row in s["policies"].items():
    r = row["cumulative_regret"]
    ci = "" if r["ci"] is None else f" (95 % CI {r['ci'][0]:+.2%} .. {r['ci'][1]:+.2%})"
    print(f"{policy:>16}: regret {r['mean']:+.2%}{ci}; eggs per cycle x oracle "
          + " ".join(f"{v:.3f}" for v in row["ratio_to_oracle_per_cycle"])
          + "; probe cages per cycle " + " ".join(f"{v:.1f}" for v in row["probes_per_cycle"]))
show(plot_season_study, s)

# %% [markdown]
# Two worlds cannot separate the policies: the intervals above are as wide as the
# differences. `benchmarks/season_study.py` runs the study at full size, and
# `docs/results.md` gives its figures. Note too that a regret can be negative: the
# oracle's plan is optimised over 100 cages of the truth, and the policies are judged on
# 400 others.
#
# ## The next cycle of a running season
# `bsf-robust season next --data CENSUS --cages K --cycles-left N --out DIR` decides a real
# cycle. It writes the K cages' census sheets (`next_cycle.csv`), and `season.json` with
# each cage's expected eggs, the information its census is expected to bring, and the
# policy's reason. After the cycle, append the filled sheets to the census and call it
# again with `--from DIR`: the posterior is updated with the new cages, not recalibrated.

# %%
settings = (SeasonNextSettings(cages=2, particles=200, scenarios=8, outcomes=8,
                               max_probe_cages=1, cycles_left=5) if QUICK
            else SeasonNextSettings(cages=4, cycles_left=10))
cycle = season_next(settings, posterior.census, paper, posterior, None, {})
for cage in cycle.summary["cages"]:
    e = cage["expected_egg_mass_mg"]
    print(f"{cage['name']}: {cage['role']:>5}, expected {e['mean']:.0f} mg "
          f"(90 % {e['p05']:.0f} .. {e['p95']:.0f}); {cage['reason']}")
show(plot_season_next, cycle.summary)
print(cycle.sheet.splitlines()[0])

# %% [markdown]
# **Try next.** Run `season simulate` on more worlds (`--worlds 20 --cycles 10`; on a Dask
# cluster with `--scheduler`), or drive a season from outside: fill in `next_cycle.csv`
# from the reference world (`bsf-robust synth`), append it, and call `season next --from`.
# `tests/test_season.py` checks that this gives the same schedules as `season simulate`.
