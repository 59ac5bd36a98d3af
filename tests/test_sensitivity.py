"""Sensitivity: SALib on the Ishigami function, index identities on the model, the CLI."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from SALib import ProblemSpec
from SALib.test_functions import Ishigami

from bsf_robust.core.errors import InputError
from bsf_robust.inference.sensitivity import SCALAR_OUTPUTS, FactorSpace, run_sensitivity
from bsf_robust.workflow.cli import main


def test_ishigami_known_indices(paper):
    def factory():
        return ProblemSpec({"names": ["x1", "x2", "x3"], "bounds": [[-np.pi, np.pi]] * 3})

    def evaluate(x):
        y = Ishigami.evaluate(x)
        return np.column_stack([y] * len(SCALAR_OUTPUTS)), np.column_stack([y, y])

    result = run_sensitivity(FactorSpace.climate(), paper, n=2048, seed=1,
                             problem_factory=factory, evaluate=evaluate)
    res = result.indices["egg_mass_mg_final"]
    # Analytic values for a = 7, b = 0.1 (Ishigami & Homma 1990).
    np.testing.assert_allclose(res["S1"], [0.3139, 0.4424, 0.0], atol=0.05)
    np.testing.assert_allclose(res["ST"], [0.5576, 0.4424, 0.2437], atol=0.05)


@pytest.fixture(scope="module")
def model_sobol(paper):
    return run_sensitivity(FactorSpace.parameters(paper), paper, n=512, seed=2)


def test_model_index_identities(model_sobol):
    for output in ("egg_mass_mg_final", "day_egg_mass_90pct", "females_alive_final"):
        res = model_sobol.indices[output]
        slack = res["S1_conf"] + res["ST_conf"] + 0.01
        assert np.all(res["ST"] >= res["S1"] - slack), output
        assert res["S1"].sum() <= 1 + np.sqrt((res["S1_conf"] ** 2).sum()) + 0.02, output
        assert np.all(res["ST"] >= -0.01) and np.all(res["ST"] <= 1.1)
    # Sum T and Sum tau do not depend on parameters at all: detected as constant outputs
    # (their indices are not estimated), and only those.
    assert model_sobol.constant_outputs == ("sum_light_h", "sum_temperature_cd")
    assert model_sobol.convergence["egg_mass_mg_final"] < 0.05
    assert model_sobol.time_resolved["ST"].shape == (14, 12)


def test_factors_that_do_not_enter_get_zero(paper):
    result = run_sensitivity(FactorSpace.climate(), paper, n=256, seed=3,
                             check_convergence=False)
    names = list(result.space.names)
    light = result.indices["sum_light_h"]["ST"]
    assert light[names.index("light_h")] == pytest.approx(1.0, abs=0.05)
    assert abs(light[names.index("temperature_c")]) < 0.05
    assert abs(light[names.index("feed")]) < 0.05
    temp = result.indices["sum_temperature_cd"]["ST"]
    assert temp[names.index("temperature_c")] == pytest.approx(1.0, abs=0.05)
    # Final egg mass depends on temperature and feed; light (saturating r_L) barely moves it
    # within 14 days, though it enters: its index is small but not zero.
    eggs = result.indices["egg_mass_mg_final"]["ST"]
    assert eggs[names.index("temperature_c")] > 0.1 and eggs[names.index("feed")] > 0.1
    assert 0 < eggs[names.index("light_h")] < 0.05


def test_morris_screening(paper):
    result = run_sensitivity(FactorSpace.climate(), paper, method="morris", n=20, seed=4)
    names = list(result.space.names)
    mu = result.indices["sum_light_h"]["mu_star"]
    assert mu[names.index("temperature_c")] == 0 and mu[names.index("light_h")] > 0


def test_factor_space_toml(tmp_path, paper):
    path = tmp_path / "space.toml"
    path.write_text("[factors.k_ovi]\nlower = 0.5\nupper = 1.0\n[factors.temperature_c]\n"
                    "lower = 20\nupper = 30\n[baseline]\nfeed = 'milk'\ndays = 10\n")
    space = FactorSpace.load(path)
    assert space.names == ("k_ovi", "temperature_c") and space.n_days == 10
    path.write_text("[factors.k99]\nlower = 0\nupper = 1\n")
    with pytest.raises(InputError, match="unknown factor"):
        FactorSpace.load(path)
    path.write_text("[factors.k1]\nlower = 1\n")
    with pytest.raises(InputError, match="numeric lower and upper"):
        FactorSpace.load(path)


def test_sensitivity_cli(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["sensitivity", "--method", "sobol", "--n", "128", "--out", str(out),
                 "--no-convergence"]) == 0
    with open(out / "sobol.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert list(rows[0]) == ["output", "parameter", "S1", "S1_conf", "ST", "ST_conf"]
    assert {r["output"] for r in rows} >= {"egg_mass_mg_final"}
    assert (out / "sobol_indices.png").exists() and (out / "time_resolved.png").exists()
    assert main(["sensitivity", "--n", "100", "--out", str(tmp_path / "bad")]) == 2
    assert "power of 2" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()


def test_nearly_constant_output_is_still_analysed(paper):
    """The constant-output shortcut takes only exactly constant outputs: Ishigami scaled
    down by 1e-9 still gives its analytic indices."""
    def factory():
        return ProblemSpec({"names": ["x1", "x2", "x3"], "bounds": [[-np.pi, np.pi]] * 3})

    def evaluate(x):
        y = 1e-9 * Ishigami.evaluate(x)
        return np.column_stack([y] * len(SCALAR_OUTPUTS)), np.column_stack([y, y])

    result = run_sensitivity(FactorSpace.climate(), paper, n=1024, seed=1,
                             problem_factory=factory, evaluate=evaluate,
                             check_convergence=False)
    assert result.constant_outputs == ()
    np.testing.assert_allclose(result.indices["sum_light_h"]["ST"], [0.5576, 0.4424, 0.2437],
                               atol=0.06)


def test_same_seed_gives_byte_identical_indices(tmp_path):
    """SALib seeds the Sobol bootstrap only for a truthy seed: seed 0 must still repeat."""
    outs = [tmp_path / name for name in ("a", "b", "c")]
    for out, seed in zip(outs, ("0", "0", "1"), strict=True):
        assert main(["sensitivity", "--n", "64", "--seed", seed, "--no-convergence", "--quiet",
                     "--out", str(out)]) == 0
    first, second, other = ((out / "sobol.csv").read_bytes() for out in outs)
    assert first == second
    assert first != other
