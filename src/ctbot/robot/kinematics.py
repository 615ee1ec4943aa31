"""Kinematics of the 5-DOF positioner: closed-form IK (all branches), FK, Jacobian, singularity.

The mechanism (``docs/robot.md``): two planar five-bar stages in the planes ``z = z_lower``
and ``z = z_upper`` of the ``base`` frame (base z points into the patient; the lower stage,
nearer the patient, has the larger z). Stage *s* places its guide joint ``P_s`` in its
plane with two actuated revolute joints. The needle guide is fixed to the lower joint (a
passive spherical joint) and slides through the upper joint (spherical + sliding bushing),
so the guide line is the line through ``P_lower`` and ``P_upper``: 4 DOF. The fifth actuated
joint is a telescopic guide extension ``e`` along that line, which sets where on the line
the guide's exit point lies::

    d = (P_lower - P_upper) / |P_lower - P_upper|        (unit, into the patient)
    entry = P_lower + e d                                 (the guide exit point)

``base_T_guide`` has its origin at ``entry`` and z along ``d``. Rotation of the guide about
its own axis is not a degree of freedom of this mechanism (the needle driver spins the
needle instead); the guide frame's x axis is fixed by convention as the projection of
base x onto the plane normal to ``d`` (see :func:`guide_frame`).

Joint vector ``q`` (5,): ``[theta_lower_1, theta_lower_2, theta_upper_1, theta_upper_2, e]``
in rad, rad, rad, rad, mm. Task coordinates ``x`` (5,) used by the Jacobian:
``[entry_x, entry_y, entry_z, u, v]`` with ``u = d_x / d_z`` and ``v = d_y / d_z`` (the
slopes of the line), mm and unitless.

Branches. Each five-bar arm has two inverse solutions (elbow on either side of the line
from its pivot to ``P``): 2 x 2 working modes per stage, 16 for the robot. The assembled
robot works in one of them, *elbows out* (``signs = (+1, -1)`` in each stage: the left
arm's elbow to the left, the right arm's to the right). It is the mode whose
singularity-free region is largest around the stage centre, keeps the links clear of the
guide in the middle, and the robot cannot leave it without stretching an arm straight
(a type-1 singularity that the joint limits exclude). The forward solution (two circle
intersections) is taken in the matching assembly mode: ``P`` on the far side of the line
through the two elbows, away from the pivots. :func:`ik_branches` enumerates all 16 and says
which is chosen; :func:`ik` returns only the chosen one, or raises
:class:`~ctbot.errors.UnreachableError` with the reason. Nothing is ever clipped.

Examples
--------
>>> import numpy as np
>>> g = builtin_geometry()
>>> q = ik(g, [5.0, -3.0, -5.0], [0.1, 0.05, 1.0])
>>> entry, d = fk(g, q)
>>> bool(np.allclose(entry, [5.0, -3.0, -5.0])), bool(np.allclose(d, np.array([0.1, 0.05, 1.0]) / np.linalg.norm([0.1, 0.05, 1.0])))
(True, True)
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from ctbot.errors import InputError, UnreachableError
from ctbot.robot.geometry import FiveBarStage, RobotGeometry, builtin_geometry

__all__ = [
    "CHOSEN_SIGNS",
    "IKBatch",
    "Branch",
    "guide_frame",
    "pose_to_line",
    "task_coordinates",
    "ik",
    "ik_pose",
    "ik_batch",
    "ik_branches",
    "fk",
    "fk_pose",
    "jacobian",
    "inverse_condition",
    "singularity_measure",
    "joint_margins",
    "home_joints",
    "builtin_geometry",
]

log = logging.getLogger(__name__)

#: Elbow signs (lower arm 1, lower arm 2, upper arm 1, upper arm 2) of the working mode the
#: robot is assembled in: elbows out.
CHOSEN_SIGNS = (1, -1, 1, -1)
_TWO_PI = 2 * math.pi
_MIN_DZ = 1e-6


# --------------------------------------------------------------------------- frames


def _as_points(a, name: str) -> np.ndarray:
    arr = np.asarray(a, float)
    if arr.shape[-1:] != (3,):
        raise InputError(f"`{name}` must have shape (3,) or (N, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"`{name}` must be finite, got {arr.tolist() if arr.size <= 12 else 'non-finite values'}")
    return arr


def _as_line(entry, direction) -> tuple[np.ndarray, np.ndarray]:
    p = _as_points(entry, "entry_base")
    d = _as_points(direction, "direction_base")
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    if np.any(n < 1e-9):
        raise InputError("`direction_base` must be a non-zero vector")
    p, d = np.broadcast_arrays(p, d / n)
    return p, d


def guide_frame(entry_base, direction_base) -> np.ndarray:
    """``base_T_guide`` for a guide exit point and needle direction.

    Parameters
    ----------
    entry_base : array_like, shape (3,) or (N, 3)
        Guide exit point in ``base``, mm.
    direction_base : array_like, shape like ``entry_base``
        Needle direction in ``base`` (normalised here).

    Returns
    -------
    ndarray, shape (4, 4) or (N, 4, 4)
        Origin at the exit point, z along the needle, x the projection of base x onto the
        plane normal to z (base y if the needle is along base x), y = z x x.

    Examples
    --------
    >>> guide_frame([1.0, 2.0, 3.0], [0, 0, 1]).tolist()[0]
    [1.0, 0.0, 0.0, 1.0]
    """
    p, z = _as_line(entry_base, direction_base)
    ref = np.zeros_like(z)
    ref[..., 0] = 1.0
    near_x = np.abs(z[..., 0]) > 0.99
    ref[near_x] = [0.0, 1.0, 0.0]
    x = ref - np.sum(ref * z, axis=-1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=-1, keepdims=True)
    y = np.cross(z, x)
    T = np.zeros(p.shape[:-1] + (4, 4))
    T[..., :3, 0], T[..., :3, 1], T[..., :3, 2], T[..., :3, 3] = x, y, z, p
    T[..., 3, 3] = 1.0
    return T


def pose_to_line(base_T_guide) -> tuple[np.ndarray, np.ndarray]:
    """Guide exit point and needle direction of a guide pose.

    Parameters
    ----------
    base_T_guide : array_like, shape (4, 4) or (N, 4, 4)
        Rigid guide pose(s) in ``base`` (translation in mm).

    Returns
    -------
    entry_base, direction_base : ndarray, shape (3,) or (N, 3)
        Origin (mm) and z axis (unit) of the pose. The roll about z is not used: it is
        not a degree of freedom of the positioner.

    Raises
    ------
    InputError
        Wrong shape, non-finite or not rigid.

    Examples
    --------
    >>> import numpy as np
    >>> T = guide_frame([1.0, 2.0, 3.0], [0.0, 0.6, 0.8])
    >>> entry, d = pose_to_line(T)
    >>> entry.tolist(), np.round(d, 6).tolist()
    ([1.0, 2.0, 3.0], [0.0, 0.6, 0.8])
    """
    T = np.asarray(base_T_guide, float)
    if T.shape[-2:] != (4, 4):
        raise InputError(f"`base_T_guide` must have shape (4, 4) or (N, 4, 4), got {T.shape}")
    if not np.all(np.isfinite(T)):
        raise InputError("`base_T_guide` must be finite")
    R = T[..., :3, :3]
    err = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max()
    if err > 1e-4 or np.any(np.linalg.det(R) < 0):
        raise InputError(f"`base_T_guide` must be a rigid transform (orthonormal rotation, det +1); |R^T R - I| = {err:.2g}")
    return T[..., :3, 3].copy(), T[..., :3, 2] / np.linalg.norm(T[..., :3, 2], axis=-1, keepdims=True)


def task_coordinates(entry_base, direction_base) -> np.ndarray:
    """Task coordinates ``[x, y, z, u, v]`` (mm, mm, mm, -, -) with ``u, v = d_x/d_z, d_y/d_z``.

    Parameters
    ----------
    entry_base : array_like, shape (3,) or (N, 3)
        Guide exit point(s) in ``base``, mm.
    direction_base : array_like, shape like ``entry_base``
        Needle direction(s) in ``base`` (normalised here).

    Returns
    -------
    ndarray, shape (5,) or (N, 5)
        The exit point followed by the line's slopes; ``inf``/NaN for a direction with
        ``d_z = 0``.

    Examples
    --------
    >>> task_coordinates([1.0, 2.0, 3.0], [0.2, -0.4, 2.0]).round(6).tolist()
    [1.0, 2.0, 3.0, 0.1, -0.2]
    """
    p, d = _as_line(entry_base, direction_base)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.concatenate([p, d[..., :2] / d[..., 2:3]], axis=-1)


# --------------------------------------------------------------------------- five-bar


def _to_stage(stage: FiveBarStage, xy_base: np.ndarray) -> np.ndarray:
    return (xy_base - stage.origin) @ stage.rotation  # R^T (p - o), row vectors


def _to_base(stage: FiveBarStage, xy_stage: np.ndarray) -> np.ndarray:
    return xy_stage @ stage.rotation.T + stage.origin


def _wrap_into(theta: np.ndarray, lo: np.ndarray) -> np.ndarray:
    """Angle representative in [lo, lo + 2 pi)."""
    return lo + np.mod(theta - lo, _TWO_PI)


def _joint_margin(theta_w: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Distance (rad) to the nearest limit: positive inside [lo, hi], negative outside."""
    inside = np.minimum(theta_w - lo, hi - theta_w)
    outside = -np.minimum(theta_w - hi, lo + _TWO_PI - theta_w)
    return np.where(theta_w <= hi, inside, outside)


