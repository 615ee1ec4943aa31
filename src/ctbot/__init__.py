"""ctbot: CT-guided robotic needle placement.

The pipeline, one subpackage per step (imports point downward only):

- :mod:`ctbot.fiducial` -- fiducial designs (rods as Plücker lines).
- :mod:`ctbot.imaging` -- DICOM slices, the CT simulator, sub-pixel spot detection.
- :mod:`ctbot.registration` -- single-slice pose (linear Plücker solvers, refinement, matching).
- :mod:`ctbot.robot` -- kinematic model of the 5-DOF positioner and needle driver.
- :mod:`ctbot.planning` -- trajectories, point-and-click displacement, control scans, 3D Slicer files.
- :mod:`ctbot.workflow` -- the intervention's state machine, the durable case store and audit log.
- :mod:`ctbot.net` -- OpenIGTLink, the BRP robot protocol, the robot simulator, the DICOM SCP.
- :mod:`ctbot.web` -- the navigation server's API and GUI.
- :mod:`ctbot.cli` -- the ``ctbot`` command line.

``ctbot.register`` is :func:`ctbot.registration.register` (imported on first use):

>>> import ctbot
>>> from ctbot.imaging.simulate import simulate_slice
>>> ct, truth = simulate_slice(seed=3)            # the default fiducial, 512 x 512
>>> result = ctbot.register(ct)
>>> result.status, result.n_rods
('ok', 6)
"""

from ctbot.errors import CtbotError

__version__ = "0.1.0"
__all__ = ["CtbotError", "register", "__version__"]


def __getattr__(name: str):
    if name == "register":
        from ctbot.registration import register

        return register
    raise AttributeError(f"module 'ctbot' has no attribute {name!r}")
