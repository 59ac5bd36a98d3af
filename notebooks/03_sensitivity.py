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
# # 03 Global sensitivity
#
# Which parameters drive the final egg mass? Sobol indices (SALib) of the 12 dynamic
# parameters, each uniform on +-30 % of its paper value, all samples in one batched
# simulation.

# %%
import numpy as np

from bsf_robust.parameters import paper_parameters
from bsf_robust.plots import plot_sensitivity_bars
from bsf_robust.sensitivity import FactorSpace, run_sensitivity

paper = paper_parameters()
result = run_sensitivity(FactorSpace.parameters(paper), paper, n=256, seed=0,
                         check_convergence=False)
res = result.indices["egg_mass_mg_final"]
for j in np.argsort(-res["ST"])[:5]:
    print(f"{result.space.names[j]:>8}: ST {res['ST'][j]:.3f} +- {res['ST_conf'][j]:.3f}")

# %%
plot_sensitivity_bars(result, "03_sobol.png")

# %% [markdown]
# Over the climate instead: temperature and feed matter, light hardly changes the final egg
# mass (it changes when eggs are laid).

# %%
climate = run_sensitivity(FactorSpace.climate(), paper, n=128, seed=0, check_convergence=False)
print(dict(zip(climate.space.names, climate.indices["egg_mass_mg_final"]["ST"].round(3),
               strict=True)))
