"""Joint-space motion: synchronised trapezoidal profiles within velocity and acceleration
limits, and a check that a straight joint-space path stays inside the workspace.

Every joint follows ``q(t) = q0 + s(t) (q1 - q0)`` with one normalised trapezoid ``s(t)``
from 0 to 1, so all joints start and stop together and the guide moves along one smooth
path; the trapezoid is as fast as the most limiting joint allows.

Examples
--------
>>> prof = plan_trapezoid([0.0, 0.0], [1.0, -2.0], vmax=[1.0, 1.0], amax=[4.0, 4.0])
>>> round(prof.duration, 3)
2.25
>>> q, qd = prof.sample(prof.duration)
>>> q.tolist(), (qd + 0.0).tolist()
([1.0, -2.0], [0.0, 0.0])
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ctbot.errors import InputError
from ctbot.robot.geometry import RobotGeometry
from ctbot.robot.kinematics import fk, joint_margins, singularity_measure

__all__ = ["TrapezoidProfile", "plan_trapezoid", "check_path"]


@dataclass(frozen=True)
class TrapezoidProfile:
    """A synchronised trapezoidal move from ``q0`` to ``q1`` (build it with :func:`plan_trapezoid`).

    Attributes
    ----------
    q0, q1 : ndarray, shape (n,)
        Start and end joints (units of the joints: rad or mm).
    t_acc : float
        Acceleration (= deceleration) time, s.
    duration : float
        Total time, s.
    s_vel : float
        Peak rate of the normalised path parameter, 1/s.

    Examples
    --------
    >>> prof = TrapezoidProfile(q0=np.zeros(1), q1=np.ones(1), t_acc=1.0, duration=3.0, s_vel=0.5)
    >>> [float(prof.sample(t)[0][0]) for t in (0.0, 1.0, 1.5, 3.0)]
    [0.0, 0.25, 0.5, 1.0]
    """

    q0: np.ndarray  #: (n,)
    q1: np.ndarray  #: (n,)
    t_acc: float  #: s, acceleration (= deceleration) time
    duration: float  #: s, total
    s_vel: float  #: 1/s, peak rate of the normalised path parameter

    def s(self, t):
        """Normalised path parameter in [0, 1] and its rate at times ``t`` (s)."""
        t = np.clip(np.asarray(t, float), 0.0, self.duration)
        if self.duration == 0:
            return np.ones_like(t), np.zeros_like(t)
        a = self.s_vel / self.t_acc if self.t_acc > 0 else 0.0
        T, ta = self.duration, self.t_acc
        s = np.where(t < ta, 0.5 * a * t**2,
                     np.where(t <= T - ta, 0.5 * a * ta**2 + self.s_vel * (t - ta), 1.0 - 0.5 * a * (T - t) ** 2))
        sd = np.where(t < ta, a * t, np.where(t <= T - ta, self.s_vel, a * (T - t)))
        return np.clip(s, 0.0, 1.0), sd

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Joint position and velocity at time ``t`` (s) after the start."""
        s, sd = self.s(t)
        dq = self.q1 - self.q0
        return self.q0 + float(s) * dq, float(sd) * dq


