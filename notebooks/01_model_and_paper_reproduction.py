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
# The adult black soldier fly model of Kobelski et al. lives in one CasADi function
# (`bsf_robust.model.build_rhs`). Here we simulate the paper's benchmark (25 C, 16 h light,
# water, 500 pupae per sex), check it against the paper's Table III, and solve the paper's
# nominal optimal control problem.

# %%
from bsf_robust.control import OCPSettings, optimize
from bsf_robust.model import STATE_NAMES
from bsf_robust.parameters import paper_parameters
from bsf_robust.schedule import Schedule
from bsf_robust.simulate import Simulator

paper = paper_parameters()
sim = Simulator()
bench = sim.simulate(Schedule.benchmark(), paper)
print(STATE_NAMES)
print(bench.summary())

# %% [markdown]
# The paper prints 447.6 mg after 14 days; with the decisions of SPEC section 2 the model gives
# 444.4 mg (within 1 %).

# %%
assert abs(bench.egg_mass_mg_final / 447.6 - 1) < 0.01

# %% [markdown]
# ## The paper's OCP
# Daily temperature and light, objective `-S m_e(t_f) + sum_k [-Q m_e(t_k) + R11 (T_k - 20)^2
# + R22 tau_k^2]` with egg mass in grams.

# %%
result = optimize(paper.theta()[None, :], OCPSettings())
opt = sim.simulate(result.schedule, paper)
print(result.status, opt.summary())

# %%
from bsf_robust.plots import plot_trajectories  # noqa: E402

plot_trajectories({"benchmark": bench, "optimum": opt}, "01_benchmark_vs_optimum.png")
