"""Shared fixtures and the hypothesis profile."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import settings

from bsf_robust.parameters import paper_parameters

settings.register_profile("bsf", max_examples=25, deadline=None, derandomize=True)
settings.load_profile("bsf")

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def paper():
    return paper_parameters()
