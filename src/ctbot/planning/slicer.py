"""3D Slicer interop: ITK transform files and Markups JSON (OpenIGTLink: :mod:`ctbot.net.slicer_igtl`).

**ITK transform (.tfm).** ITK files are in LPS (the DICOM patient frame, which is ctbot's
``patient`` frame: no sign flip is needed on our side) and in the *resampling*
convention: the stored transform maps points of the fixed space to the moving space.
Slicer reads such a file into a transform node as its "from parent" transform and
converts LPS ↔ RAS itself (Slicer docs, *Developer guide → Transforms → Transform files*;
``vtkITKTransformConverter``). To make the registration show up as a node whose "to
parent" maps the fiducial's frame into the patient — so that a model of the fiducial
in ``fid`` coordinates (LPS-declared) placed under it lands on the rods in the CT — the
file holds the *inverse*, ``fid_T_patient``, as an ``AffineTransform_double_3_3``
(9 matrix entries row by row, 3 translation, fixed parameters = centre 0 0 0).
:func:`write_itk_transform` writes that text format directly (no dependency), and
:func:`read_itk_transform` reads it back; the tests check both against SimpleITK.

**Markups (.mrk.json).** Slicer's markups schema v1.0.3: ``{"@schema": URL, "markups":
[{"type": "Fiducial" | "Line" | ..., "coordinateSystem": "LPS", "coordinateUnits":
"mm", "controlPoints": [{"id", "label", "position": [x, y, z], "orientation": 9
numbers, "selected", "locked", "visibility", "positionStatus": "defined"}]}]}``. ctbot
writes positions in LPS (``coordinateSystem: "LPS"``), which Slicer converts on load.

Examples
--------
>>> import numpy as np, tempfile, os
>>> T = np.eye(4); T[:3, 3] = [10.0, -20.0, 30.0]
>>> path = os.path.join(tempfile.mkdtemp(), "reg.tfm")
>>> write_itk_transform(path, T)
>>> bool(np.allclose(read_itk_transform(path), T))
True
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from ctbot.errors import InputError
from ctbot.transforms import LPS_TO_RAS, as_rigid, check_point

__all__ = ["MARKUPS_SCHEMA", "LPS_TO_RAS", "write_itk_transform", "read_itk_transform", "markups_document",
           "plan_markups", "spots_markups", "write_markups"]

log = logging.getLogger(__name__)

MARKUPS_SCHEMA = ("https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
                  "Resources/Schema/markups-schema-v1.0.3.json#")


def write_itk_transform(path, patient_T_fid) -> None:
    """Write the registration as an ITK text transform file that 3D Slicer loads.

    Parameters
    ----------
    path : str or Path
        Output file (``.tfm`` or ``.txt``).
    patient_T_fid : array_like, shape (4, 4)
        Registration, LPS, mm. The file stores its inverse (ITK's resampling convention);
        Slicer's node then has ``patient_T_fid`` as its "to parent" transform.

    Raises
    ------
    InputError
        ``patient_T_fid`` is not rigid.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "reg.tfm"
    >>> T = np.eye(4); T[:3, 3] = [10.0, -20.0, 30.0]
    >>> write_itk_transform(p, T)
    >>> p.read_text().splitlines()[3]
    'Parameters: 1.0 0.0 0.0 0.0 1.0 0.0 0.0 0.0 1.0 -10.0 20.0 -30.0'
    """
    T = as_rigid(patient_T_fid, "patient_T_fid")
    inv = np.linalg.inv(T)
    params = list(inv[:3, :3].reshape(-1)) + list(inv[:3, 3])
    text = ("#Insight Transform File V1.0\n"
            "#Transform 0\n"
            "Transform: AffineTransform_double_3_3\n"
            f"Parameters: {' '.join(repr(float(v)) for v in params)}\n"
            "FixedParameters: 0 0 0\n")
    Path(path).write_text(text, encoding="ascii")
    log.info("wrote ITK transform %s", path)


def read_itk_transform(path) -> np.ndarray:
    """Read an affine ITK text transform written by :func:`write_itk_transform` (or Slicer).

    Returns the "to parent" transform, i.e. ``patient_T_fid`` (4x4, LPS). Handles a
    non-zero centre (FixedParameters).

    Parameters
    ----------
    path : str or Path
        An ITK text transform file (``AffineTransform_double_3_3``).

    Returns
    -------
    ndarray, shape (4, 4)
        ``patient_T_fid``, mm.

    Raises
    ------
    InputError
        Unreadable file, another transform type, or malformed parameters.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from ctbot.transforms import skew
    >>> from scipy.linalg import expm
    >>> T = np.eye(4); T[:3, :3] = expm(skew([0.1, -0.2, 0.3])); T[:3, 3] = [10.0, -20.0, 30.0]
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "reg.tfm"
    >>> write_itk_transform(p, T)
    >>> bool(np.allclose(read_itk_transform(p), T))
    True
    """
    try:
        lines = Path(path).read_text(encoding="ascii").splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ITK transform file: {e}") from None
    kv = {}
    for ln in lines:
        if ":" in ln and not ln.startswith("#"):
            k, v = ln.split(":", 1)
            kv.setdefault(k.strip(), v.strip())
    kind = kv.get("Transform", "")
    if not kind.startswith(("AffineTransform_", "MatrixOffsetTransformBase_")):
        raise InputError(f"{path}: expected an AffineTransform_double_3_3, got {kind!r}")
    try:
        p = np.array(kv["Parameters"].split(), float)
        c = np.array(kv.get("FixedParameters", "0 0 0").split(), float)
    except (KeyError, ValueError):
        raise InputError(f"{path}: malformed Parameters/FixedParameters") from None
    if p.shape != (12,) or c.shape != (3,):
        raise InputError(f"{path}: expected 12 parameters and a 3-D centre, got {p.size} and {c.size}")
    A = p[:9].reshape(3, 3)
    t = p[9:] + c - A @ c
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = A, t
    return np.linalg.inv(M)


def _point(label, p, idx, description=""):
    p = check_point(p, f"markup point {label!r}", unit="mm, LPS")
    return {"id": str(idx), "label": label, "description": description, "associatedNodeID": "",
            "position": [float(v) for v in p], "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
            "selected": True, "locked": True, "visibility": True, "positionStatus": "defined"}


def _markup(kind, name, points, color=(1.0, 0.5, 0.5)):
    return {"type": kind, "name": name, "coordinateSystem": "LPS", "coordinateUnits": "mm", "locked": True,
            "fixedNumberOfControlPoints": kind == "Line", "labelFormat": "%N-%d", "controlPoints": points,
            "measurements": [],
            "display": {"visibility": True, "opacity": 1.0, "color": list(color), "selectedColor": list(color),
                        "propertiesLabelVisibility": True, "pointLabelsVisibility": True, "textScale": 3.0,
                        "glyphType": "Sphere3D", "glyphScale": 1.0, "glyphSize": 3.0, "useGlyphScale": True,
                        "lineThickness": 0.2}}


def markups_document(markups: list[dict]) -> dict:
    """A Markups JSON document (schema v1.0.3) holding the given markups.

    Parameters
    ----------
    markups : list of dict
        Markup nodes, as :func:`plan_markups` or :func:`spots_markups` make them.

    Returns
    -------
    dict
        ``{"@schema": ..., "markups": [...]}``.

    Examples
    --------
    >>> doc = markups_document(spots_markups([[1.0, 2.0, 3.0]]))
    >>> doc["@schema"].endswith("markups-schema-v1.0.3.json#"), len(doc["markups"])
    (True, 1)
    """
    return {"@schema": MARKUPS_SCHEMA, "markups": list(markups)}


def plan_markups(plan) -> list[dict]:
    """Markups for a :class:`~ctbot.planning.trajectory.Plan`: entry/target points and the trajectory line (LPS).

    Parameters
    ----------
    plan : Plan
        A planned trajectory (its ``entry_patient``, ``target_patient``, ``alternative``).

    Returns
    -------
    list of dict
        A Fiducial markup (entry, target) and a Line markup, plus a Line for the
        alternative when there is one; coordinates LPS, mm.

    Examples
    --------
    >>> from ctbot.planning.trajectory import plan_trajectory
    >>> plan = plan_trajectory([0, 0, 0], [5, 3, 80], np.eye(4), np.diag([1e-6] * 3 + [0.01] * 3), base_T_fid=np.eye(4))
    >>> m = plan_markups(plan)
    >>> [x["type"] for x in m], m[0]["coordinateSystem"], m[0]["controlPoints"][1]["position"]
    (['Fiducial', 'Line'], 'LPS', [5.0, 3.0, 80.0])
    """
    E, X = plan.entry_patient, plan.target_patient
    pts = _markup("Fiducial", "ctbot plan", [_point("entry", E, 1, "skin entry point"),
                                             _point("target", X, 2, "target")], (0.2, 0.9, 0.2))
    line = _markup("Line", "ctbot trajectory", [_point("entry", E, 1), _point("target", X, 2)], (0.9, 0.9, 0.2))
    out = [pts, line]
    if plan.alternative is not None:
        a = plan.alternative
        out.append(_markup("Line", "ctbot alternative trajectory",
                           [_point("entry", a.entry_patient, 1), _point("target", a.target_patient, 2)],
                           (0.9, 0.4, 0.1)))
    return out


def spots_markups(points_patient, labels=None, name: str = "ctbot spots") -> list[dict]:
    """A Fiducial markup of detected spots (patient LPS, mm), labelled by rod id when known.

    Parameters
    ----------
    points_patient : array_like, shape (N, 3)
        Spot centres, patient (LPS), mm.
    labels : list of str, optional
        N labels (rod ids); default ``spot-1``, ``spot-2``, ...
    name : str
        The markup node's name.

    Returns
    -------
    list of dict
        One Fiducial markup.

    Raises
    ------
    InputError
        ``labels`` of the wrong length.

    Examples
    --------
    >>> m = spots_markups([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]], labels=["a", "b"])
    >>> [(p["label"], p["position"]) for p in m[0]["controlPoints"]]
    [('a', [1.0, 2.0, 3.0]), ('b', [4.0, 5.0, 6.0])]
    >>> spots_markups([[1.0, 2.0, 3.0]], labels=["a", "b"])
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `labels` must have 1 entries, got 2
    """
    P = np.asarray(points_patient, float).reshape(-1, 3) if np.size(points_patient) else np.zeros((0, 3))
    labels = labels or [f"spot-{i + 1}" for i in range(len(P))]
    if len(labels) != len(P):
        raise InputError(f"`labels` must have {len(P)} entries, got {len(labels)}")
    return [_markup("Fiducial", name, [_point(str(lab), p, i + 1) for i, (lab, p) in enumerate(zip(labels, P))],
                    (0.3, 0.6, 1.0))]


def write_markups(path, markups: list[dict]) -> None:
    """Write a ``.mrk.json`` file Slicer opens (drag and drop, or ``slicer.util.loadMarkups``).

    Parameters
    ----------
    path : str or Path
        Output file (``.mrk.json``).
    markups : list of dict
        Markup nodes (:func:`plan_markups`, :func:`spots_markups`).

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "spots.mrk.json"
    >>> write_markups(p, spots_markups([[1.0, 2.0, 3.0]]))
    >>> json.loads(p.read_text())["markups"][0]["controlPoints"][0]["position"]
    [1.0, 2.0, 3.0]
    """
    Path(path).write_text(json.dumps(markups_document(markups), indent=2), encoding="utf-8")
    log.info("wrote markups %s", path)
