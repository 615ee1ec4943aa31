import numpy as np
import pytest


def random_rigid(rng, t_scale=100.0):
    """A random rigid transform (uniform rotation, translation ~ N(0, t_scale))."""
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = rng.normal(scale=t_scale, size=3)
    return T


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture
def rigid():
    """The :func:`random_rigid` helper, as a fixture (importlib import mode)."""
    return random_rigid
