# ---
# jupyter:
#   jupytext:
#     cell_metadata_filter: -all
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
# ---

# %% [markdown]
# # 05 Bring your own census
#
# **The question.** You have counted your own breeding cages. How do you get from that
# spreadsheet to a calibrated model, a plan, and a daily climate table to program your
# climate controller with?
#
# **The format** (`data/README.md`). One CSV row per cage and day, with the header
#
# `experiment,day,temperature_c,light_h,feed,n_female_0,n_male_0,females_alive,males_alive,egg_mass_mg`
#
# - `experiment`: a name per cage; its rows together, days 0, 1, 2, ... in order;
# - `temperature_c`, `light_h`: the climate applied from that day to the next (15-40 C,
#   0-24 h; the last day may leave them blank);
# - `feed`: `none`, `water`, `agar` or `milk`, one per cage; `n_female_0`, `n_male_0`: pupae
#   stocked per sex;
# - `females_alive`, `males_alive`: live flies counted that day; `egg_mass_mg`: the
#   cumulative egg mass collected so far. Leave a cell blank on a day you did not count.
#
# Lines starting with `#` are comments. Below we stand in for your file with three cages of
# the shipped synthetic census; to use yours, set `CENSUS` to its path and run on.

# %%
from pathlib import Path

import numpy as np
import pandas as pd

from bsf_robust.core.errors import InputError
from bsf_robust.decisions.control import EGG, Economics, OCPSettings
from bsf_robust.decisions.planning import ScenarioPool
from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.model.census import CensusData
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.model.simulate import BatchSimulator
from bsf_robust.workflow.cli import main
from bsf_robust.workflow.plots import show
from bsf_robust.workflow.stages import OptimizeSettings, run_calibrate, run_optimize

QUICK = True

shipped = CensusData.load("../data/synthetic/census.csv")
mine = [e for e in shipped if e.name in ("base_25C_16h_water", "warm_28C_16h_none",
                                         "hot_32C_8h_agar")]
CENSUS = Path("my_census.csv")
CensusData(mine, source=str(CENSUS)).save(CENSUS)
print("\n".join(CENSUS.read_text().splitlines()[:6]))

# %% [markdown]
# ## The errors you will meet
# Every problem is reported in one line with the file, line and column, and nothing is
# written. Three typical slips, each in a copy of the file:

# %%
text = CENSUS.read_text()
lines = text.splitlines()
header = next(i for i, line in enumerate(lines) if line.startswith("experiment,"))
slips = {
    "a feed spelt differently": text.replace(",water,", ",Water,", 1),
    "a day left out": "\n".join(lines[:header + 3] + lines[header + 4:]) + "\n",
    "a count above the stock": text.replace(lines[header + 3],
                                       ",".join([*lines[header + 3].split(",")[:7],
                                                 "501", "500",
                                                 *lines[header + 3].split(",")[9:]]), 1),
}
for what, broken in slips.items():
    path = Path(f"broken_{what.split()[-1]}.csv")
    path.write_text(broken)
    try:
        CensusData.load(path)
    except InputError as err:
        print(f"{what:26s} -> {err.one_line()}")

# %% [markdown]
# The command line says the same and exits with code 2 (so scripts can tell bad input from
# a failed solve, code 1):

# %%
code = main(["fit", "--data", "broken_differently.csv", "--out", "fit_out", "--quiet"])
print("exit code", code, "; folder written:", Path("fit_out").exists())

# %% [markdown]
# ## Check, then calibrate
# `bsf-robust fit` is the quick check: least squares on a few parameters, every cage's fit
# drawn. Then the Bayesian calibration of notebook 02 on your cages (quick settings here;
# drop `QUICK` for the default 4 chains x 1000 draws).

# %%
census = CensusData.load(CENSUS)
paper = paper_parameters()
settings = (CalibrationSettings(draws=40, tune=40, chains=2, seed=0) if QUICK
            else CalibrationSettings(seed=0))
# Quick: only the posterior predictive figure is drawn (the rank, pair and prior figures
# of notebook 02 take longer to draw than the quick chains take to run).
posterior = run_calibrate(settings, census, paper, {}, progressbar=True,  # PyMC's bar
                          figures=not QUICK)
posterior.save(Path("my_posterior"))
d = posterior.diagnostics
print(f"R-hat max {d['max_r_hat']:.3f}, bulk ESS min {d['min_ess_bulk']:.0f}, divergences "
      f"{d['divergences']}; observations inside the 90 % predictive band: "
      f"{d['predictive_coverage_90']:.0%}")
show(posterior.figures["posterior_predictive.png"])

# %% [markdown]
# With quick settings R-hat stays above 1.01 (the chains are too short to agree); the
# default run meets R-hat <= 1.01 and ESS >= 400. About 90 % of your observations should lie
# in the 90 % band; far fewer means the model misses something about your cages.
#
# ## A plan for your next cage
# The mean over new cages of your posterior (notebook 04), kept within 3 C of the
# temperatures your census covers (`max_extrapolation_c`): the model knows your cages only
# where you counted them.

# %%
draws = posterior.draws()
S, HELD_OUT = ("10", 60) if QUICK else ("100", 1000)
plan = run_optimize(OptimizeSettings(OCPSettings(mode="mean"), S, held_out=HELD_OUT,
                                     max_extrapolation_c=3.0), paper, draws, {})
s = plan.summary
print(f"{s.solver_status}; held-out egg mass {s.held_out.egg_mass_mg:.0f} mg "
      f"(5-95 % of new cages {s.held_out.egg_mass_mg_band[0]:.0f} .. "
      f"{s.held_out.egg_mass_mg_band[1]:.0f}); temperatures within "
      f"{list(s.temperature_bounds_c)} C")

# %% [markdown]
# ## The daily climate table
# What to program, day by day, with the energy it takes (`Economics` defaults: an insulated
# 1 m^3 cage, a 40 W LED panel; set your own) and the egg mass to expect by then on new cages
# (median and 5-95 %).

# %%
pool = ScenarioPool(draws, paper, census.experiments[0].cage, 0, HELD_OUT, int(S))
eggs = BatchSimulator(14).run(pool.held_out_theta, plan.schedule)[:, :, EGG]
econ = Economics()
table = pd.DataFrame({
    "day": np.arange(14), "temperature_c": plan.schedule.temperature_c.round(1),
    "light_h": plan.schedule.light_h.round(1),
    "heat_cool_kwh": econ.heating_kwh(plan.schedule.temperature_c).round(3),
    "light_kwh": econ.lighting_kwh(plan.schedule.light_h).round(3),
    "egg_mass_mg_p05": np.percentile(eggs[:, 1:], 5, axis=0).round(0),
    "egg_mass_mg_median": np.median(eggs[:, 1:], axis=0).round(0),
    "egg_mass_mg_p95": np.percentile(eggs[:, 1:], 95, axis=0).round(0)})
table

# %% [markdown]
# **What you have.** A posterior of your cages (`my_posterior/posterior.nc`, ArviZ), a plan
# validated on new cages it never saw, and a table to program. The same from the command
# line:
#
# ```
# bsf-robust fit --data my_census.csv --out runs/fit
# bsf-robust all --data my_census.csv --out runs/mine      # calibration, plans, report
# bsf-robust optimize --mode cvar --posterior runs/mine/calibrate --max-extrapolation 3 \
#     --out runs/plan
# ```
#
# **Try next.** Notebook 06 replans a cage while it runs, from its first days' counts;
# notebook 07 plans the cycle length and a room of cages.
