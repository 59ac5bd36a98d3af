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
# # 03 Global sensitivity: which factors move the eggs
#
# **The question.** Of the 12 rate constants of Table III, which ones decide how many eggs a
# cage lays in 14 days, and when in the fortnight does each one matter? And over the climate
# instead of the parameters: temperature, light or feed?
#
# **The method.** Sobol indices (SALib): the first-order index $S_1$ of a factor is the
# share of the output's variance it explains alone, the total index $S_T$ the share it
# explains with all its interactions; $S_T - S_1$ large means interactions. Each factor is
# uniform on +-30 % of its paper value; Saltelli's sample needs $N (2k + 2)$ model runs for
# $k$ factors, all simulated in one batched, compiled CasADi call (10,000 cages in well under
# a second). The confidence intervals are SALib's bootstrap (seeded).

# %%
import numpy as np

from bsf_robust.inference.sensitivity import FactorSpace, run_sensitivity
from bsf_robust.model.parameters import paper_parameters
from bsf_robust.workflow.plots import plot_sensitivity_bars, plot_time_resolved, show

QUICK = True

paper = paper_parameters()
n = 256 if QUICK else 1024
result = run_sensitivity(FactorSpace.parameters(paper), paper, n=n, seed=0,
                         check_convergence=False)
res = result.indices["egg_mass_mg_final"]
print(f"{result.n_simulations} simulations in {result.seconds:.1f} s")
for j in np.argsort(-res["ST"])[:6]:
    print(f"{result.space.names[j]:>8}: S1 {res['S1'][j]:.3f}  ST {res['ST'][j]:.3f} "
          f"+- {res['ST_conf'][j]:.3f}")

# %%
show(plot_sensitivity_bars, result)

# %% [markdown]
# **Reading it.** Two factors carry most of the variance of the final egg mass, with almost
# no interaction ($S_1 \approx S_T$): the egg production rate $k_{ovi}$, which scales every
# egg alike, and $k_5$, the rate at which fertilised females stop laying and turn old (Eqs.
# 18-19), which decides for how long they lay. The fertilisation rate $k_4$ and the female
# ageing cost $\gamma_f$ follow far behind. The time-resolved indices show when each matters:
# the early egg mass depends on how fast flies mature, mate and are fertilised, the late one
# on how long the layers last.

# %%
show(plot_time_resolved, result)

# %% [markdown]
# ## Over the climate
# Parameters fixed at the paper's values, a constant temperature, light and feed drawn
# instead (feed as a category: four equal slices of a uniform factor).

# %%
climate = run_sensitivity(FactorSpace.climate(), paper, n=128 if QUICK else 512, seed=0,
                          check_convergence=False)
st = climate.indices["egg_mass_mg_final"]["ST"]
print(dict(zip(climate.space.names, st.round(3), strict=True)))
show(plot_sensitivity_bars, climate)

# %% [markdown]
# **What it says for planning.** Feed (Table II's factors differ up to 2.5-fold) and
# temperature dominate; light hardly changes the
# final egg mass (it changes when mating happens, so the optimum uses it early and dims it
# later, notebook 01). Note what these indices are not: they vary parameters over a box
# around the paper's values, not over what a census leaves uncertain. A factor with a large
# index that the data pin down (notebook 02) cannot change a plan; a factor with a small index
# here can, if it shifts where the optimum sits: the egg curve's upper limb, which the
# rate-constant box does not even contain. `bsf-robust sensitivity --space posterior` ranks the
# factors over a calibrated posterior instead.
#
# **Try next.** A factor space of your own (`--space my_space.toml`, with `[factors.NAME]`
# bounds), the Morris screening (`method="morris"`), or `check_convergence=True` to see how
# much the indices move from N to 2N.
