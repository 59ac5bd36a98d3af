"""Parameter sets: paper values, TOML round trip, the shipped file, and bad TOML input."""

from __future__ import annotations

import numpy as np
import pytest

from bsf_robust.core.errors import InputError
from bsf_robust.model.equations import THETA_INDEX, THETA_NAMES
from bsf_robust.model.parameters import Cage, ParameterSet, paper_parameters
from tests.conftest import REPO

SHIPPED = REPO / "data" / "parameters" / "paper.toml"


def test_theta_carries_cage_and_feed(paper):
    theta = paper.theta(Cage(feed="milk", n_female_0=300, n_male_0=200))
    assert len(theta) == len(THETA_NAMES)
    assert theta[THETA_INDEX["k_fed2"]] == 4.06
    assert theta[THETA_INDEX["n_female_0"]] == 300 and theta[THETA_INDEX["n_male_0"]] == 200
    assert theta[THETA_INDEX["k3"]] == 1.84 and theta[THETA_INDEX["alpha_stage"]] == 2.3823


def test_toml_round_trip(tmp_path, paper):
    path = tmp_path / "p.toml"
    paper.save(path)
    loaded = ParameterSet.load(path)
    assert loaded == paper
    changed = paper.with_dynamic(k1=0.5, gamma_m=0.2)
    changed.save(path)
    assert ParameterSet.load(path).dynamic()["k1"] == 0.5


def test_shipped_file_is_the_paper_set_with_units_and_sources():
    import tomllib

    assert ParameterSet.load(SHIPPED) == paper_parameters()
    doc = tomllib.loads(SHIPPED.read_text())
    entries = [doc["stage_rates"], doc["energy"], doc["light"], *doc["logan"].values(),
               *doc["feeds"].values()]
    for group in entries:
        for entry in group.values():
            assert entry["unit"] and entry["source"] and "value" in entry


@pytest.mark.parametrize("edit, problem", [
    (lambda t: t.replace("[stage_rates.k1]\nvalue = 0.34", "[stage_rates.k1]\nvalue = 'x'"),
     "numeric"),
    (lambda t: t.replace("[stage_rates.k2]", "[stage_rates.k22]"), "unknown key"),
    (lambda t: t.replace("[feeds.milk.", "[feeds.cream."), "lacks milk"),
    (lambda t: t.replace("value = -0.9753", "value = -1.2"), "Logan-10"),
    (lambda t: t.replace("value = 0.34", "value = -0.34"), ">= 0"),
    (lambda t: t + "\n[broken\n", "not valid TOML"),
])
def test_bad_toml_names_the_problem(tmp_path, edit, problem):
    path = tmp_path / "bad.toml"
    path.write_text(edit(SHIPPED.read_text()))
    with pytest.raises(InputError, match=problem) as err:
        ParameterSet.load(path)
    assert str(path) in str(err.value)


def test_with_dynamic_rejects_unknown_names(paper):
    with pytest.raises(InputError, match="k9"):
        paper.with_dynamic(k9=1.0)


def test_cage_validation():
    with pytest.raises(InputError, match="unknown feed"):
        Cage(feed="soup")
    with pytest.raises(InputError, match="positive"):
        Cage(n_female_0=-1)
    assert np.isfinite(paper_parameters().theta(Cage(feed="none"))).all()
