import numpy as np
import pytest

from calib import bench


def ring_poses() -> np.ndarray:
    """24 well spread poses (four inclination rings, as the default calibration set)."""
    return np.array(
        [
            ((r * 90 + k * 60) % 360, inc, (k * 60 + r * 30) % 360)
            for r, inc in enumerate((-60, -20, 20, 60))
            for k in range(6)
        ],
        dtype=float,
    )


@pytest.fixture
def poses() -> np.ndarray:
    return ring_poses()


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20140325)


@pytest.fixture
def validation() -> np.ndarray:
    return bench.random_poses(np.random.default_rng(99), 500)
