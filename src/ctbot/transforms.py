"""Rigid transforms (4 × 4, ``<to>_T_<from>``) and JSON files: the checks every layer shares.

Examples
--------
>>> import numpy as np
>>> T = np.eye(4); T[:3, 3] = [1.0, 2.0, 3.0]
>>> invert(T)[:3, 3].tolist()
[-1.0, -2.0, -3.0]
>>> rigid_problem(np.diag([2.0, 1, 1, 1]))
'must be a rigid transform: the rotation part is not orthonormal (|R^T R - I| = 3)'
>>> as_rigid(np.diag([1.0, 1, -1, 1]), "patient_T_fid")
Traceback (most recent call last):
...
ctbot.errors.InputError: `patient_T_fid` must be a rigid transform: the rotation part is a reflection (det < 0)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from ctbot.errors import InputError

__all__ = ["rigid_problem", "as_rigid", "invert", "read_json", "read_pose_json", "LPS_TO_RAS", "WIRE_FRAMES",
           "check_wire_frame", "patient_to_wire", "wire_to_patient", "check_point", "skew"]

#: ``F = diag(-1, -1, 1, 1)``: ``p_ras = F @ p_lps`` (and back: F is its own inverse)
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])
#: the frames a transform whose target is the patient can be expressed in at an edge
WIRE_FRAMES = ("RAS", "LPS")


def rigid_problem(T, *, tol: float = 1e-6) -> str | None:
    """Why ``T`` is not a rigid 4 × 4 transform (rotation, det +1, last row [0 0 0 1]), or None.

    The answer completes a sentence about the matrix: "`patient_T_fid` <answer>".
    ``tol`` bounds ``max |RᵀR − I|``; 1e-6 for float64 poses, ~1e-4 for float32 on a wire.
    """
    try:
        A = np.asarray(T, float)
    except (TypeError, ValueError):
        return "must be a 4x4 matrix of numbers"
    if A.shape != (4, 4):
        return f"must have shape (4, 4), got {A.shape}"
    if not np.all(np.isfinite(A)):
        return "contains NaN or infinite values"
    rigid = "must be a rigid transform: "
    if np.abs(A[3] - [0, 0, 0, 1]).max() > 1e-9:
        return rigid + f"the last row must be [0, 0, 0, 1], got {A[3].tolist()}"
    R = A[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol:
        return rigid + f"the rotation part is not orthonormal (|R^T R - I| = {err:.2g})"
    if np.linalg.det(R) < 0:
        return rigid + "the rotation part is a reflection (det < 0)"
    return None


def as_rigid(T, name: str, *, tol: float = 1e-6, error: type[Exception] = InputError) -> np.ndarray:
    """``T`` as a float (4, 4) array, or ``error`` naming ``name`` and what is wrong."""
    problem = rigid_problem(T, tol=tol)
    if problem is not None:
        raise error(f"`{name}` {problem}")
    return np.asarray(T, float)


def invert(T) -> np.ndarray:
    """Inverse of a rigid 4 × 4 transform (``a_T_b`` → ``b_T_a``), exact for rigid input."""
    T = np.asarray(T, float)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def read_json(path, what: str = "JSON file", *, error: type[Exception] = InputError) -> Any:
    """Parse a JSON file, or raise ``error`` saying which file and what is wrong with it.

    ``what`` names the file's role in the messages ("design file", "pose file", ...).
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise error(f"{what} not found: {p}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{p}: cannot read {what}: {e}") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise error(f"{p}: not valid JSON: {e.msg} at line {e.lineno} column {e.colno}") from None


def read_pose_json(path, key: str = "patient_T_fid") -> np.ndarray:
    """A rigid pose from a JSON file: a bare 4 × 4 matrix, or an object holding it under ``key``
    (a simulator sidecar, a ``ctbot register --json`` line)."""
    data = read_json(path, "pose file")
    if isinstance(data, dict):
        if key not in data:
            raise InputError(f"{path}: expected key '{key}' (a 4x4 matrix)")
        data = data[key]
    return as_rigid(data, key)


