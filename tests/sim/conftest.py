"""Shared fixtures for the simulator tests: small images keep them fast."""
import numpy as np
import pytest

from export.sim.camera import default_K

W, H = 160, 120


@pytest.fixture(scope="session")
def small_K() -> np.ndarray:
    return default_K(W, H)


@pytest.fixture(scope="session")
def duck_obj():
    from export.sim.objects import duck

    return duck()
