"""Decision quality in a world with a known truth (issue 12): calibrate on a census of the
world, plan, and judge the plans on new cages of the WORLD (not of the posterior).

A world whose egg and energy curves fall off lower than the paper's, census only up to 32 C:
the paper's nominal plan (34-36 C for a week) collapses there; the CVaR plan from the
calibrated posterior hedges: it stays within 10 % of the benchmark in mean and p05 (the
benchmark is close to the best plan in that world), beats the nominal plan by at least 35 %,
and the tool's own 5-95 % predictive band for it holds the world's mean. The paper's world
(the robust plan >= 1.13 x the benchmark on >= 90 % of new cages) is measured by
benchmarks/decision_quality.py with the same judge (bsf_robust.workflow.worlds).
"""

from __future__ import annotations

import numpy as np
import pytest

from bsf_robust.inference.priors import CalibrationSettings
from bsf_robust.workflow.worlds import calibrate_plan_and_judge, low_limbs_world

pytestmark = pytest.mark.e2e  # a calibration and four plans in a world of its own


@pytest.fixture(scope="module")
def low_limbs():
    return calibrate_plan_and_judge(low_limbs_world(), 41, CalibrationSettings(
        draws=100, tune=100, chains=2, seed=3))


@pytest.mark.long
def test_cvar_plan_hedges_where_the_data_stop(low_limbs):
    f = low_limbs["finals"]
    bench, nominal, robust = f["benchmark"], f["nominal"], f["cvar"]
    assert robust.mean() >= 0.9 * bench.mean()
    assert np.percentile(robust, 5) >= 0.9 * np.percentile(bench, 5)
    assert robust.mean() >= 1.35 * nominal.mean()
    low, high = low_limbs["band"]
    assert low <= robust.mean() <= high
