"""Registration: linear Plücker solvers, SE(3) refinement, matching, quality gate; one slice or jointly.

- :mod:`ctbot.registration.linear` -- the paper's 4-point and N-point linear solvers.
- :mod:`ctbot.registration.refine` -- Levenberg-Marquardt over SE(3), covariance, TRE, CRB.
- :mod:`ctbot.registration.match` -- guaranteed best assignment of spots to rods, ambiguity.
- :mod:`ctbot.registration.result` -- the result object, quality gate, the JSON of ``ctbot register``.
- :mod:`ctbot.registration.joint` -- one pose from several slices and fiducial sets (``--joint``).
- :mod:`ctbot.registration.api` -- :func:`register` (one result per scan), :func:`register_frames`, :func:`register_spots`, :func:`register_slice`.
"""

from ctbot.registration.api import load_spots_json, make_prior, register, register_frames, register_slice, register_spots
from ctbot.registration.result import QualityGate, RegistrationResult

__all__ = [
    "register",
    "register_frames",
    "register_spots",
    "register_slice",
    "make_prior",
    "load_spots_json",
    "QualityGate",
    "RegistrationResult",
]