def plan_trapezoid(q0, q1, vmax, amax) -> TrapezoidProfile:
    """Plan the fastest synchronised trapezoid from ``q0`` to ``q1``.

    Parameters
    ----------
    q0, q1 : array_like, shape (n,)
        Start and end joints (rad or mm per joint).
    vmax, amax : array_like, shape (n,)
        Per-joint velocity and acceleration limits (> 0), units of q per s and s^2.

    Returns
    -------
    TrapezoidProfile
        Zero duration when ``q0 == q1``; triangular when the peak velocity is never reached.

    Raises
    ------
    InputError
        Shapes differ, values not finite, or a limit not positive.

    Examples
    --------
    The move is limited by its slowest joint, and no joint exceeds its limits:

    >>> prof = plan_trapezoid([0.0, 0.0], [1.0, -2.0], vmax=[1.0, 1.0], amax=[4.0, 4.0])
    >>> ts = np.linspace(0, prof.duration, 201)
    >>> peak = max(np.abs(prof.sample(t)[1]).max() for t in ts)
    >>> round(prof.duration, 3), bool(peak <= 1.0 + 1e-9)
    (2.25, True)
    >>> plan_trapezoid([0.0], [1.0], vmax=[0.0], amax=[1.0])
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: vmax and amax must be > 0, got [0.0] and [1.0]
    """
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    vmax, amax = np.asarray(vmax, float), np.asarray(amax, float)
    if q0.shape != q1.shape or q0.ndim != 1 or vmax.shape != q0.shape or amax.shape != q0.shape:
        raise InputError(f"q0, q1, vmax, amax must all have shape (n,), got {q0.shape}, {q1.shape}, {vmax.shape}, {amax.shape}")
    if not (np.all(np.isfinite(q0)) and np.all(np.isfinite(q1))):
        raise InputError("q0 and q1 must be finite")
    if np.any(vmax <= 0) or np.any(amax <= 0):
        raise InputError(f"vmax and amax must be > 0, got {vmax.tolist()} and {amax.tolist()}")
    dq = np.abs(q1 - q0)
    moving = dq > 1e-12
    if not np.any(moving):
        return TrapezoidProfile(q0, q1, 0.0, 0.0, 0.0)
    vs = float(np.min(vmax[moving] / dq[moving]))
    as_ = float(np.min(amax[moving] / dq[moving]))
    if vs * vs / as_ >= 1.0:  # triangular: never reaches vs
        ta = math.sqrt(1.0 / as_)
        return TrapezoidProfile(q0, q1, ta, 2 * ta, as_ * ta)
    ta = vs / as_
    return TrapezoidProfile(q0, q1, ta, 2 * ta + (1.0 - vs * ta) / vs, vs)


def check_path(geom: RobotGeometry, q0, q1, *, n: int = 64) -> str | None:
    """Why the straight joint-space path from ``q0`` to ``q1`` is not safe, or None.

    Checks ``n`` evenly spaced configurations: each stage assembled, joints within limits,
    and every stage's inverse condition number above the geometry's threshold.

    Parameters
    ----------
    geom : RobotGeometry
        The robot's geometry.
    q0, q1 : array_like, shape (5,)
        Start and end joints (rad x4, mm).
    n : int
        Number of configurations checked along the path, ends included.

    Returns
    -------
    str or None
        The first problem and where on the path (percent of the move); None when safe.

    Examples
    --------
    >>> from ctbot.robot.kinematics import builtin_geometry, home_joints, ik
    >>> g = builtin_geometry()
    >>> q0 = home_joints(g)
    >>> check_path(g, q0, ik(g, [5.0, -3.0, -5.0], [0.1, 0.05, 1.0])) is None
    True
    >>> q1 = q0.copy(); q1[4] = g.joint_max[4] + 10.0
    >>> check_path(g, q0, q1)  # doctest: +ELLIPSIS
    'the path violates a joint limit at ...% of the move'
    """
    q0, q1 = np.asarray(q0, float), np.asarray(q1, float)
    s = np.linspace(0.0, 1.0, n)[:, None]
    Q = q0 + s * (q1 - q0)
    entry, _ = fk(geom, Q)
    bad = ~np.all(np.isfinite(entry), axis=1)
    if np.any(bad):
        return f"the path leaves the assembled workspace at {100 * s[np.argmax(bad), 0]:.0f}% of the move"
    jm = joint_margins(geom, Q)
    if np.any(jm < -1e-9):
        i = int(np.argmax(np.any(jm < -1e-9, axis=1)))
        return f"the path violates a joint limit at {100 * s[i, 0]:.0f}% of the move"
    sm = singularity_measure(geom, Q)
    if np.any(sm < geom.min_inverse_condition):
        i = int(np.argmax(sm < geom.min_inverse_condition))
        return (f"the path passes too close to a singularity (inverse condition {sm[i]:.3f}) at "
                f"{100 * s[i, 0]:.0f}% of the move")
    return None
