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
# # 01 The model and the paper's benchmark
#
# **The question.** How many eggs does a breeding cage of black soldier flies lay in 14 days
# under the benchmark climate of Kobelski et al. (constant 25 C, 16 h of light, water, 500
# pupae of each sex), and how much more does the paper's optimal temperature and light
# schedule get? This notebook reproduces both from the paper's parameters.
#
# **The model.** Adult flies move through stages: young, active, mating, fertilised and old
# (five female and four male compartments, a mating pair counted once in each sex), with an
# energy reserve per sex and the cumulative egg mass: 11 states. Temperature acts through
# three Logan-10 curves (Eq. 1),
#
# $$r_T(T) = \frac{\alpha}{1 + k_L e^{-p (T - T_R)} + e^{-(T_{let} - T)/\Delta T}},$$
#
# one for the stage rates, one for the energy use and one for egg laying; light acts on
# partner finding, $r_L(\tau) = a_1 (1 - e^{-a_2 \tau})$ (Eq. 3); the feed scales
# maintenance and egg production (Table II). Egg mass grows at
# $\dot m_e = r_{T,egg}(T)\, k_{fed2}\, k_{ovi}\, N_{fert}$ (Eq. 21). All of it is ONE CasADi
# function (`bsf_robust.model.equations.build_rhs`); simulation, calibration and optimisation
# call it.

# %%
import matplotlib.pyplot as plt
import numpy as np

from bsf_robust.decisions.control import OCPSettings, optimize
from bsf_robust.model.equations import CURVE_GRID_C, STATE_NAMES, logan10
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.model.schedule import Schedule
from bsf_robust.model.simulate import Simulator
from bsf_robust.workflow.plots import plot_schedules, plot_trajectories, show
from bsf_robust.workflow.report import PAPER_TABLE_III

QUICK = True  # nothing here is slow; the switch is kept for the series

paper = paper_parameters()
print(STATE_NAMES)

# %% [markdown]
# The three temperature curves with the paper's parameters. The stage rates are normalised
# to 1 at 25 C (Table III's rate constants are rates at 25 C); the egg curve peaks far above
# the others, which is why the paper's optimum runs hot.

# %%
fig, ax = plt.subplots(figsize=(7, 3.5))
for name in ("stage", "energy", "egg"):
    curve = paper.curve(name)
    values = logan10(CURVE_GRID_C, curve.alpha, curve.k_L, curve.p, curve.T_let, curve.T_R,
                     curve.dT)
    ax.plot(CURVE_GRID_C, values / values.max(), label=f"{name} (peak "
            f"{CURVE_GRID_C[np.argmax(values)]:.1f} C)")
ax.set(xlabel="temperature (C)", ylabel="relative rate", title="Logan-10 curves, Eq. (1)")
ax.legend()
show(fig)

# %% [markdown]
# ## The benchmark
# The Simulator integrates one day of constant climate with a fixed-step Dormand-Prince
# method (12 steps a day, error below 1e-5 of each state's range).

# %%
sim = Simulator()
bench = sim.simulate(Schedule.benchmark(), paper)
print(bench.summary())
paper_bench = PAPER_TABLE_III["benchmark"]
print(f"paper: {paper_bench[2]} mg; model: {bench.egg_mass_mg_final:.1f} mg "
      f"({bench.egg_mass_mg_final / paper_bench[2] - 1:+.1%})")

# %% [markdown]
# The model lays 444 mg where the paper prints 447.6 mg: within 1 %, with the decisions
# the paper leaves open (SPEC section 2: mating pairs counted once in each sex, ageing from
# the energy reserve, stage rates normalised at 25 C).

# %%
assert abs(bench.egg_mass_mg_final / paper_bench[2] - 1) < 0.01

# %% [markdown]
# ## The paper's optimal control problem
# One value of temperature $T_k$ (15-40 C) and light $\tau_k$ (2-24 h) per day, chosen to
# minimise
#
# $$J = -S\, m_e(t_f) + \sum_k \left[-Q\, m_e(t_k) + R_{11} (T_k - 20)^2 + R_{22} \tau_k^2\right]$$
#
# with egg mass in grams, S = 1e5, Q = 1e4, R11 = R22 = 1: eggs early and at the end are
# worth a lot, heating away from 20 C and light cost a little. CasADi builds the problem,
# IPOPT solves it from two warm starts (the benchmark and a warm, dim climate).

# %%
result = optimize(paper.theta()[None, :], OCPSettings())
opt = sim.simulate(result.schedule, paper)
print(result.status, {k: round(v, 1) if isinstance(v, float) else v
                      for k, v in opt.summary().items()})
paper_opt = PAPER_TABLE_III["optimal control"]
print(f"egg mass: paper {paper_opt[2]} mg, here {opt.egg_mass_mg_final:.1f} mg; "
      f"gain over the benchmark {opt.egg_mass_mg_final / bench.egg_mass_mg_final - 1:.1%} "
      f"(paper {paper_opt[2] / paper_bench[2] - 1:.1%})")

# %%
show(plot_trajectories, {"benchmark": bench, "optimum": opt},
     title="benchmark against the paper's optimum (paper parameters)")
show(plot_schedules, {"benchmark": Schedule.benchmark(), "optimum": result.schedule})

# %% [markdown]
# **What the result says.** The optimum keeps the first two days at 25 C and 2 h of light,
# gives about 10 h of light while the flies mate, warms the cage to 34-36 C from day 3 to
# day 9 (the egg curve peaks at 36 C), dims the light as the eggs are laid and lets the cage
# fall to the ambient 20 C, which costs nothing, for the last four days, when there is little
# left to lay. It reaches 400 mg on day 6 instead of day 11. It lays about 30 % more than
# the benchmark, where the paper reports 13 % (506.5 mg at Sum T 370 C*d): that optimum is
# not reproduced here; from both warm starts IPOPT reaches schedules that lay more (docs/results.md,
# "Reproduction"; multiple shooting stops at a third, 546 mg). And 34-36 C lies above every
# temperature of the census data the parameters come from: the schedule rests on the printed
# curve's extrapolated upper limb.
# Notebook 02 asks what data can say about that limb, notebook 04 plans with its
# uncertainty.
#
# **Try next.** Simulate another feed (`sim.simulate(schedule, paper, Cage(feed="milk"))`),
# change the weights (`OCPSettings(weights=ObjectiveWeights(R11=0))`), or run the same from
# the command line: `bsf-robust simulate --temperature 30 --light 12 --days 14` and
# `bsf-robust optimize --out runs/nominal`.
