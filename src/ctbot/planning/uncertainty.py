"""Error prediction shared by planning, point-and-click displacement and the control scan.

Parametrisation of the registration uncertainty (the same as
``ctbot.registration``'s ``pose_covariance``): a 6x6 covariance ``C`` of the left
perturbation ``ξ = (ω, v)`` (rad, mm) of ``patient_T_fid`` in the **patient** frame,
``patient_T_fid_est = Exp(ξ) patient_T_fid_true``. A point the robot is sent to through
the estimated pose lands, in the true patient frame, at
``p_true = patient_T_fid_true fid_T_patient_est p = Exp(-ξ) p ≈ p - (ω × p + v)``,
so its error covariance is ``J C Jᵀ`` with ``J = [-[p]×, I]`` (3x6) — exactly the
target registration error of :func:`ctbot.registration.refine.point_covariance` at
``p``. A *displacement* ``Δ`` between two points mapped through the same estimate loses
the translation part: its covariance is ``[Δ]× C_ωω [Δ]×ᵀ``.

A 3-D error ``e ~ N(0, Σ)`` has ``|e|² = Σ λ_i z_i²`` (λ the eigenvalues of Σ, z
standard normal): a generalised chi-square. :func:`radial_quantile` gives its
quantile, the "within X mm with 95 % probability" bound
the radiologist sees.

Examples
--------
>>> import numpy as np
>>> round(radial_quantile(np.eye(3), 0.95), 2)   # sqrt(chi2_3(0.95)) = 2.796
2.8
>>> round(radial_quantile(np.diag([1.0, 0.0, 0.0]), 0.95), 3)   # 1-D: 1.96
1.96
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ctbot.stats import radial_quantile
from ctbot.transforms import check_point, skew
from ctbot.errors import InputError

__all__ = [
    "RobotAccuracy",
    "ErrorPrediction",
    "registration_point_cov",
    "registration_displacement_cov",
    "robot_cov",
    "radial_quantile",
    "predict_error",
    "check_pose_cov",
]

log = logging.getLogger(__name__)


def check_pose_cov(pose_cov, name: str = "pose_cov") -> np.ndarray:
    """Validate a 6x6 pose covariance (symmetric, finite, positive semi-definite).

    Parameters
    ----------
    pose_cov : array_like, shape (6, 6)
        Left perturbation (ω rad, v mm) of a pose, patient frame: rad², rad·mm, mm².
    name : str
        The covariance's name in messages.

    Returns
    -------
    ndarray, shape (6, 6)
        Symmetrised.

    Raises
    ------
    InputError
        Wrong shape, non-finite, asymmetric or not positive semi-definite.

    Examples
    --------
    >>> check_pose_cov(np.eye(6)).shape
    (6, 6)
    >>> check_pose_cov(-np.eye(6))
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `pose_cov` must be positive semi-definite
    """
    C = np.asarray(pose_cov, float)
    if C.shape != (6, 6):
        raise InputError(f"`{name}` must have shape (6, 6) (left perturbation (ω rad, v mm), patient frame), got {C.shape}")
    if not np.all(np.isfinite(C)):
        raise InputError(f"`{name}` must be finite (a failed registration has no covariance)")
    if np.abs(C - C.T).max() > 1e-9 * max(1.0, np.abs(C).max()):
        raise InputError(f"`{name}` must be symmetric")
    C = (C + C.T) / 2
    if np.linalg.eigvalsh(C).min() < -1e-9 * max(1.0, np.abs(C).max()):
        raise InputError(f"`{name}` must be positive semi-definite")
    return C


def registration_point_cov(pose_cov, p_patient) -> np.ndarray:
    """Covariance (3x3, mm², patient frame) of where a point sent through the registration lands.

    Parameters
    ----------
    pose_cov : array_like, shape (6, 6)
        Covariance of ξ = (ω rad, v mm), left perturbation of ``patient_T_fid``, patient frame.
    p_patient : array_like, shape (3,)
        The point, mm, patient frame.

    Examples
    --------
    >>> C = np.diag([0, 0, 0, 0.01, 0.01, 0.01])    # 0.1 mm per axis, no rotation
    >>> registration_point_cov(C, [10.0, 0, 0]).diagonal().round(4).tolist()
    [0.01, 0.01, 0.01]
    """
    from ctbot.registration.refine import point_covariance  # the one propagation of a pose covariance to points

    return point_covariance(check_pose_cov(pose_cov), np.eye(4), _vec3(p_patient, "p_patient")[None])[0]


def registration_displacement_cov(pose_cov, delta_patient) -> np.ndarray:
    """Covariance (3x3, mm², patient frame) of a relative displacement mapped through the registration.

    Only the rotation part of the pose error matters: ``δΔ = -ω × Δ``.

    Parameters
    ----------
    pose_cov : array_like, shape (6, 6)
        Registration covariance, left perturbation (ω rad, v mm), patient frame.
    delta_patient : array_like, shape (3,)
        The displacement, mm, patient frame.

    Returns
    -------
    ndarray, shape (3, 3)
        mm².

    Examples
    --------
    A pure translation error does not move a relative displacement; a rotation error
    about z moves a displacement along x sideways, in y only:

    >>> registration_displacement_cov(np.diag([0, 0, 0, 1.0, 1, 1]), [10.0, 0, 0]).tolist() == np.zeros((3, 3)).tolist()
    True
    >>> np.diag(registration_displacement_cov(np.diag([0, 0, 1e-4, 0, 0, 0]), [10.0, 0, 0])).round(6).tolist()
    [0.0, 0.01, 0.0]
    """
    C = check_pose_cov(pose_cov)
    d = _vec3(delta_patient, "delta_patient")
    S = skew(d)
    return S @ C[:3, :3] @ S.T


@dataclass(frozen=True)
class RobotAccuracy:
    """How well the robot puts the needle where it is told (1σ), configurable.

    Attributes
    ----------
    position_sigma_mm : float
        Per-axis position error of the guide exit point (absolute positioning:
        calibration, backlash, compliance), mm.
    angle_sigma_deg : float
        Error of the guide direction, per lateral axis, degrees; its effect at the tip
        grows with the insertion depth (lever arm).
    depth_sigma_mm : float
        Error of the insertion depth along the needle (driver, needle compression), mm.
    relative_sigma_mm : float
        Per-axis error of a *relative* displacement (paper §5: the calibration error is
        constant and cancels in a relative move; what remains is repeatability), mm.

    Examples
    --------
    >>> acc = RobotAccuracy.from_dict({"position_sigma_mm": 0.5})
    >>> RobotAccuracy.from_dict(acc.to_dict()) == acc, acc.depth_sigma_mm
    (True, 0.3)
    >>> RobotAccuracy(depth_sigma_mm=-1.0)
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: RobotAccuracy.depth_sigma_mm must be a finite number >= 0, got -1.0
    """

    position_sigma_mm: float = 0.3
    angle_sigma_deg: float = 0.2
    depth_sigma_mm: float = 0.3
    relative_sigma_mm: float = 0.1

    def __post_init__(self) -> None:
        for k in ("position_sigma_mm", "angle_sigma_deg", "depth_sigma_mm", "relative_sigma_mm"):
            v = getattr(self, k)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise InputError(f"RobotAccuracy.{k} must be a finite number >= 0, got {v!r}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "RobotAccuracy":
        if d is None:
            return cls()
        if not isinstance(d, dict):
            raise InputError(f"robot accuracy must be a mapping, got {type(d).__name__}")
        unknown = sorted(set(d) - set(cls.__dataclass_fields__))
        if unknown:
            raise InputError(f"robot accuracy: unknown keys {unknown}; expected {sorted(cls.__dataclass_fields__)}")
        return cls(**{k: float(v) for k, v in d.items()})

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def robot_cov(accuracy: RobotAccuracy, direction, depth_mm: float) -> np.ndarray:
    """Covariance (3x3, mm²) of the tip error due to the robot, in the frame of ``direction``.

    ``σ_pos² I + (depth σ_angle)² (I - d dᵀ) + σ_depth² d dᵀ``; rotation-invariant in form,
    so pass ``direction`` in the frame you want the result in.

    Parameters
    ----------
    accuracy : RobotAccuracy
        The robot's error terms.
    direction : array_like, shape (3,)
        Needle direction (normalised here), in the frame wanted for the result.
    depth_mm : float
        Insertion depth (the lever arm of the angle error), mm, >= 0.

    Returns
    -------
    ndarray, shape (3, 3)
        mm².

    Examples
    --------
    >>> acc = RobotAccuracy(position_sigma_mm=0.0, angle_sigma_deg=1.0, depth_sigma_mm=0.2)
    >>> C = robot_cov(acc, [0, 0, 1.0], 100.0)
    >>> bool(np.isclose(C[0, 0], np.radians(1.0) ** 2 * 100.0 ** 2)), round(float(C[2, 2]), 6)
    (True, 0.04)
    """
    d = _unit(direction, "direction")
    if not (math.isfinite(depth_mm) and depth_mm >= 0):
        raise InputError(f"`depth_mm` must be a finite number >= 0, got {depth_mm!r}")
    P = np.outer(d, d)
    a = math.radians(accuracy.angle_sigma_deg) * depth_mm
    return accuracy.position_sigma_mm**2 * np.eye(3) + a**2 * (np.eye(3) - P) + accuracy.depth_sigma_mm**2 * P


@dataclass(frozen=True)
class ErrorPrediction:
    """Predicted error at a point along a needle direction (patient frame, mm).

    Attributes
    ----------
    cov_patient : ndarray, shape (3, 3)
        Total covariance, mm², patient frame.
    cov_registration, cov_robot : ndarray, shape (3, 3)
        The two contributions (their sum is ``cov_patient``).
    rms_mm : float
        ``sqrt(trace Σ)``: RMS 3-D error.
    lateral_rms_mm : float
        RMS error perpendicular to the needle.
    depth_sigma_mm : float
        1σ error along the needle.
    bound_mm : float
        Radius containing the error with probability ``prob``.
    prob : float
        The probability of ``bound_mm``.
    angle_rms_deg : float
        RMS angle between the planned and the achieved needle direction (NaN if unknown).

    Examples
    --------
    >>> e = predict_error(np.diag([0.04, 0.04, 0.0]), np.diag([0.0, 0.0, 0.09]), [0, 0, 1.0])
    >>> d = e.to_dict()
    >>> d["rms_mm"], d["lateral_rms_mm"], d["depth_sigma_mm"], d["angle_rms_deg"]
    (0.4123, 0.2828, 0.3, None)
    """

    cov_patient: np.ndarray
    cov_registration: np.ndarray
    cov_robot: np.ndarray
    rms_mm: float
    lateral_rms_mm: float
    depth_sigma_mm: float
    bound_mm: float
    prob: float
    angle_rms_deg: float = float("nan")

    def to_dict(self) -> dict:
        r = lambda x: None if not math.isfinite(x) else round(float(x), 4)  # noqa: E731
        return {
            "rms_mm": r(self.rms_mm),
            "lateral_rms_mm": r(self.lateral_rms_mm),
            "depth_sigma_mm": r(self.depth_sigma_mm),
            "bound_mm": r(self.bound_mm),
            "bound_probability": self.prob,
            "angle_rms_deg": r(self.angle_rms_deg),
            "registration_rms_mm": r(math.sqrt(max(0.0, float(np.trace(self.cov_registration))))),
            "robot_rms_mm": r(math.sqrt(max(0.0, float(np.trace(self.cov_robot))))),
            "cov_patient_mm2": [[round(float(v), 6) for v in row] for row in self.cov_patient],
        }


def predict_error(cov_registration, cov_robot, direction_patient, *, prob: float = 0.95,
                  angle_var_rad2: float = float("nan")) -> ErrorPrediction:
    """Combine the contributions (3x3 each, patient frame) into an :class:`ErrorPrediction`.

    Parameters
    ----------
    cov_registration, cov_robot : array_like, shape (3, 3)
        Registration and robot covariances at the target, mm², patient frame.
    direction_patient : array_like, shape (3,)
        Needle direction, patient (normalised here).
    prob : float
        Probability of the reported radius ``bound_mm``.
    angle_var_rad2 : float
        Variance of the needle direction's angle, rad² (NaN if unknown).

    Returns
    -------
    ErrorPrediction

    Raises
    ------
    InputError
        A covariance not a finite (3, 3) matrix, or a zero direction.

    Examples
    --------
    Lateral and depth parts add up to the total:

    >>> e = predict_error(np.diag([0.04, 0.01, 0.02]), 0.01 * np.eye(3), [0, 0, 1.0], angle_var_rad2=1e-6)
    >>> bool(np.isclose(e.lateral_rms_mm ** 2 + e.depth_sigma_mm ** 2, e.rms_mm ** 2)), round(e.angle_rms_deg, 4)
    (True, 0.0573)
    """
    Cr = np.asarray(cov_registration, float)
    Cb = np.asarray(cov_robot, float)
    for name, M in (("cov_registration", Cr), ("cov_robot", Cb)):
        if M.shape != (3, 3) or not np.all(np.isfinite(M)):
            raise InputError(f"`{name}` must be a finite (3, 3) matrix, got shape {M.shape}")
    d = _unit(direction_patient, "direction_patient")
    C = Cr + Cb
    P = np.outer(d, d)
    lat = float(np.trace((np.eye(3) - P) @ C))
    dep = float(d @ C @ d)
    return ErrorPrediction(C, Cr, Cb, math.sqrt(max(0.0, float(np.trace(C)))), math.sqrt(max(0.0, lat)),
                           math.sqrt(max(0.0, dep)), radial_quantile(C, prob), prob,
                           math.degrees(math.sqrt(angle_var_rad2)) if math.isfinite(angle_var_rad2) else float("nan"))


def _vec3(v, name: str) -> np.ndarray:
    return check_point(v, f"`{name}`")


def _unit(v, name: str) -> np.ndarray:
    a = _vec3(v, name)
    n = np.linalg.norm(a)
    if n < 1e-9:
        raise InputError(f"`{name}` must be a non-zero vector")
    return a / n
