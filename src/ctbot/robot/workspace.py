"""Workspace queries: is a guide pose reachable, the cone of directions at an entry point,
the nearest reachable pose to an unreachable one.

All in the ``base`` frame, mm; directions are unit vectors pointing into the patient.

Examples
--------
>>> g = builtin_geometry()
>>> r = reachable(g, [0, 0, -5.0], [0, 0, 1.0])
>>> bool(r), r.reason
(True, None)
>>> cone = direction_cone(g, [0, 0, -5.0])
>>> bool(cone), cone.half_angle_deg >= 35
(True, True)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ctbot.errors import UnreachableError
from ctbot.robot.geometry import RobotGeometry, builtin_geometry
from ctbot.robot.kinematics import CHOSEN_SIGNS, _as_line, _evaluate, home_joints, ik_batch, fk

__all__ = ["insertion_depth_ok", "insertion_depth_problem", "target_deviation", "Reachability", "DirectionCone", "NearestPose", "reachable", "direction_cone", "nearest_reachable",
           "builtin_geometry"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Reachability:
    """Outcome of :func:`reachable`; falsy when the pose cannot be reached.

    Attributes
    ----------
    ok : bool
        The pose is reachable.
    reason : str or None
        The first violated limit, a sentence; None when ok.
    q : ndarray, shape (5,), or None
        Joints (rad x4, mm) when ok.

    Examples
    --------
    >>> from ctbot.robot.kinematics import ik
    >>> g = builtin_geometry()
    >>> r = reachable(g, [5.0, -3.0, -5.0], [0.1, 0.05, 1.0])
    >>> bool(r), r.reason, bool(np.allclose(r.q, ik(g, [5.0, -3.0, -5.0], [0.1, 0.05, 1.0])))
    (True, None, True)
    >>> bool(Reachability(False, "out of reach", None))
    False
    """

    ok: bool
    reason: str | None  #: the first violated limit, a sentence; None when ok
    q: np.ndarray | None  #: (5,) joints when ok

    def __bool__(self) -> bool:
        return self.ok


def insertion_depth_ok(geom: RobotGeometry, depth) -> np.ndarray:
    """Whether insertion depths (mm from the guide exit to the target) are within the driver's stroke.

    The one rule for the planner and the robot: ``min <= depth <= max`` of
    ``needle_driver.depth_mm`` in the geometry file.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry (its needle driver's ``depth_range``).
    depth : float or array_like
        Insertion depths, mm.

    Returns
    -------
    ndarray of bool, shape like ``depth``
        False also for NaN or infinite depths.

    Examples
    --------
    >>> g = builtin_geometry()
    >>> insertion_depth_ok(g, [-1.0, 50.0, 1e4, float("nan")]).tolist()
    [False, True, False, False]
    """
    lo, hi = geom.needle.depth_range
    d = np.asarray(depth, float)
    return np.isfinite(d) & (d >= lo) & (d <= hi)


def insertion_depth_problem(geom: RobotGeometry, depth: float) -> str | None:
    """Why an insertion depth cannot be done (a sentence), or None; see :func:`insertion_depth_ok`.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    depth : float
        Insertion depth, mm (negative: the target is above the guide exit plane).

    Returns
    -------
    str or None

    Examples
    --------
    >>> g = builtin_geometry()
    >>> insertion_depth_problem(g, 50.0) is None
    True
    >>> insertion_depth_problem(g, -3.0)  # doctest: +ELLIPSIS
    'the target lies 3.0 mm above the guide exit plane (z = ... mm in base): it cannot be reached by insertion'
    """
    if bool(insertion_depth_ok(geom, depth)):
        return None
    lo, hi = geom.needle.depth_range
    if depth < 0:
        return (f"the target lies {-depth:.1f} mm above the guide exit plane (z = {geom.guide_exit_z:.1f} mm in "
                "base): it cannot be reached by insertion")
    return f"insertion depth {depth:.1f} mm is outside the needle driver's stroke [{lo:.0f}, {hi:.0f}] mm"


def target_deviation(geom: RobotGeometry, planned_T, reached_T) -> tuple[float, float, str | None]:
    """How far a target as the robot will reach it lies from the plan, and whether that is too far.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry (its ``target_tolerance_mm`` and ``_deg``).
    planned_T, reached_T : array_like, shape (4, 4)
        Target poses in one frame: origin at the needle tip's goal (mm), z along the needle.

    Returns
    -------
    (distance_mm, angle_deg, problem)
        ``problem`` is None within ``geom.target_tolerance_mm`` / ``_deg``, else a sentence.

    Examples
    --------
    >>> T = np.eye(4); U = T.copy(); U[0, 3] = 0.7
    >>> target_deviation(builtin_geometry(), T, T)
    (0.0, 0.0, None)
    >>> target_deviation(builtin_geometry(), T, U)[2]
    'the robot would reach the target only within 0.70 mm and 0.00 deg of the plan (limits 0.5 mm, 0.5 deg)'
    """
    P, R = np.asarray(planned_T, float), np.asarray(reached_T, float)
    dist = float(np.linalg.norm(R[:3, 3] - P[:3, 3]))
    c = float(np.clip(R[:3, 2] @ P[:3, 2] / (np.linalg.norm(R[:3, 2]) * np.linalg.norm(P[:3, 2])), -1.0, 1.0))
    ang = math.degrees(math.acos(c))
    if dist <= geom.target_tolerance_mm and ang <= geom.target_tolerance_deg:
        return dist, ang, None
    return dist, ang, (f"the robot would reach the target only within {dist:.2f} mm and {ang:.2f} deg of the plan "
                       f"(limits {geom.target_tolerance_mm:g} mm, {geom.target_tolerance_deg:g} deg)")


def reachable(geom: RobotGeometry, entry_base, direction_base) -> Reachability:
    """Whether the guide can be placed with its exit at ``entry_base`` along ``direction_base``.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    entry_base : array_like, shape (3,)
        Guide exit point, ``base``, mm.
    direction_base : array_like, shape (3,)
        Needle direction (normalised here).

    Returns
    -------
    Reachability
        Truthy with the joints when reachable; falsy with the first violated limit.

    Examples
    --------
    >>> g = builtin_geometry()
    >>> r = reachable(g, [0, 0, -5.0], [1.0, 0, 1.0])
    >>> bool(r), r.reason
    (False, 'direction is tilted 45.0 deg from the base normal; the guide joints allow at most 40.0 deg')
    >>> reachable(g, [0, 0, -5.0], [0, 0, 1.0]).q.shape
    (5,)
    """
    res = ik_batch(geom, entry_base, direction_base)
    return Reachability(bool(res.ok[0]), res.reasons[0], res.q[0] if res.ok[0] else None)


@dataclass(frozen=True)
class DirectionCone:
    """Reachable directions at one entry point, as a maximum tilt per azimuth.

    A direction ``d`` of tilt ``acos(d_z)`` and azimuth ``atan2(d_y, d_x)`` is reachable
    (to the sampling resolution) when its tilt does not exceed the cone's boundary at
    that azimuth; every tilt below the boundary is reachable too.

    Attributes
    ----------
    entry : ndarray, shape (3,)
        The entry point, base, mm.
    azimuth : ndarray, shape (K,)
        Azimuths sampled, rad, in [0, 2 pi).
    max_tilt : ndarray, shape (K,)
        Boundary tilt per azimuth, rad; NaN when the base normal itself is not reachable.
    resolution : float
        Tilt sampling step, rad.
    reason : str or None
        Why the cone is empty, else None (the cone is then truthy).

    Examples
    --------
    >>> cone = direction_cone(builtin_geometry(), [0, 0, -5.0])
    >>> bool(cone.contains([0, 0, 1.0])), bool(cone.contains([1.0, 0, 0.2]))
    (True, False)
    """

    entry: np.ndarray  #: (3,) base, mm
    azimuth: np.ndarray  #: (K,) rad, in [0, 2 pi)
    max_tilt: np.ndarray  #: (K,) rad; NaN when the base normal itself is not reachable
    resolution: float  #: rad, tilt sampling step
    reason: str | None  #: why the cone is empty, else None

    def __bool__(self) -> bool:
        return self.reason is None

    @property
    def half_angle(self) -> float:
        """Half angle (rad) of the largest circular cone about the base normal inside."""
        return float(np.min(self.max_tilt)) if self else float("nan")

    @property
    def half_angle_deg(self) -> float:
        return math.degrees(self.half_angle)

    def contains(self, direction_base) -> bool:
        """Whether a direction lies inside the cone (conservative between azimuth samples)."""
        if not self:
            return False
        _, d = _as_line(np.zeros(3), direction_base)
        tilt = math.acos(min(1.0, max(-1.0, float(d[2]))))
        az = math.atan2(float(d[1]), float(d[0])) % (2 * math.pi)
        step = 2 * math.pi / len(self.azimuth)
        k = int(az // step) % len(self.azimuth)
        bound = min(self.max_tilt[k], self.max_tilt[(k + 1) % len(self.azimuth)])
        return tilt <= bound


def direction_cone(geom: RobotGeometry, entry_base, *, n_azimuth: int = 36, resolution_deg: float = 0.25,
                   max_tilt_deg: float | None = None) -> DirectionCone:
    """The cone of reachable needle directions with the guide exit at ``entry_base``.

    Samples tilts from 0 to the passive joints' limit at ``resolution_deg`` along
    ``n_azimuth`` azimuths in one vectorised IK call; for each azimuth the boundary is the
    last tilt before the first unreachable one.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    entry_base : array_like, shape (3,)
        Guide exit point, base, mm.
    n_azimuth : int
        Number of azimuths (>= 4).
    resolution_deg : float
        Tilt sampling step, degrees (> 0).
    max_tilt_deg : float, optional
        Upper end of the scan (default: the geometry's ``max_tilt_deg``).

    Returns
    -------
    DirectionCone

    Raises
    ------
    ValueError
        ``entry_base`` not of shape (3,), or a bad sampling.

    Examples
    --------
    >>> import math
    >>> g = builtin_geometry()
    >>> cone = direction_cone(g, [0, 0, -5.0], n_azimuth=8)
    >>> len(cone.azimuth), bool(cone.half_angle <= g.max_tilt + 1e-12)
    (8, True)
    """
    p, _ = _as_line(entry_base, [0.0, 0.0, 1.0])
    if p.shape != (3,):
        raise ValueError(f"`entry_base` must have shape (3,), got {p.shape}")
    if n_azimuth < 4 or resolution_deg <= 0:
        raise ValueError(f"need n_azimuth >= 4 and resolution_deg > 0, got {n_azimuth} and {resolution_deg}")
    top = math.radians(max_tilt_deg) if max_tilt_deg is not None else geom.max_tilt
    step = math.radians(resolution_deg)
    tilts = np.arange(0.0, top + 1e-12, step)
    az = np.arange(n_azimuth) * (2 * math.pi / n_azimuth)
    T, A = np.meshgrid(tilts, az, indexing="ij")  # (nt, K)
    d = np.stack([np.sin(T) * np.cos(A), np.sin(T) * np.sin(A), np.cos(T)], axis=-1).reshape(-1, 3)
    res = ik_batch(geom, np.broadcast_to(p, d.shape), d)
    ok = res.ok.reshape(len(tilts), n_azimuth)
    if not ok[0, 0]:
        return DirectionCone(p, az, np.full(n_azimuth, np.nan), step, res.reasons[0])
    first_bad = np.where(ok.all(axis=0), len(tilts), np.argmin(ok, axis=0))
    return DirectionCone(p, az, tilts[first_bad - 1], step, None)


@dataclass(frozen=True)
class NearestPose:
    """Outcome of :func:`nearest_reachable`.

    Attributes
    ----------
    entry : ndarray, shape (3,)
        Guide exit point, base, mm.
    direction : ndarray, shape (3,)
        Needle direction, base, unit.
    q : ndarray, shape (5,)
        Joints (rad x4, mm).
    distance_mm : float
        How far the exit point moved from the request.
    angle_deg : float
        How far the direction turned from the request.
    requested_reason : str or None
        Why the requested pose was not reachable (None if it was).

    Examples
    --------
    >>> n = NearestPose(np.zeros(3), np.array([0, 0, 1.0]), np.zeros(5), 0.0, 0.0, None)
    >>> n.distance_mm, n.requested_reason
    (0.0, None)
    """

    entry: np.ndarray  #: (3,) base, mm
    direction: np.ndarray  #: (3,) unit
    q: np.ndarray  #: (5,) joints
    distance_mm: float  #: how far the exit point moved
    angle_deg: float  #: how far the direction turned
    requested_reason: str | None  #: why the requested pose was not reachable (None if it was)


def _slerp(d0: np.ndarray, d1: np.ndarray, s: np.ndarray) -> np.ndarray:
    om = math.acos(min(1.0, max(-1.0, float(d0 @ d1))))
    if om < 1e-9:
        return np.broadcast_to(d0, (len(s), 3)).copy()
    return (np.sin((1 - s) * om)[:, None] * d0 + np.sin(s * om)[:, None] * d1) / math.sin(om)


def _margins_vec(geom: RobotGeometry, x: np.ndarray) -> np.ndarray:
    p = np.array([[x[0], x[1], x[2]]])
    d = np.array([[x[3], x[4], 1.0]])
    d /= np.linalg.norm(d)
    ev = _evaluate(geom, p, d, CHOSEN_SIGNS)
    return np.array([v[0] for v in ev.margins.values()])


def nearest_reachable(geom: RobotGeometry, entry_base, direction_base, *, mm_per_deg: float = 1.0,
                      margin: float = 1e-3) -> NearestPose:
    """The reachable guide pose nearest to a requested one.

    Distance: ``|entry - entry_0|^2 + (mm_per_deg * angle_deg)^2``. Found by bisection along
    the path from the home pose to the request (which gives a reachable start), then
    refined by SLSQP with every limit as an inequality constraint kept ``margin`` inside.
    Returns the requested pose itself (distance 0) when it is reachable. Never used to move
    silently: callers show the proposal and ask.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    entry_base : array_like, shape (3,)
        Requested guide exit point, base, mm.
    direction_base : array_like, shape (3,)
        Requested needle direction, base (normalised here).
    mm_per_deg : float
        Weight of one degree of turn against one mm of shift.
    margin : float
        How far inside every limit the answer is kept (rad or mm).

    Returns
    -------
    NearestPose

    Raises
    ------
    UnreachableError
        If not even the home pose can start the search (a broken geometry).

    Examples
    --------
    A direction tilted beyond the guide joints' 40 deg is brought back inside:

    >>> g = builtin_geometry()
    >>> n = nearest_reachable(g, [0, 0, -5.0], [1.0, 0, 1.0])
    >>> bool(reachable(g, n.entry, n.direction)), n.requested_reason.startswith("direction is tilted 45.0")
    (True, True)
    """
    from scipy.optimize import minimize

    p0, d0 = _as_line(entry_base, direction_base)
    first = ik_batch(geom, p0, d0)
    if first.ok[0]:
        return NearestPose(p0, d0, first.q[0], 0.0, 0.0, None)
    hp, hd = fk(geom, home_joints(geom))
    s = np.linspace(0.0, 1.0, 257)
    P = (1 - s)[:, None] * hp + s[:, None] * p0
    D = _slerp(hd, d0, s)
    ok = ik_batch(geom, P, D).ok
    if not ok[0]:
        raise UnreachableError("the home pose is not reachable; cannot search for a nearest pose")
    k = int(np.argmin(ok)) - 1 if not ok.all() else len(s) - 1
    start = np.r_[P[k], D[k, :2] / D[k, 2]]
    w = mm_per_deg * 180.0 / math.pi  # mm per rad

    def cost(x):
        d = np.array([x[3], x[4], 1.0])
        d /= np.linalg.norm(d)
        ang = 2 * math.asin(min(1.0, float(np.linalg.norm(d - d0)) / 2))
        return float(np.sum((x[:3] - p0) ** 2) + (w * ang) ** 2)

    best = start
    try:
        r = minimize(cost, start, method="SLSQP",
                     constraints=[{"type": "ineq", "fun": lambda x: _margins_vec(geom, x) - margin}],
                     options={"maxiter": 200, "ftol": 1e-10})
        if np.all(np.isfinite(r.x)) and np.all(_margins_vec(geom, r.x) >= 0) and cost(r.x) <= cost(start):
            best = r.x
    except (ValueError, ArithmeticError) as e:  # pragma: no cover - defensive
        log.warning("nearest_reachable: SLSQP failed (%s); using the bisection result", e)
    d = np.array([best[3], best[4], 1.0])
    d /= np.linalg.norm(d)
    res = ik_batch(geom, best[:3], d)
    if not res.ok[0]:  # pragma: no cover - the start point is reachable by construction
        best, d = start, D[k]
        res = ik_batch(geom, best[:3], d)
    ang = math.degrees(2 * math.asin(min(1.0, float(np.linalg.norm(d - d0)) / 2)))
    return NearestPose(best[:3].copy(), d, res.q[0], float(np.linalg.norm(best[:3] - p0)), ang, first.reasons[0])
