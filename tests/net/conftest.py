import numpy as np
import pytest

from ctbot.cli.procs import ChildProcess

ROBOT_SIM_READY = r"ctbot robot-sim listening on ([\d.]+):(\d+)"


@pytest.fixture
def patient_T_base():
    """Robot lying on the abdomen: base z (into the patient) along patient +y (posterior, LPS)."""
    c, s = np.cos(-np.pi / 2), np.sin(-np.pi / 2)
    T = np.array([[1, 0, 0, 12.0], [0, c, -s, -130.0], [0, s, c, 45.0], [0, 0, 0, 1.0]])
    return T


@pytest.fixture
def robot_sim(capfd):
    """``start(*flags) -> (ChildProcess, port)``: ``ctbot robot-sim --port 0`` as real processes, stopped after.

    The children's stderr goes to ``capfd`` (a test can look for a traceback).
    """
    kids: list[ChildProcess] = []

    def start(*flags):
        sim = ChildProcess(["robot-sim", "--port", "0", *flags], ROBOT_SIM_READY)
        kids.append(sim)
        return sim, int(sim.match.group(2))

    yield start
    for k in kids:
        k.stop()