def _fivebar_ik(stage: FiveBarStage, P: np.ndarray, signs) -> dict:
    """Inverse kinematics of one stage for P (N, 2) in the stage frame."""
    A = stage.pivots  # (2, 2)
    D = P[:, None, :] - A[None, :, :]  # (N, 2 arms, 2)
    rho = np.linalg.norm(D, axis=-1)
    phi = np.arctan2(D[..., 1], D[..., 0])
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_a = (rho**2 + stage.l1**2 - stage.l2**2) / (2 * stage.l1 * rho)
    alpha = np.arccos(np.clip(np.nan_to_num(cos_a, nan=2.0), -1.0, 1.0))
    theta = phi + np.asarray(signs, float) * alpha
    theta = _wrap_into(theta, stage.joint_min)
    E = A[None] + stage.l1 * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    return {"theta": theta, "cos_a": cos_a, "rho": rho, "E": E, "P": P}


def _fivebar_fk(stage: FiveBarStage, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of one stage: theta (N, 2) -> P (N, 2) in the stage frame, E (N, 2, 2)."""
    E = stage.pivots[None] + stage.l1 * np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    e = E[:, 1] - E[:, 0]
    n2 = np.sum(e * e, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        h = np.sqrt(np.maximum(stage.l2**2 - n2 / 4, 0.0) / n2)
        h = np.where((n2 > 1e-12) & (n2 / 4 <= stage.l2**2), h, np.nan)
    perp = np.stack([-e[:, 1], e[:, 0]], axis=-1)
    P = 0.5 * (E[:, 0] + E[:, 1]) + h[:, None] * perp
    return P, E


def _stage_conditioning(stage: FiveBarStage, theta: np.ndarray, E: np.ndarray, P: np.ndarray):
    """Inverse condition number of dP/dtheta, and the assembly-mode margin, per point."""
    r = P[:, None, :] - E  # (N, 2, 2): distal link vectors
    t = stage.l1 * np.stack([-np.sin(theta), np.cos(theta)], axis=-1)  # dE/dtheta
    den = np.sum(r * t, axis=-1)  # (N, 2)
    det_r = r[:, 0, 0] * r[:, 1, 1] - r[:, 0, 1] * r[:, 1, 0]
    # C = adj(R) diag(den) has the condition number of dP/dtheta = R^-1 diag(den)
    g = np.abs(det_r * den[:, 0] * den[:, 1])
    f = den[:, 0] ** 2 * np.sum(r[:, 1] ** 2, -1) + den[:, 1] ** 2 * np.sum(r[:, 0] ** 2, -1)
    with np.errstate(invalid="ignore", divide="ignore"):
        s1sq = 0.5 * (f + np.sqrt(np.maximum(f * f - 4 * g * g, 0.0)))
        kinv = np.where(s1sq > 0, g / s1sq, 0.0)
    e = E[:, 1] - E[:, 0]
    pe = P - E[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        assembly = (e[:, 0] * pe[:, 1] - e[:, 1] * pe[:, 0]) / (np.linalg.norm(e, axis=-1) * stage.l2)
    return kinv, assembly, den, r


# --------------------------------------------------------------------------- IK core


@dataclass
class _Eval:
    q: np.ndarray  # (N, 5)
    margins: dict  # name -> (N,)
    info: dict  # extra arrays for messages


def _evaluate(geom: RobotGeometry, p: np.ndarray, d: np.ndarray, signs=CHOSEN_SIGNS) -> _Eval:
    """Joint values and all constraint margins (>= 0 is satisfied) for lines (N, 3)."""
    N = p.shape[0]
    dz = d[:, 2]
    good_dz = dz > _MIN_DZ
    safe_dz = np.where(good_dz, dz, 1.0)
    tilt = np.arccos(np.clip(dz, -1.0, 1.0))
    margins = {"into_patient": dz - _MIN_DZ, "tilt": geom.max_tilt - tilt}
    info = {"tilt": tilt}
    ext = (p[:, 2] - geom.lower.z) / safe_dz
    margins["extension_min"] = ext - geom.extension_range[0]
    margins["extension_max"] = geom.extension_range[1] - ext
    info["extension"] = ext
    q = np.empty((N, 5))
    q[:, 4] = ext
    for s, (stage, sg) in enumerate(zip(geom.stages, (signs[:2], signs[2:]))):
        lam = (p[:, 2] - stage.z) / safe_dz
        Pb = p[:, :2] - lam[:, None] * d[:, :2]
        P = _to_stage(stage, Pb)
        sol = _fivebar_ik(stage, P, sg)
        theta = sol["theta"]
        q[:, 2 * s : 2 * s + 2] = theta
        kinv, assembly, _, _ = _stage_conditioning(stage, theta, sol["E"], P)
        ca = np.abs(sol["cos_a"])
        ca[np.isnan(ca)] = 2.0
        for i in range(2):
            margins[f"{stage.name}_reach_{i + 1}"] = 1.0 - ca[:, i]
            margins[f"{stage.name}_joint_{i + 1}"] = _joint_margin(theta[:, i], stage.joint_min[i], stage.joint_max[i])
        reach_ok = np.all(ca <= 1.0, axis=1)
        margins[f"{stage.name}_assembly"] = np.where(reach_ok & ~np.isnan(assembly), assembly, -1.0)
        margins[f"{stage.name}_singularity"] = np.where(reach_ok, kinv, 0.0) - geom.min_inverse_condition
        info[f"{stage.name}_P"] = Pb
        info[f"{stage.name}_rho"] = sol["rho"]
        info[f"{stage.name}_kinv"] = kinv
    for k in margins:
        margins[k] = np.where(good_dz | (k == "into_patient"), margins[k], -1.0)
    return _Eval(q, margins, info)


_ORDER = ["into_patient", "tilt", "extension_min", "extension_max"]
_STAGE_ORDER = ["reach_1", "reach_2", "joint_1", "joint_2", "assembly", "singularity"]
_ARM = {"1": "left", "2": "right"}


def _reason(geom: RobotGeometry, ev: _Eval, p: np.ndarray, d: np.ndarray, i: int) -> str | None:
    """The first violated constraint of line i, as a sentence; None when reachable."""
    m = ev.margins
    names = _ORDER + [f"{s.name}_{k}" for s in geom.stages for k in _STAGE_ORDER]
    for name in names:
        if m[name][i] >= 0:
            continue
        if name == "into_patient":
            return f"direction {np.round(d[i], 3).tolist()} does not point into the patient (base z component must be > 0)"
        if name == "tilt":
            return (f"direction is tilted {math.degrees(ev.info['tilt'][i]):.1f} deg from the base normal; "
                    f"the guide joints allow at most {math.degrees(geom.max_tilt):.1f} deg")
        if name.startswith("extension"):
            lo, hi = geom.extension_range
            return (f"guide extension would be {ev.info['extension'][i]:.1f} mm to put the guide exit at "
                    f"z = {p[i, 2]:.1f} mm; its range is {lo:.1f}-{hi:.1f} mm")
        sname, kind = name.split("_", 1)
        stage = next(st for st in geom.stages if st.name == sname)
        P = ev.info[f"{sname}_P"][i]
        where = f"{sname} stage: guide joint at ({P[0]:.1f}, {P[1]:.1f}) mm"
        if kind.startswith("reach"):
            arm = kind[-1]
            rho = ev.info[f"{sname}_rho"][i, int(arm) - 1]
            return (f"{where} is out of reach of the {_ARM[arm]} arm ({rho:.1f} mm from its pivot; the arm reaches "
                    f"{abs(stage.l2 - stage.l1):.1f}-{stage.l1 + stage.l2:.1f} mm)")
        if kind.startswith("joint"):
            j = int(kind[-1]) - 1
            th = ev.q[i, 2 * geom.stages.index(stage) + j]
            lo, hi = stage.joint_min[j], stage.joint_max[j]
            shown = th if th <= hi else (th - _TWO_PI if abs(th - _TWO_PI - lo) < abs(th - hi) else th)
            return (f"{where} needs the {_ARM[kind[-1]]} joint at {math.degrees(shown):.1f} deg, outside its limits "
                    f"[{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg")
        if kind == "assembly":
            return f"{where} lies beyond the parallel singularity of the stage (elbows and joint aligned)"
        if kind == "singularity":
            k = ev.info[f"{sname}_kinv"][i]
            return (f"{where} is too close to a singularity (inverse condition number {k:.3f} < "
                    f"{geom.min_inverse_condition:.3f})")
    return None


# --------------------------------------------------------------------------- public IK / FK


@dataclass(frozen=True)
class IKBatch:
    """Result of :func:`ik_batch`: one row per requested line.

    Attributes
    ----------
    q : ndarray, shape (N, 5)
        Joints (rad x4, mm); NaN rows where not reachable.
    ok : ndarray of bool, shape (N,)
        Reachable lines.
    reasons : list of (str or None)
        N entries: None when reachable, else a sentence.

    Examples
    --------
    >>> res = ik_batch(builtin_geometry(), [[0, 0, -5.0], [0, 0, -5.0]], [[0, 0, 1.0], [1.0, 0, 1.0]])
    >>> len(res), res.ok.tolist(), res.reasons[1].startswith("direction is tilted 45.0 deg")
    (2, [True, False], True)
    """

    q: np.ndarray  #: (N, 5) joints (rad x4, mm); NaN rows where not reachable
    ok: np.ndarray  #: (N,) bool
    reasons: list  #: N entries: None when reachable, else a sentence

    def __len__(self) -> int:
        return len(self.ok)


@dataclass(frozen=True)
class Branch:
    """One of the 16 inverse solutions (working modes) for a line.

    Attributes
    ----------
    signs : tuple of 4 ints
        Elbow signs (lower 1, lower 2, upper 1, upper 2), each +1 or -1.
    q : ndarray, shape (5,)
        Joints, rad x4, mm (computed even when not admissible).
    ok : bool
        Within every limit *and* in the robot's assembly mode.
    reason : str or None
        Why not ``ok``; None when it is.
    chosen : bool
        The working mode the robot is assembled in (:data:`CHOSEN_SIGNS`).

    Examples
    --------
    >>> import numpy as np
    >>> g = builtin_geometry()
    >>> chosen = [b for b in ik_branches(g, [0, 0, -5.0], [0, 0, 1.0]) if b.chosen][0]
    >>> chosen.ok, bool(np.allclose(chosen.q, ik(g, [0, 0, -5.0], [0, 0, 1.0])))
    (True, True)
    """

    signs: tuple  #: elbow signs (lower 1, lower 2, upper 1, upper 2)
    q: np.ndarray  #: (5,) joints, rad x4, mm (computed even when not admissible)
    ok: bool  #: within every limit *and* in the robot's assembly mode
    reason: str | None
    chosen: bool  #: the working mode the robot is assembled in


def ik_batch(geom: RobotGeometry, entry_base, direction_base, *, signs=CHOSEN_SIGNS) -> IKBatch:
    """Vectorised inverse kinematics for N guide lines, in the robot's working mode.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry (:func:`builtin_geometry` or a geometry file).
    entry_base : array_like, shape (N, 3) or (3,)
        Guide exit points, ``base``, mm.
    direction_base : array_like, shape (N, 3) or (3,)
        Needle directions, ``base`` (normalised here; must point into the patient, +z).
    signs : tuple of 4 ints
        Elbow signs of the working mode; the default is the one the robot is assembled in.

    Returns
    -------
    IKBatch
        Joints, a reachable mask and a reason per unreachable line. Nothing is clipped.

    Raises
    ------
    InputError
        Wrong shapes, non-finite values or a zero direction.

    Examples
    --------
    >>> import numpy as np
    >>> g = builtin_geometry()
    >>> entries = np.array([[0.0, 0, -5], [5, -3, -5], [-4, 6, -2]])
    >>> res = ik_batch(g, entries, [0, 0, 1.0])
    >>> res.ok.tolist(), bool(np.allclose(fk(g, res.q)[0], entries))
    ([True, True, True], True)
    """
    p, d = _as_line(entry_base, direction_base)
    p2, d2 = np.atleast_2d(p), np.atleast_2d(d)
    ev = _evaluate(geom, p2, d2, signs)
    ok = np.ones(len(p2), bool)
    for v in ev.margins.values():
        ok &= v >= 0
    q = np.where(ok[:, None], ev.q, np.nan)
    reasons = [None if ok[i] else _reason(geom, ev, p2, d2, i) for i in range(len(p2))]
    return IKBatch(q, ok, reasons)


def ik(geom: RobotGeometry, entry_base, direction_base) -> np.ndarray:
    """Inverse kinematics of one guide line: exit point and direction in ``base`` -> joints.

    Parameters
    ----------
    geom : RobotGeometry
    entry_base : array_like, shape (3,)
        Where the guide's exit point must be, mm.
    direction_base : array_like, shape (3,)
        Needle direction (normalised here).

    Returns
    -------
    ndarray, shape (5,)
        ``[theta_l1, theta_l2, theta_u1, theta_u2, extension]`` (rad x4, mm), elbows-out
        working mode.

    Raises
    ------
    UnreachableError
        With the first violated limit as the message.
    InputError
        Wrong shapes or non-finite values.

    Examples
    --------
    >>> g = builtin_geometry()
    >>> ik(g, [0, 0, -5.0], [0, 0, 1.0]).round(3).tolist()[-1]
    35.0
    >>> ik(g, [0, 0, -5.0], [1.0, 0, 1.0])
    Traceback (most recent call last):
    ...
    ctbot.errors.UnreachableError: direction is tilted 45.0 deg from the base normal; the guide joints allow at most 40.0 deg
    """
    p, d = _as_line(entry_base, direction_base)
    if p.shape != (3,):
        raise InputError(f"`entry_base` must have shape (3,) for ik(); use ik_batch() for {p.shape}")
    res = ik_batch(geom, p, d)
    if not res.ok[0]:
        raise UnreachableError(res.reasons[0])
    return res.q[0]


def ik_pose(geom: RobotGeometry, base_T_guide) -> np.ndarray:
    """:func:`ik` of a guide pose (its origin and z axis; the roll is not a DOF).

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    base_T_guide : array_like, shape (4, 4)
        The guide pose in ``base`` (translation in mm).

    Returns
    -------
    ndarray, shape (5,)
        Joints (rad x4, mm), elbows-out working mode.

    Raises
    ------
    UnreachableError
        With the first violated limit as the message.

    Examples
    --------
    >>> import numpy as np
    >>> g = builtin_geometry()
    >>> T = guide_frame([5.0, -3.0, -5.0], [0.1, 0.05, 1.0])
    >>> bool(np.allclose(fk_pose(g, ik_pose(g, T)), T))
    True
    """
    p, d = pose_to_line(base_T_guide)
    return ik(geom, p, d)


def ik_branches(geom: RobotGeometry, entry_base, direction_base) -> list[Branch]:
    """All 16 inverse solutions (2 elbow choices x 4 arms) for one line.

    Each is checked against every limit; the others than the chosen mode are reported for
    completeness (FK of the assembled robot does not return to them).

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    entry_base : array_like, shape (3,)
        Guide exit point in ``base``, mm.
    direction_base : array_like, shape (3,)
        Needle direction in ``base`` (normalised here).

    Returns
    -------
    list of Branch
        16 entries, exactly one with ``chosen`` set.

    Examples
    --------
    >>> g = builtin_geometry()
    >>> br = ik_branches(g, [0, 0, -5.0], [0, 0, 1.0])
    >>> len(br), sum(b.chosen for b in br), [b.signs for b in br if b.chosen][0]
    (16, 1, (1, -1, 1, -1))
    """
    p, d = _as_line(entry_base, direction_base)
    out = []
    for k in range(16):
        signs = tuple(1 if (k >> (3 - b)) & 1 == 0 else -1 for b in range(4))
        ev = _evaluate(geom, p[None], d[None], signs)
        ok = all(v[0] >= 0 for v in ev.margins.values())
        reason = None if ok else _reason(geom, ev, p[None], d[None], 0)
        out.append(Branch(signs, ev.q[0], bool(ok), reason, signs == CHOSEN_SIGNS))
    return out


def _as_joints(q) -> np.ndarray:
    arr = np.asarray(q, float)
    if arr.shape[-1:] != (5,):
        raise InputError(f"`q` must have shape (5,) or (N, 5), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError("`q` must be finite")
    return arr


def _fk_parts(geom: RobotGeometry, q2: np.ndarray):
    Ps, parts = [], []
    for s, stage in enumerate(geom.stages):
        th = q2[:, 2 * s : 2 * s + 2]
        P, E = _fivebar_fk(stage, th)
        parts.append((th, E, P))
        Pb = _to_base(stage, P)
        Ps.append(np.concatenate([Pb, np.full((len(q2), 1), stage.z)], axis=1))
    v = Ps[0] - Ps[1]
    d = v / np.linalg.norm(v, axis=1, keepdims=True)
    entry = Ps[0] + q2[:, 4:5] * d
    return entry, d, parts


def fk(geom: RobotGeometry, q) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics: joints -> guide exit point and needle direction in ``base``.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    q : array_like, shape (5,) or (N, 5)
        Joints (rad x4, mm).

    Returns
    -------
    entry_base : ndarray, shape (3,) or (N, 3)
        Guide exit point, mm. NaN where a stage cannot be assembled (elbows farther apart
        than two distal links).
    direction_base : ndarray, shape (3,) or (N, 3)
        Unit needle direction.

    Raises
    ------
    InputError
        ``q`` of the wrong shape or not finite.

    Examples
    --------
    >>> import numpy as np
    >>> g = builtin_geometry()
    >>> entry, d = fk(g, home_joints(g))
    >>> bool(np.allclose(entry, g.home_entry)), round(float(np.linalg.norm(d)), 12)
    (True, 1.0)
    """
    q = _as_joints(q)
    entry, d, _ = _fk_parts(geom, np.atleast_2d(q))
    if q.ndim == 1:
        return entry[0], d[0]
    return entry, d


def fk_pose(geom: RobotGeometry, q) -> np.ndarray:
    """``base_T_guide`` (4x4 or (N, 4, 4)) of joints ``q``; NaN where not assembled.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    q : array_like, shape (5,) or (N, 5)
        Joints (rad x4, mm).

    Returns
    -------
    ndarray, shape (4, 4) or (N, 4, 4)
        Guide pose(s) in ``base`` (mm), as :func:`guide_frame` builds them.

    Examples
    --------
    >>> import numpy as np
    >>> g = builtin_geometry()
    >>> T = fk_pose(g, ik(g, [0, 0, -5.0], [0, 0, 1.0]))
    >>> bool(np.allclose(T[:3, 3], [0, 0, -5.0])), bool(np.allclose(T[:3, 2], [0, 0, 1.0]))
    (True, True)
    """
    entry, d = fk(geom, q)
    bad = ~np.all(np.isfinite(entry), axis=-1) | ~np.all(np.isfinite(d), axis=-1)
    if np.any(bad):
        if np.ndim(bad) == 0:
            return np.full((4, 4), np.nan)
        T = np.full(entry.shape[:-1] + (4, 4), np.nan)
        T[~bad] = guide_frame(entry[~bad], d[~bad])
        return T
    return guide_frame(entry, d)


def jacobian(geom: RobotGeometry, q) -> np.ndarray:
    """Jacobian ``dx/dq`` of the task coordinates ``x = [entry (mm), u, v]`` w.r.t. the joints.

    Computed in closed form as the inverse of ``dq/dx`` (differentiating the IK).

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    q : array_like, shape (5,) or (N, 5)
        Joints (rad x4, mm).

    Returns
    -------
    ndarray, shape (5, 5) or (N, 5, 5)
        Columns in mm/rad (x4) and mm/mm; ``inf``/NaN at a singularity.

    Examples
    --------
    A finite difference of FK agrees with it:

    >>> import numpy as np
    >>> g = builtin_geometry()
    >>> q = ik(g, [5.0, -3.0, -5.0], [0.1, 0.05, 1.0])
    >>> dq = np.array([1e-6, 0, 0, 0, 0])
    >>> dx = task_coordinates(*fk(g, q + dq)) - task_coordinates(*fk(g, q))
    >>> bool(np.allclose(dx / 1e-6, jacobian(g, q)[:, 0], atol=1e-4))
    True
    """
    q = _as_joints(q)
    q2 = np.atleast_2d(q)
    entry, d, parts = _fk_parts(geom, q2)
    N = len(q2)
    u, v = d[:, 0] / d[:, 2], d[:, 1] / d[:, 2]
    Gz = entry[:, 2]
    M = np.zeros((N, 5, 5))
    for s, (stage, (th, E, P)) in enumerate(zip(geom.stages, parts)):
        dz = stage.z - Gz
        dP = np.zeros((N, 2, 5))
        dP[:, 0, 0] = 1.0
        dP[:, 1, 1] = 1.0
        dP[:, 0, 2], dP[:, 1, 2] = -u, -v
        dP[:, 0, 3] = dz
        dP[:, 1, 4] = dz
        dPloc = np.einsum("ji,njk->nik", stage.rotation, dP)  # R^T dP
        _, _, den, r = _stage_conditioning(stage, th, E, P)
        with np.errstate(divide="ignore", invalid="ignore"):
            M[:, 2 * s : 2 * s + 2, :] = np.einsum("nij,njk->nik", r, dPloc) / den[:, :, None]
    rr = np.sqrt(1 + u * u + v * v)
    h = Gz - geom.lower.z
    M[:, 4, 2] = rr
    M[:, 4, 3] = h * u / rr
    M[:, 4, 4] = h * v / rr
    J = np.full((N, 5, 5), np.nan)
    good = np.all(np.isfinite(M), axis=(1, 2))
    if np.any(good):
        with np.errstate(all="ignore"):
            dets = np.linalg.det(M[good])
        inv_ok = np.abs(dets) > 1e-12
        idx = np.flatnonzero(good)[inv_ok]
        J[idx] = np.linalg.inv(M[idx])
    return J[0] if q.ndim == 1 else J


def inverse_condition(geom: RobotGeometry, q) -> np.ndarray:
    """Inverse condition number of each stage's ``dP/dtheta``, shape (2,) or (N, 2).

    1 is isotropic; 0 is a singularity: an arm stretched or folded (type 1, workspace
    boundary) or the two distal links aligned (type 2, the stage loses stiffness).

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    q : array_like, shape (5,) or (N, 5)
        Joints (rad x4, mm).

    Returns
    -------
    ndarray, shape (2,) or (N, 2)
        Lower stage, upper stage; in [0, 1].

    Examples
    --------
    >>> g = builtin_geometry()
    >>> k = inverse_condition(g, home_joints(g))
    >>> k.shape, bool(((k > 0) & (k <= 1)).all())
    ((2,), True)
    """
    q = _as_joints(q)
    q2 = np.atleast_2d(q)
    _, _, parts = _fk_parts(geom, q2)
    out = np.stack([np.nan_to_num(_stage_conditioning(st, th, E, P)[0], nan=0.0)
                    for st, (th, E, P) in zip(geom.stages, parts)], axis=-1)
    return out[0] if q.ndim == 1 else out


def singularity_measure(geom: RobotGeometry, q) -> np.ndarray:
    """Min over both stages of :func:`inverse_condition` (scalar or (N,)); 0 = singular.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    q : array_like, shape (5,) or (N, 5)
        Joints (rad x4, mm).

    Returns
    -------
    float or ndarray, shape (N,)

    Examples
    --------
    >>> g = builtin_geometry()
    >>> q = home_joints(g)
    >>> bool(singularity_measure(g, q) == inverse_condition(g, q).min())
    True
    """
    return np.min(inverse_condition(geom, q), axis=-1)


def joint_margins(geom: RobotGeometry, q) -> np.ndarray:
    """Distance of each joint to its nearest limit (rad x4, mm), negative when outside.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry (its ``joint_min``, ``joint_max``).
    q : array_like, shape (5,) or (N, 5)
        Joints (rad x4, mm); angles are wrapped into the limits' turn.

    Returns
    -------
    ndarray, shape like ``q``

    Examples
    --------
    >>> g = builtin_geometry()
    >>> bool((joint_margins(g, home_joints(g)) > 0).all())
    True
    >>> q = home_joints(g); q[4] = g.joint_max[4] + 2.0
    >>> round(float(joint_margins(g, q)[4]), 9)
    -2.0
    """
    q = _as_joints(q)
    lo, hi = geom.joint_min, geom.joint_max
    out = np.empty(q.shape)
    for j in range(4):
        w = _wrap_into(q[..., j], lo[j])
        out[..., j] = _joint_margin(w, lo[j], hi[j])
    out[..., 4] = np.minimum(q[..., 4] - lo[4], hi[4] - q[..., 4])
    return out


def home_joints(geom: RobotGeometry) -> np.ndarray:
    """Joints of the geometry's home pose (raises if the file's home is unreachable).

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry (its ``home_entry``, ``home_direction``).

    Returns
    -------
    ndarray, shape (5,)
        Joints (rad x4, mm).

    Raises
    ------
    InputError
        The geometry's home pose is not reachable.

    Examples
    --------
    >>> import numpy as np
    >>> g = builtin_geometry()
    >>> bool(np.allclose(fk(g, home_joints(g))[0], g.home_entry))
    True
    """
    try:
        return ik(geom, geom.home_entry, geom.home_direction)
    except UnreachableError as e:
        raise InputError(f"{geom.source}: the home pose is not reachable: {e}") from None
