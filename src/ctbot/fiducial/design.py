"""Fiducial designs: rods as bounded segments and as Plücker lines.

A design is a set of straight metal rods fixed in a plastic body. Each rod is a
segment from ``start`` to ``end`` (mm, ``fid`` frame) with a diameter. As a line,
rod *i* has the Plücker coordinates (paper Eq. 7)

    y_i = (end - start) / |end - start|       (unit direction)
    w_i = y_i x p                              (moment, for any point p on the line)

so that ``w_i . p = 0`` and ``|w_i|`` is the distance from the ``fid`` origin to the
line. The file format is fixed by ``shared/CONVENTIONS.md``::

    {"name": "ctbot-cube",
     "rods": [{"id": "a", "start": [0, 0, 0], "end": [0, 30, 40], "diameter": 1.0}, ...],
     "base_T_fid": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}

Examples
--------
>>> d = builtin_design("ctbot-cube")
>>> d.name, len(d.rods)
('ctbot-cube', 6)
>>> import numpy as np
>>> bool(np.allclose(np.einsum("ij,ij->i", d.moments, d.starts), 0.0))
True
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ctbot.errors import DesignError
from ctbot.schemas import DesignFile, parse
from ctbot.transforms import as_rigid, invert, read_json

__all__ = [
    "DEFAULT_DESIGN",
    "Rod",
    "Design",
    "load_design",
    "builtin_design",
    "builtin_names",
    "design_from_dict",
    "design_from_model",
    "plucker",
]


def plucker(start, end) -> tuple[np.ndarray, np.ndarray]:
    """Plücker coordinates of the line through ``start`` and ``end``.

    Parameters
    ----------
    start, end : array_like, shape (3,) or (N, 3)
        Points on the line, mm.

    Returns
    -------
    y : ndarray, shape like ``start``
        Unit direction, from ``start`` towards ``end``.
    w : ndarray, shape like ``start``
        Moment ``y x start`` (mm).

    Examples
    --------
    >>> y, w = plucker([1.0, 0, 0], [1.0, 0, 2])
    >>> y.tolist(), w.tolist()
    ([0.0, 0.0, 1.0], [0.0, 1.0, 0.0])
    """
    p = np.asarray(start, float)
    q = np.asarray(end, float)
    d = q - p
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    y = d / n
    return y, np.cross(y, p)


@dataclass(frozen=True)
class Rod:
    """One rod: a bounded segment in the ``fid`` frame (mm).

    Attributes
    ----------
    id : str
        The rod's id, unique in its design.
    start, end : ndarray, shape (3,)
        End points, ``fid`` frame, mm.
    diameter : float
        mm.

    Examples
    --------
    >>> r = Rod("a", np.array([0.0, 0, 0]), np.array([0.0, 30, 40]))
    >>> r.length, r.direction.tolist(), float(r.moment @ r.start)
    (50.0, [0.0, 0.6, 0.8], 0.0)
    """

    id: str
    start: np.ndarray
    end: np.ndarray
    diameter: float = 1.0

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.end - self.start))

    @property
    def direction(self) -> np.ndarray:
        return (self.end - self.start) / self.length

    @property
    def moment(self) -> np.ndarray:
        return np.cross(self.direction, self.start)


def _frozen(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Design:
    """A fiducial design: rods (bounded segments) plus its mounting on the robot.

    Array properties (``starts``, ``ends``, ``directions``, ``moments``) stack the rods in
    order, shape (M, 3), ``fid`` frame, mm; ``lengths`` and ``diameters`` are (M,), mm.
    They are computed once and read-only.

    Attributes
    ----------
    name : str
        The design's name.
    rods : tuple of Rod
        M >= 4 rods (checked by :class:`~ctbot.schemas.DesignFile`).
    base_T_fid : ndarray, shape (4, 4)
        Mounting on the robot base (mm); identity by default.
    body_size : ndarray, shape (3,), optional
        Extent of the plastic body, mm.
    body_origin : ndarray, shape (3,), optional
        Corner of the body, ``fid``, mm.

    Examples
    --------
    An axial slice at z = 20 mm crosses each of the cube's rods where the rod is at that height:

    >>> d = builtin_design("ctbot-cube")
    >>> fid_T_slice = np.eye(4); fid_T_slice[2, 3] = 20.0
    >>> xy, inside, lam = d.intersect_plane(fid_T_slice)
    >>> p = d.starts + lam[:, None] * d.directions
    >>> bool(np.allclose(p[inside, 2], 20.0)), bool(np.allclose(p[inside, :2], xy[inside]))
    (True, True)
    >>> design_from_dict(d.to_dict()).ids == d.ids
    True
    """

    name: str
    rods: tuple[Rod, ...]
    base_T_fid: np.ndarray = field(default_factory=lambda: np.eye(4))
    body_size: np.ndarray | None = None  # optional (3,) mm extent of the plastic body
    body_origin: np.ndarray | None = None  # optional (3,) mm corner of the body

    # The arrays are computed once per design (a design is immutable) and read-only, so
    # that the registration's inner loops can use them freely.
    @cached_property
    def ids(self) -> list[str]:
        return [r.id for r in self.rods]

    @cached_property
    def starts(self) -> np.ndarray:
        return _frozen(np.array([r.start for r in self.rods]))

    @cached_property
    def ends(self) -> np.ndarray:
        return _frozen(np.array([r.end for r in self.rods]))

    @cached_property
    def directions(self) -> np.ndarray:
        return _frozen(plucker(self.starts, self.ends)[0])

    @cached_property
    def moments(self) -> np.ndarray:
        return _frozen(plucker(self.starts, self.ends)[1])

    @cached_property
    def lengths(self) -> np.ndarray:
        return _frozen(np.linalg.norm(self.ends - self.starts, axis=1))

    @cached_property
    def diameters(self) -> np.ndarray:
        return _frozen(np.array([r.diameter for r in self.rods]))

    def body_box(self) -> tuple[np.ndarray, np.ndarray]:
        """Corner and size (mm, ``fid``) of the plastic body; the rods' bounding box if unset."""
        if self.body_size is not None:
            origin = self.body_origin if self.body_origin is not None else np.zeros(3)
            return np.asarray(origin, float), np.asarray(self.body_size, float)
        pts = np.vstack([self.starts, self.ends])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        return lo, hi - lo

    def centre(self) -> np.ndarray:
        """Centre of the body box, mm, ``fid`` frame."""
        lo, size = self.body_box()
        return lo + size / 2

    def to_dict(self) -> dict[str, Any]:
        """The design as the JSON object of CONVENTIONS.md."""
        out: dict[str, Any] = {
            "name": self.name,
            "rods": [
                {"id": r.id, "start": r.start.tolist(), "end": r.end.tolist(), "diameter": r.diameter}
                for r in self.rods
            ],
            "base_T_fid": np.asarray(self.base_T_fid).tolist(),
        }
        if self.body_size is not None:
            out["body"] = {
                "origin": (self.body_origin if self.body_origin is not None else np.zeros(3)).tolist(),
                "size": np.asarray(self.body_size).tolist(),
            }
        return out

    def intersect_plane(self, fid_T_slice) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Where the rods cross the slice plane z = 0 (paper Eq. 10).

        Parameters
        ----------
        fid_T_slice : array_like, shape (4, 4)
            Pose of the slice frame in the ``fid`` frame.

        Returns
        -------
        xy_slice : ndarray, shape (M, 2)
            Crossing points in slice coordinates (mm); NaN for rods parallel to the plane.
        inside : ndarray of bool, shape (M,)
            True where the crossing lies within the rod's extent (0 <= lambda <= length),
            i.e. where the rod makes a spot.
        lam : ndarray, shape (M,)
            Distance along each rod from its start to the crossing, mm.
        """
        T = as_rigid(fid_T_slice, "fid_T_slice", error=DesignError)
        slice_T_fid = invert(T)
        R, t = slice_T_fid[:3, :3], slice_T_fid[:3, 3]
        p = self.starts @ R.T + t  # rod starts in slice frame
        d = self.directions @ R.T
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = -p[:, 2] / d[:, 2]
            xy = p[:, :2] + lam[:, None] * d[:, :2]
        xy[~np.isfinite(lam)] = np.nan  # a rod parallel to the plane: no crossing
        inside = np.isfinite(lam) & (lam >= 0) & (lam <= self.lengths)
        return xy, inside, lam


def design_from_model(model: DesignFile, source: str = "design") -> Design:
    """Build a :class:`Design` from a validated :class:`~ctbot.schemas.DesignFile`.

    Parameters
    ----------
    model : DesignFile
        The validated file.
    source : str
        Where it came from: its stem names a design that has no ``name``.

    Returns
    -------
    Design

    Examples
    --------
    >>> from ctbot.schemas import DesignFile
    >>> rods = [{"start": [i, 0, 0], "end": [0, i, 40]} for i in range(1, 5)]
    >>> d = design_from_model(DesignFile.model_validate({"rods": rods}), "four.json")
    >>> d.name, d.ids, d.diameters.tolist()
    ('four', ['0', '1', '2', '3'], [1.0, 1.0, 1.0, 1.0])
    """
    name = model.name if model.name is not None else (Path(source).stem if source != "design" else "design")
    rods = tuple(Rod(rid, np.array(r.start), np.array(r.end), r.diameter) for rid, r in zip(model.ids, model.rods))
    body = model.body
    return Design(name, rods, np.array(model.base_T_fid),
                  None if body is None else np.array(body.size), None if body is None else np.array(body.origin))


def design_from_dict(data: Any, source: str = "design") -> Design:
    """Validate a design JSON object (:class:`~ctbot.schemas.DesignFile`) and build a :class:`Design`.

    Parameters
    ----------
    data : dict
        The design object of CONVENTIONS.md: ``name``, ``rods`` (``start``/``end`` in mm,
        ``fid`` frame; ``diameter`` mm), optional ``base_T_fid`` and ``body``.
    source : str
        Its name in messages (a path, "built-in design ...").

    Returns
    -------
    Design

    Raises
    ------
    DesignError
        Naming the file, the field (``rods[3].start``) and the problem: missing keys,
        fewer than 4 rods, zero-length, duplicate or non-finite rods, duplicate ids, bad
        ``base_T_fid``.

    Examples
    --------
    >>> rods = [{"id": k, "start": [i, 0, 0], "end": [0, i, 40]} for i, k in enumerate("abcd", 1)]
    >>> design_from_dict({"name": "four", "rods": rods}).lengths.shape
    (4,)
    >>> design_from_dict({"rods": rods[:3]}, "my.json")
    Traceback (most recent call last):
    ...
    ctbot.errors.DesignError: my.json: rods: a design needs at least 4 rods, got 3
    >>> design_from_dict({"rods": rods[:3] + [dict(rods[3], end=[1, "x", 2])]}, "my.json")
    Traceback (most recent call last):
    ...
    ctbot.errors.DesignError: my.json: rods[3].end: must be 3 numbers [x, y, z] in mm, got [1, 'x', 2]
    """
    return design_from_model(parse(DesignFile, data, source, what="a design", error=DesignError), source)


#: The fiducial used when none is named: six 1 mm rods over the faces of a 30 x 30 x 40 mm
#: block, its worst-case Cramér-Rao error 80 mm away 3.2x smaller (median 1.7x) than the
#: hyperboloid ``ctbot-cube`` it replaced, spots >= 8.3 mm apart instead of 4.4 mm
#: (docs/registration.md, "Why the default fiducial changed"); ``ctbot-cube`` stays built in.
DEFAULT_DESIGN = "ctbot-facecube"


def builtin_names() -> list[str]:
    """Names of the designs shipped with ctbot.

    Returns
    -------
    list of str
        Sorted.

    Examples
    --------
    >>> DEFAULT_DESIGN in builtin_names(), "ctbot-cube" in builtin_names()
    (True, True)
    """
    root = resources.files("ctbot.fiducial") / "builtin"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".json"))


def builtin_design(name: str | None = None) -> Design:
    """A design shipped with ctbot, by name (default :data:`DEFAULT_DESIGN`).

    Parameters
    ----------
    name : str, optional
        One of :func:`builtin_names`.

    Returns
    -------
    Design

    Raises
    ------
    DesignError
        For an unknown name (listing the built-in ones).

    Examples
    --------
    >>> builtin_design().name == DEFAULT_DESIGN
    True
    >>> builtin_design("no-such")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.DesignError: no built-in design 'no-such'; built-in designs: ctbot-cube, ...
    """
    name = DEFAULT_DESIGN if name is None else name
    if name not in builtin_names():
        raise DesignError(f"no built-in design {name!r}; built-in designs: {', '.join(builtin_names())}")
    text = (resources.files("ctbot.fiducial") / "builtin" / f"{name}.json").read_text()
    return design_from_dict(json.loads(text), source=f"built-in design {name}")


def load_design(source: str | Path | Design | None = None) -> Design:
    """Load a design from a JSON file path, a built-in name, or pass a Design through.

    Parameters
    ----------
    source : str or Path or Design or None
        A design file, a built-in name, a design (returned as is), or ``None`` for the
        built-in default, :data:`DEFAULT_DESIGN`.

    Returns
    -------
    Design

    Raises
    ------
    DesignError
        The file is missing, not JSON, or not a valid design.

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "mine.json"
    >>> _ = p.write_text(json.dumps(builtin_design("ctbot-cube").to_dict() | {"name": "mine"}))
    >>> load_design(p).name, load_design("ctbot-cube").name, load_design().name == DEFAULT_DESIGN
    ('mine', 'ctbot-cube', True)
    """
    if source is None:
        return builtin_design()
    if isinstance(source, Design):
        return source
    s = str(source)
    path = Path(s)
    if not path.exists():
        if s in builtin_names():
            return builtin_design(s)
        raise DesignError(
            f"design file not found: {s} (built-in designs: {', '.join(builtin_names())})"
        )
    data = read_json(path, "design file", error=DesignError)
    return design_from_dict(data, source=s)
