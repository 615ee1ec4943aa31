"""ctbot: CT-guided robotic needle placement.

The pipeline, one subpackage per step (imports point downward only):

- :mod:`ctbot.fiducial` -- fiducial designs (rods as Plücker lines).
- :mod:`ctbot.imaging` -- DICOM slices, the CT simulator, sub-pixel spot detection.
- :mod:`ctbot.registration` -- single-slice pose (linear Plücker solvers, refinement, matching).
- :mod:`ctbot.robot` -- kinematic model of the 5-DOF positioner and needle driver.
- :mod:`ctbot.net` -- OpenIGTLink, the BRP robot protocol, the robot simulator.
- :mod:`ctbot.cli` -- the ``ctbot`` command line.
"""

from ctbot.errors import CtbotError

__version__ = "0.1.0"
__all__ = ["CtbotError", "__version__"]
