"""Fiducial sets: several fiducials rigidly mounted on one robot base.

The file format is fixed by ``shared/CONVENTIONS.md``::

    {"name": "base-with-two-cubes",
     "fiducials": [{"design": "ctbot-cube", "base_T_fid": [[...], [...], [...], [0, 0, 0, 1]]},
                   {"design": "path/or/inline design object", "base_T_fid": [[...]]}]}

``design`` is a built-in name, a path relative to the set file, or a design object
inline; an entry's ``base_T_fid`` overrides the design's own (which is used when the
entry has none). The pose registered from a set is ``patient_T_base``.

A set is, for registration, one rigid object: :attr:`FiducialSet.union` is a
:class:`~ctbot.fiducial.design.Design` in the ``base`` frame holding every rod of every
member (ids ``"<member>:<rod>"``, members counted from 1), so that everything that
works on a design (prediction, refinement, the unseen-rod check) works on a set.

Examples
--------
>>> import numpy as np
>>> m2 = np.eye(4); m2[:3, 3] = [60.0, 0.0, 0.0]
>>> s = fiducial_set_from_dict({"name": "two", "fiducials": [
...     {"design": "ctbot-cube", "base_T_fid": np.eye(4).tolist()},
...     {"design": "ctbot-facecube", "base_T_fid": m2.tolist()}]})
>>> len(s.members), len(s.union.rods), s.union.ids[6]
(2, 12, '2:a')
>>> s.member_of(7)                 # union rod 7 is the second member's rod 1
(1, 1)
>>> bool(np.allclose(s.union.starts[6], s.designs[1].starts[0] + [60, 0, 0]))
True
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from ctbot.errors import DesignError
from ctbot.fiducial.design import Design, Rod, builtin_names, design_from_dict, design_from_model, load_design
from ctbot.schemas import DesignFile, FiducialSetFile, parse
from ctbot.transforms import read_json

__all__ = ["FiducialSet", "fiducial_set_from_dict", "load_fiducial", "as_fiducial_set"]


@dataclass(frozen=True)
class FiducialSet:
    """Fiducials on one robot base: their designs and their mountings ``base_T_fid``.

    Attributes
    ----------
    name : str
        The set's name.
    designs : tuple of Design
        The members' designs.
    base_T_fids : tuple of (4, 4) ndarray
        Each member's mounting, ``base`` ← ``fid`` (mm).
    is_set : bool
        False for a single design wrapped by :func:`as_fiducial_set` (its pose is then
        reported as ``patient_T_fid``, the design's own frame).

    Examples
    --------
    >>> from ctbot.fiducial.design import builtin_design
    >>> d = builtin_design("ctbot-cube")
    >>> shift = np.eye(4); shift[:3, 3] = [60.0, 0, 0]
    >>> s = FiducialSet("pair", (d, d), (np.eye(4), shift))
    >>> len(s.union.rods), s.member_rods(1).tolist() == list(range(6, 12))
    (12, True)
    >>> bool(np.allclose(s.union.starts[6:], d.starts + [60.0, 0, 0]))
    True
    """

    name: str
    designs: tuple[Design, ...]
    base_T_fids: tuple[np.ndarray, ...]
    is_set: bool = True

    @property
    def members(self) -> list[tuple[Design, np.ndarray]]:
        return list(zip(self.designs, self.base_T_fids))

    @cached_property
    def union(self) -> Design:
        """Every member's rods in the ``base`` frame, as one design."""
        if len(self.designs) == 1 and not self.is_set:
            return self.designs[0]
        rods = []
        for j, (d, F) in enumerate(self.members):
            R, t = F[:3, :3], F[:3, 3]
            for r in d.rods:
                rods.append(Rod(f"{j + 1}:{r.id}", R @ r.start + t, R @ r.end + t, r.diameter))
        return Design(self.name, tuple(rods))

    @cached_property
    def _offsets(self) -> np.ndarray:
        return np.cumsum([0] + [len(d.rods) for d in self.designs])

    def member_of(self, union_rod: int) -> tuple[int, int]:
        """(member index, rod index in its design) of a rod of :attr:`union`."""
        j = int(np.searchsorted(self._offsets, union_rod, side="right") - 1)
        if not 0 <= j < len(self.designs) or union_rod >= self._offsets[-1]:
            raise DesignError(f"rod {union_rod} is not in the set's {self._offsets[-1]} rods")
        return j, int(union_rod - self._offsets[j])

    def member_rods(self, j: int) -> np.ndarray:
        """Indices into :attr:`union` of member ``j``'s rods."""
        return np.arange(self._offsets[j], self._offsets[j + 1])

    def to_dict(self) -> dict[str, Any]:
        """The set as the JSON object of CONVENTIONS.md (members' designs inline)."""
        return {"name": self.name,
                "fiducials": [{"design": d.to_dict(), "base_T_fid": np.asarray(F).tolist()} for d, F in self.members]}


def fiducial_set_from_dict(data: Any, source: str = "fiducial set", root: Path | None = None) -> FiducialSet:
    """Validate a fiducial set JSON object and build a :class:`FiducialSet`.

    Parameters
    ----------
    data : dict
        The set object (CONVENTIONS.md, :class:`~ctbot.schemas.FiducialSetFile`); each
        ``base_T_fid`` a rigid 4 x 4 in mm.
    source : str
        Its name in messages.
    root : Path, optional
        The folder design paths are relative to (the set file's); default the
        current directory.

    Returns
    -------
    FiducialSet

    Raises
    ------
    DesignError
        Naming the file, the entry (``fiducials[1].design``) and the problem.

    Examples
    --------
    >>> s = fiducial_set_from_dict({"fiducials": [{"design": "ctbot-cube"}]}, "one.json")
    >>> s.name, s.is_set, bool(np.array_equal(s.base_T_fids[0], s.designs[0].base_T_fid))   # the design's own mounting
    ('one', True, True)
    >>> fiducial_set_from_dict({"fiducials": [{"design": "ctbot-cube"}, {"design": "ctbot-cube"}]}, "two.json")
    Traceback (most recent call last):
    ...
    ctbot.errors.DesignError: two.json: fiducials[0] and fiducials[1] are the same design at the same place
    """
    model = parse(FiducialSetFile, data, source, what="a fiducial set", error=DesignError)
    name = model.name if model.name is not None else Path(source).stem
    designs, mounts = [], []
    for i, m in enumerate(model.fiducials):
        where = f"{source}: fiducials[{i}].design"
        if isinstance(m.design, DesignFile):
            d = design_from_model(m.design, source=f"{source}: fiducial {i + 1} (inline design)")
        else:
            spec = m.design
            p = Path(spec)
            if not p.is_absolute() and root is not None and (root / p).exists():
                p = root / p
            if not p.exists() and spec not in builtin_names():
                raise DesignError(f"{where}: {spec!r} is neither a file (relative to the set file) nor a "
                                  f"built-in design ({', '.join(builtin_names())})")
            try:
                d = load_design(p if p.exists() else spec)
            except DesignError as e:
                raise DesignError(f"{where}: {e}") from None
        designs.append(d)
        mounts.append(np.array(m.base_T_fid) if m.base_T_fid is not None else np.asarray(d.base_T_fid, float))
    for a in range(len(mounts)):
        for b in range(a):
            if designs[a] is designs[b] or (designs[a].to_dict()["rods"] == designs[b].to_dict()["rods"]
                                            and np.allclose(mounts[a], mounts[b], atol=1e-6)):
                raise DesignError(f"{source}: fiducials[{b}] and fiducials[{a}] are the same design at the same place")
    return FiducialSet(name, tuple(designs), tuple(mounts))


def load_fiducial(source: str | Path | Design | FiducialSet | None = None) -> Design | FiducialSet:
    """A design or a fiducial set, from what ``--fiducial`` accepts.

    A JSON file with a ``"fiducials"`` key is a set; anything else goes to
    :func:`~ctbot.fiducial.design.load_design` (a design file, a built-in name, None
    for the default design).

    Parameters
    ----------
    source : str or Path or Design or FiducialSet or None
        A file, a built-in name, an object (returned as is), or None.

    Returns
    -------
    Design or FiducialSet

    Raises
    ------
    DesignError
        Missing file, bad JSON, or invalid content.

    Examples
    --------
    >>> import json, tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "set.json"
    >>> _ = p.write_text(json.dumps({"name": "s", "fiducials": [{"design": "ctbot-cube"}]}))
    >>> type(load_fiducial(p)).__name__, type(load_fiducial("ctbot-cube")).__name__
    ('FiducialSet', 'Design')
    """
    if isinstance(source, (Design, FiducialSet)):
        return source
    if source is not None:
        p = Path(str(source))
        if p.is_file():
            data = read_json(p, "design file", error=DesignError)
            if isinstance(data, dict) and "fiducials" in data:
                return fiducial_set_from_dict(data, source=str(p), root=p.parent)
            return design_from_dict(data, source=str(p))
    return load_design(source)


def as_fiducial_set(fiducial: Design | FiducialSet | str | Path | None) -> FiducialSet:
    """A set from a set, or a set of one from a design (mounted at identity, ``is_set`` False).

    Parameters
    ----------
    fiducial : Design or FiducialSet or str or Path or None
        Anything :func:`load_fiducial` accepts.

    Returns
    -------
    FiducialSet

    Examples
    --------
    >>> s = as_fiducial_set("ctbot-cube")
    >>> s.is_set, s.union is s.designs[0]
    (False, True)
    """
    f = load_fiducial(fiducial)
    if isinstance(f, FiducialSet):
        return f
    return FiducialSet(f.name, (f,), (np.eye(4),), is_set=False)
