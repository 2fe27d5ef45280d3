"""Shared fixtures and the tolerances of the whole suite, in one place."""

import pytest
import torch

#: Relative tolerance for physics compared against an independent model (float64).
PHYSICS_RTOL = 1e-9
#: Relative tolerance for an integrated trajectory against an independent integrator.
INTEGRATION_RTOL = 1e-8


@pytest.fixture
def rng():
    return torch.Generator().manual_seed(1234)


@pytest.fixture
def plant():
    from felnn import PumaPlant

    p = PumaPlant()
    yield p
    p.close()


def random_states(gen, n, q_scale=2.0, qd_scale=2.0, qdd_scale=5.0):
    q = (torch.rand(n, 3, generator=gen, dtype=torch.float64) * 2 - 1) * q_scale
    qd = torch.randn(n, 3, generator=gen, dtype=torch.float64) * qd_scale
    qdd = torch.randn(n, 3, generator=gen, dtype=torch.float64) * qdd_scale
    return q, qd, qdd


def rel_err(a, b):
    return ((a - b).abs().max() / b.abs().max()).item()
