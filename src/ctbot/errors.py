"""The exception hierarchy: one root, :class:`CtbotError`.

Every error that ctbot raises on purpose derives from :class:`CtbotError`, so a
server or the CLI can catch at its edge, report the message and keep running.
"""


class CtbotError(Exception):
    """Root of every ctbot error."""


class InputError(CtbotError, ValueError):
    """Bad input: a file, an array or a parameter that is not what was expected."""


class NotFoundError(InputError):
    """The thing asked for (a case, an instance, a plan) does not exist."""


class StateError(InputError):
    """A well-formed request that the current state does not allow (HTTP 409): no plan yet,
    the plan changed since it was shown, a phase that forbids it, a concurrent change."""


class DesignError(InputError):
    """A fiducial design file or object is invalid or degenerate."""


class DicomError(InputError):
    """A DICOM file cannot be read as a slice (not DICOM, no pixels, wrong kind...)."""


class RegistrationError(CtbotError):
    """A registration could not be computed or did not pass its quality gate."""


class DegenerateError(RegistrationError):
    """A set of correspondences cannot determine a pose (parallel rods, collinear spots)."""


class UnreachableError(CtbotError):
    """A target or guide pose lies outside the robot's workspace or limits."""


class RobotFault(CtbotError):
    """The robot (real or simulated) reported a fault, or the link failed."""
