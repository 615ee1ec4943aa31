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

    Parameters
    ----------
    T : array_like, shape (4, 4)
        A candidate ``<to>_T_<from>`` transform (translation in mm).
    tol : float
        Bound on ``max |RᵀR − I|``; 1e-6 for float64 poses, ~1e-4 for float32 on a wire.

    Returns
    -------
    str or None
        The problem, as the end of a sentence; None when ``T`` is rigid.

    Examples
    --------
    >>> import numpy as np
    >>> c, s = np.cos(0.3), np.sin(0.3)
    >>> rigid_problem([[c, -s, 0, 5], [s, c, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]) is None
    True
    >>> rigid_problem(np.eye(3))
    'must have shape (4, 4), got (3, 3)'
    >>> rigid_problem(np.diag([1.0, 1, 1, 2]))
    'must be a rigid transform: the last row must be [0, 0, 0, 1], got [0.0, 0.0, 0.0, 2.0]'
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
    """``T`` as a float (4, 4) array, or ``error`` naming ``name`` and what is wrong.

    Parameters
    ----------
    T : array_like, shape (4, 4)
        A ``<to>_T_<from>`` transform (translation in mm).
    name : str
        The transform's name as the message should show it (``"patient_T_fid"``).
    tol : float
        Orthonormality tolerance, as in :func:`rigid_problem`.
    error : type of Exception
        The exception raised when ``T`` is not rigid.

    Returns
    -------
    numpy.ndarray, shape (4, 4)
        ``T`` as float64.

    Raises
    ------
    error
        :class:`~ctbot.errors.InputError` by default, the message naming ``name``.

    Examples
    --------
    >>> as_rigid([[1, 0, 0, 2], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "base_T_fid")[:3, 3].tolist()
    [2.0, 0.0, 0.0]
    >>> as_rigid([[1, 0], [0, 1]], "base_T_fid")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `base_T_fid` must have shape (4, 4), got (2, 2)
    """
    problem = rigid_problem(T, tol=tol)
    if problem is not None:
        raise error(f"`{name}` {problem}")
    return np.asarray(T, float)


def invert(T) -> np.ndarray:
    """Inverse of a rigid 4 × 4 transform (``a_T_b`` → ``b_T_a``), exact for rigid input.

    Uses ``Rᵀ`` and ``−Rᵀt`` rather than a general matrix inverse.

    Parameters
    ----------
    T : array_like, shape (4, 4)
        A rigid ``a_T_b`` (translation in mm); not checked for rigidity.

    Returns
    -------
    numpy.ndarray, shape (4, 4)
        ``b_T_a``.

    Examples
    --------
    >>> import numpy as np
    >>> c, s = np.cos(0.7), np.sin(0.7)
    >>> patient_T_fid = np.array([[c, -s, 0, 10.0], [s, c, 0, -4.0], [0, 0, 1, 2.5], [0, 0, 0, 1]])
    >>> bool(np.allclose(invert(patient_T_fid) @ patient_T_fid, np.eye(4)))
    True
    """
    T = np.asarray(T, float)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def read_json(path, what: str = "JSON file", *, error: type[Exception] = InputError) -> Any:
    """Parse a JSON file, or raise ``error`` saying which file and what is wrong with it.

    Parameters
    ----------
    path : str or os.PathLike
        The file (UTF-8).
    what : str
        The file's role in the messages ("design file", "pose file", ...).
    error : type of Exception
        The exception raised for a missing, unreadable or invalid file.

    Returns
    -------
    object
        The parsed JSON value.

    Raises
    ------
    error
        :class:`~ctbot.errors.InputError` by default: not found, unreadable, or not JSON
        (with line and column).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> d = pathlib.Path(tempfile.mkdtemp())
    >>> (d / "ok.json").write_text('{"name": "cube"}')
    16
    >>> read_json(d / "ok.json")
    {'name': 'cube'}
    >>> (d / "bad.json").write_text('{"name": }')
    10
    >>> read_json(d / "bad.json", "design file")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: ...bad.json: not valid JSON: Expecting value at line 1 column 10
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
    (a simulator sidecar, a ``ctbot register --json`` line).

    Parameters
    ----------
    path : str or os.PathLike
        The JSON file.
    key : str
        The key of the 4 × 4 matrix when the file holds an object.

    Returns
    -------
    numpy.ndarray, shape (4, 4)
        The rigid pose (translation in mm), as named by ``key``.

    Raises
    ------
    ctbot.errors.InputError
        The file is missing or not JSON, the key is absent, or the matrix is not rigid.

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "line.json"
    >>> T = [[1, 0, 0, 3], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    >>> _ = p.write_text(json.dumps({"status": "ok", "patient_T_fid": T}))
    >>> read_pose_json(p)[:3, 3].tolist()
    [3.0, 0.0, 0.0]
    >>> read_pose_json(p, "patient_T_base")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: ...line.json: expected key 'patient_T_base' (a 4x4 matrix)
    """
    data = read_json(path, "pose file")
    if isinstance(data, dict):
        if key not in data:
            raise InputError(f"{path}: expected key '{key}' (a 4x4 matrix)")
        data = data[key]
    return as_rigid(data, key)


def check_wire_frame(frame: str) -> str:
    """``frame`` upper-cased if it is one of :data:`WIRE_FRAMES`, else :class:`InputError`.

    Parameters
    ----------
    frame : str
        ``"RAS"`` or ``"LPS"``, any case.

    Returns
    -------
    str
        The frame, upper case.

    Raises
    ------
    ctbot.errors.InputError
        For any other frame.

    Examples
    --------
    >>> check_wire_frame("ras")
    'RAS'
    >>> check_wire_frame("RAI")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: the wire frame must be one of RAS, LPS, got 'RAI'
    """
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
    """Inverse of :func:`patient_to_wire`: a transform received in ``frame`` → ``lps_T_x``.

    Parameters
    ----------
    frame_T_x : array_like, shape (4, 4)
        Maps ``x`` coordinates to ``frame`` coordinates (mm), as received.
    frame : {"RAS", "LPS"}
        The frame of the wire.

    Returns
    -------
    numpy.ndarray, shape (4, 4)
        ``patient_T_x`` (patient = LPS).

    Examples
    --------
    >>> import numpy as np
    >>> ras_T_x = np.eye(4); ras_T_x[:3, 3] = [-18.0, 70.0, 49.0]
    >>> wire_to_patient(ras_T_x)[:3, 3].tolist()
    [18.0, -70.0, 49.0]
    >>> wire_to_patient(ras_T_x, "LPS")[:3, 3].tolist()
    [-18.0, 70.0, 49.0]
    """
    return patient_to_wire(frame_T_x, frame)  # F is its own inverse


def check_point(value, what: str, *, unit: str = "mm", error: type[Exception] = InputError) -> np.ndarray:
    """``value`` as a float array of shape (3,), or ``error`` saying what came instead.

    The one validator of "3 finite numbers" at ctbot's boundaries, in the manner of
    scikit-image's ``check_nD``.

    Parameters
    ----------
    value : array_like, shape (3,) or (1, 3) or (3, 1)
        A point or vector, in the frame and unit that ``unit`` states.
    what : str
        The value as the message should name it (``"`entry_patient`"``, ``"markup point 'target'"``).
    unit : str
        The unit (with its frame) shown in the message.
    error : type of Exception
        The exception raised for a bad value.

    Returns
    -------
    numpy.ndarray, shape (3,)

    Raises
    ------
    error
        :class:`~ctbot.errors.InputError` by default: wrong size, not numbers, NaN or infinite.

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
        Vectors (any frame and unit; the matrix keeps them).

    Returns
    -------
    numpy.ndarray, shape (..., 3, 3)
        Antisymmetric: ``skew(v).T == -skew(v)``.

    Raises
    ------
    ctbot.errors.InputError
        When the last axis is not of length 3.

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
