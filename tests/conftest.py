"""Shared fixtures and the hypothesis profile."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import settings

from bsf_robust.model.parameters import paper_parameters

settings.register_profile("bsf", max_examples=25, deadline=None, derandomize=True)
settings.load_profile("bsf")

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / "data" / "synthetic" / "census.csv"


def pytest_collection_modifyitems(items):
    """Tests on the end-to-end run (and the notebooks, which plan on its posterior) are
    ``e2e``: ``make check`` leaves them, and the ``slow`` ones, to ``make test``.

    Under pytest-xdist's ``--dist loadgroup`` (the Makefile's two workers) they share one
    group, so the session's one end-to-end run is made once, and every other module is a
    group of its own, so its module fixtures (a calibration, say) are too."""
    for item in items:
        uses_run = "quick_run" in item.fixturenames
        if uses_run:
            item.add_marker(pytest.mark.e2e)
        item.add_marker(pytest.mark.xdist_group("end_to_end" if uses_run else
                                                item.module.__name__))


@pytest.fixture(scope="session")
def paper():
    return paper_parameters()


@pytest.fixture(scope="session")
def quick_run(tmp_path_factory):
    """The one end-to-end run, ``all --quick`` on the shipped census (shared by the pipeline
    and replanning tests)."""
    from bsf_robust.workflow.cli import main

    root = tmp_path_factory.mktemp("all")
    run, reports = root / "run", root / "reports"
    args = ["all", "--quick", "--quiet", "--data", str(DATA), "--out", str(run), "--reports",
            str(reports)]
    assert main(args) == 0
    return run, reports, args
