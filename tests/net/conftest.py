import numpy as np
import pytest


@pytest.fixture
def patient_T_base():
    """Robot lying on the abdomen: base z (into the patient) along patient +y (posterior, LPS)."""
    c, s = np.cos(-np.pi / 2), np.sin(-np.pi / 2)
    T = np.array([[1, 0, 0, 12.0], [0, c, -s, -130.0], [0, s, c, 45.0], [0, 0, 0, 1.0]])
    return T
