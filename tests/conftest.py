"""Shared fixtures with known answers (after qpsolvers' tests/problems.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import settings

import solvers

# The property tests draw the same examples on every run, so the suite passes or fails
# on the code alone; `make fuzz` is the place for fresh random cases at scale.
settings.register_profile("deterministic", derandomize=True)
settings.load_profile("deterministic")

QP_BACKENDS = [s for s in solvers.available_solvers() if s != "closed_form"]


@pytest.fixture(params=QP_BACKENDS)
def qp_solver(request: pytest.FixtureRequest) -> str:
    """Every installed QP back-end (a missing one is simply absent)."""
    return request.param


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture
def one_torch_thread():
    """One torch thread for the duration, restored afterwards (small batches run faster on
    one thread on a shared machine); used with ``pytest.mark.usefixtures``."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)
