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
# # 02 Bayesian calibration
#
# Census data (daily live counts and cumulative egg mass) calibrate the 12 rate constants,
# the upper limbs of the egg and energy temperature curves and one fecundity effect per cage
# with PyMC's NUTS. The likelihood runs the model for each experiment; its gradient is
# CasADi's exact adjoint. Quick settings here (2 chains x 60 draws); the command
# `bsf-robust calibrate` uses 4 x 1000.

# %%
import arviz as az

from bsf_robust.calibrate import CalibrationSettings, calibrate
from bsf_robust.data import CensusData
from bsf_robust.parameters import paper_parameters

census = CensusData.load("../data/synthetic/census.csv")
small = CensusData(census.experiments[:3], census.provenance, census.source)
print([e.name for e in small])

# %%
settings = CalibrationSettings(draws=60, tune=60, chains=2, cores=2, seed=1)
idata, diagnostics, summary, model = calibrate(small, settings, paper_parameters(),
                                               progressbar=False)
print(diagnostics)
summary[["mean", "sd", "ess_bulk", "r_hat"]]

# %% [markdown]
# Posterior draws are an ArviZ InferenceData (posterior, posterior_predictive,
# observed_data, sample_stats).

# %%
print(idata.groups())
axes = az.plot_forest(idata, var_names=["k_ovi", "k5", "gamma_f", "gamma_m"], combined=True)
axes[0].figure.savefig("02_forest.png")