def check_wire_frame(frame: str) -> str:
    """``frame`` upper-cased if it is one of :data:`WIRE_FRAMES`, else :class:`InputError`."""
    f = str(frame).upper()
    if f not in WIRE_FRAMES:
        raise InputError(f"the wire frame must be one of {', '.join(WIRE_FRAMES)}, got {frame!r}")
    return f


def patient_to_wire(patient_T_x, frame: str = "RAS") -> np.ndarray:
    """A transform whose target is the (LPS) patient frame, as sent on a wire in ``frame``.

    The one conversion at ctbot's edges (OpenIGTLink, 3D Slicer): ``ras_T_x = F @ lps_T_x``
    with ``F = diag(-1, -1, 1, 1)`` (CONVENTIONS.md, "On the wire"); ``"LPS"`` returns a copy.

    Parameters
    ----------
    patient_T_x : array_like, shape (4, 4)
        Maps ``x`` coordinates to patient LPS coordinates (mm).
    frame : {"RAS", "LPS"}
        The frame of the wire.

    Returns
    -------
    numpy.ndarray, shape (4, 4)
        ``frame_T_x``.

    Examples
    --------
    >>> T = np.eye(4); T[:3, 3] = [18.0, -70.0, 49.0]
    >>> patient_to_wire(T)[:3, 3].tolist()
    [-18.0, 70.0, 49.0]
    >>> wire_to_patient(patient_to_wire(T))[:3, 3].tolist()
    [18.0, -70.0, 49.0]
    """
    M = np.asarray(patient_T_x, float)
    if M.shape != (4, 4):
        raise InputError(f"`patient_T_x` must have shape (4, 4), got {M.shape}")
    return LPS_TO_RAS @ M if check_wire_frame(frame) == "RAS" else M.copy()


def wire_to_patient(frame_T_x, frame: str = "RAS") -> np.ndarray:
    """Inverse of :func:`patient_to_wire`: a transform received in ``frame`` → ``lps_T_x``."""
    return patient_to_wire(frame_T_x, frame)  # F is its own inverse


def check_point(value, what: str, *, unit: str = "mm", error: type[Exception] = InputError) -> np.ndarray:
    """``value`` as a float array of shape (3,), or ``error`` saying what came instead.

    The one validator of "3 finite numbers" at ctbot's boundaries, in the manner of
    scikit-image's ``check_nD``; ``what`` names the value as the message should
    (``"`entry_patient`"``, ``"markup point 'target'"``); ``unit`` (with its frame) is shown.

    Examples
    --------
    >>> check_point([1, 2, 3], "`target_patient`").tolist()
    [1.0, 2.0, 3.0]
    >>> check_point([1, float("nan"), 3], "`target_patient`", unit="mm, patient")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `target_patient` must be 3 finite numbers (mm, patient), got [1.0, nan, 3.0]
    """
    try:
        a = np.asarray(value, float)
    except (TypeError, ValueError):
        raise error(f"{what} must be 3 finite numbers ({unit}), got {value!r:.80}") from None
    a = a.reshape(-1) if a.ndim > 1 and a.size == 3 else a
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise error(f"{what} must be 3 finite numbers ({unit}), got {a.tolist()!r:.80}")
    return a


def skew(v) -> np.ndarray:
    """The cross-product matrix ``[v]×`` (``[v]× u = v × u``), for one vector or a stack.

    Parameters
    ----------
    v : array_like, shape (..., 3)

    Returns
    -------
    numpy.ndarray, shape (..., 3, 3)

    Examples
    --------
    >>> skew([1.0, 2.0, 3.0]) @ np.array([4.0, 5.0, 6.0])
    array([-3.,  6., -3.])
    >>> skew(np.zeros((5, 3))).shape
    (5, 3, 3)
    """
    v = np.asarray(v, float)
    if v.shape[-1:] != (3,):
        raise InputError(f"`v` must have shape (..., 3), got {v.shape}")
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -v[..., 2], v[..., 1]
    out[..., 1, 0], out[..., 1, 2] = v[..., 2], -v[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -v[..., 1], v[..., 0]
    return out
