"""Shared fixtures with known answers (after qpsolvers' tests/problems.py)."""

from __future__ import annotations

import numpy as np
import pytest

import solvers

QP_BACKENDS = [s for s in solvers.available_solvers() if s != "closed_form"]


@pytest.fixture(params=QP_BACKENDS)
def qp_solver(request: pytest.FixtureRequest) -> str:
    """Every installed QP back-end (a missing one is simply absent)."""
    return request.param


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
