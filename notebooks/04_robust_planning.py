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
# # 04 Robust planning
#
# ONE schedule for many parameter draws: expected value and CVaR of the egg-related loss,
# then an out-of-sample comparison with the benchmark on draws not used in the optimisation.
# Here the draws come from the prior (lognormal, sigma_log 0.3); `bsf-robust optimize
# --posterior` uses the calibrated posterior.

# %%
import numpy as np

from bsf_robust.control import OCPSettings, optimize
from bsf_robust.evaluate import NamedSchedule, evaluate
from bsf_robust.parameters import paper_parameters
from bsf_robust.posterior import ParameterDraws

paper = paper_parameters()
draws = ParameterDraws.from_prior(paper, 600, seed=3)
used = np.arange(30)
theta = draws.theta(paper, index=used)
mean = optimize(theta, OCPSettings(mode="mean"))
cvar = optimize(theta, OCPSettings(mode="cvar", alpha=0.1))
nominal = optimize(paper.theta()[None, :], OCPSettings())
for r in (nominal, mean, cvar):
    print(r.settings.mode, r.status, round(r.schedule.sum_temperature_cd),
          round(r.schedule.sum_light_h))

# %%
entries = [NamedSchedule("nominal", nominal.schedule, (), "nominal"),
           NamedSchedule("mean", mean.schedule, tuple(used), "mean"),
           NamedSchedule("cvar", cvar.schedule, tuple(used), "cvar")]
result = evaluate(entries, draws, paper, limit=300, seed=0, evpi_draws=3)
for name, s in result.stats.items():
    print(f"{name:>10}: mean {s.mean:6.1f} p05 {s.p05:6.1f} cvar05 {s.cvar05:6.1f} "
          f"P(beats benchmark) {s.prob_beats_benchmark:.2f}")
print(result.vss, result.evpi)

# %%
from bsf_robust.plots import plot_egg_distributions  # noqa: E402

plot_egg_distributions(result, "04_distributions.png")
