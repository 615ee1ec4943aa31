"""Geometric checks of a fiducial design: parallel rods, collinear spots, symmetry.

These are the properties that make single-slice registration well posed (paper
§2.4): no two rods parallel, no three spots collinear in the slices the design is
meant to be cut by, and no rigid motion or reflection that maps the rod set onto
itself (a symmetric design makes poses ambiguous).

Examples
--------
>>> from ctbot.fiducial.design import builtin_design
>>> d = builtin_design("ctbot-cube")
>>> parallel_pairs(d)
[]
>>> symmetries(d)
[]
>>> min_collinearity_mm(d) > 1.0
True
"""

from __future__ import annotations

import itertools

import numpy as np

from ctbot.fiducial.design import Design

__all__ = [
    "parallel_pairs",
    "coplanar_triples",
    "axial_crossings",
    "min_collinearity_mm",
    "symmetries",
    "natural_normal",
    "normal_frame",
    "height_range",
]


def parallel_pairs(design: Design, angle_tol_deg: float = 3.0) -> list[tuple[str, str, float]]:
    """Pairs of rods whose directions differ by less than ``angle_tol_deg`` (either sense).

    Parameters
    ----------
    design : Design
        The fiducial design.
    angle_tol_deg : float
        Angle below which two rods count as parallel, degrees.

    Returns
    -------
    list of (id_a, id_b, angle_deg)
        One entry per such pair, in rod order.

    Examples
    --------
    >>> from ctbot.fiducial.design import builtin_design, design_from_dict
    >>> parallel_pairs(builtin_design("ctbot-cube"))
    []
    >>> d = design_from_dict({"rods": [{"id": "a", "start": [0, 0, 0], "end": [0, 0, 40]},
    ...                                {"id": "b", "start": [10, 0, 0], "end": [10, 0, 40]},
    ...                                {"id": "c", "start": [0, 10, 0], "end": [30, 10, 40]},
    ...                                {"id": "d", "start": [0, 20, 0], "end": [-30, 40, 40]}]})
    >>> parallel_pairs(d)
    [('a', 'b', 0.0)]
    """
    y = design.directions
    out = []
    for i, j in itertools.combinations(range(len(y)), 2):
        ang = np.degrees(np.arccos(min(1.0, abs(float(y[i] @ y[j])))))
        if ang < angle_tol_deg:
            out.append((design.rods[i].id, design.rods[j].id, float(ang)))
    return out


def coplanar_triples(design: Design, tol_mm: float = 0.5) -> list[tuple[str, str, str]]:
    """Triples of rods that lie (within ``tol_mm``) in one plane.

    Three coplanar rods always give three collinear spots, whatever the slice.

    Parameters
    ----------
    design : Design
        The fiducial design.
    tol_mm : float
        RMS distance of the six end points from their best plane below which the triple
        counts as coplanar, mm.

    Returns
    -------
    list of (id_a, id_b, id_c)

    Examples
    --------
    >>> from ctbot.fiducial.design import builtin_design, design_from_dict
    >>> coplanar_triples(builtin_design("ctbot-cube"))
    []
    >>> d = design_from_dict({"rods": [{"id": "a", "start": [0, 0, 0], "end": [0, 0, 40]},
    ...                                {"id": "b", "start": [10, 0, 0], "end": [20, 0, 40]},
    ...                                {"id": "c", "start": [30, 0, 0], "end": [20, 0, 40]},
    ...                                {"id": "d", "start": [0, 20, 0], "end": [-30, 40, 40]}]})
    >>> coplanar_triples(d)
    [('a', 'b', 'c')]
    """
    P = np.stack([design.starts, design.ends], axis=1)  # (M, 2, 3)
    out = []
    for i, j, k in itertools.combinations(range(len(P)), 3):
        pts = np.concatenate([P[i], P[j], P[k]])
        c = pts - pts.mean(axis=0)
        s = np.linalg.svd(c, compute_uv=False)
        # smallest singular value ~ sqrt(sum of squared distances to best plane)
        if s[-1] / np.sqrt(len(pts)) < tol_mm:
            out.append((design.rods[i].id, design.rods[j].id, design.rods[k].id))
    return out


def axial_crossings(design: Design, heights) -> tuple[np.ndarray, np.ndarray]:
    """Spots made by slices perpendicular to the design's z axis at given heights.

    Parameters
    ----------
    design : Design
        The fiducial design (M rods).
    heights : array_like, shape (H,)
        z of the slice plane in the ``fid`` frame, mm.

    Returns
    -------
    xy : ndarray, shape (H, M, 2)
        Spot positions (fid x, y), mm; NaN where the rod does not reach that height.
    inside : ndarray of bool, shape (H, M)
        Where the rod crosses the plane within its extent.

    Examples
    --------
    >>> from ctbot.fiducial.design import builtin_design
    >>> d = builtin_design("ctbot-cube")
    >>> xy, inside = axial_crossings(d, [d.starts[0, 2]])
    >>> xy.shape == (1, len(d.rods), 2), bool(np.allclose(xy[0, 0], d.starts[0, :2]))
    (True, True)
    """
    h = np.atleast_1d(np.asarray(heights, float))
    p0, p1 = design.starts, design.ends
    dz = p1[:, 2] - p0[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (h[:, None] - p0[None, :, 2]) / dz[None, :]
    inside = np.isfinite(s) & (s >= 0) & (s <= 1)
    xy = p0[None, :, :2] + s[..., None] * (p1 - p0)[None, :, :2]
    xy[~inside] = np.nan
    return xy, inside


def min_collinearity_mm(design: Design, lo_frac: float = 0.1, hi_frac: float = 0.9, n: int = 81) -> float:
    """Smallest distance of any spot from the line through two others, over axial slices.

    Slices are perpendicular to the design's z axis, at heights from ``lo_frac`` to
    ``hi_frac`` of the body's z extent. Larger is better: 0 means three collinear spots.

    Parameters
    ----------
    design : Design
        The fiducial design.
    lo_frac, hi_frac : float
        The range of heights sampled, as fractions of the body's z extent.
    n : int
        Number of heights sampled.

    Returns
    -------
    float
        The distance, mm (``inf`` when no slice has three spots).

    Examples
    --------
    >>> from ctbot.fiducial.design import builtin_design, design_from_dict
    >>> min_collinearity_mm(builtin_design("ctbot-cube")) > 1.0
    True
    >>> d = design_from_dict({"rods": [{"id": "a", "start": [0, 0, 0], "end": [0, 0, 40]},
    ...                                {"id": "b", "start": [10, 0, 0], "end": [20, 0, 40]},
    ...                                {"id": "c", "start": [30, 0, 0], "end": [20, 0, 40]},
    ...                                {"id": "d", "start": [0, 20, 0], "end": [-30, 40, 40]}]})
    >>> round(min_collinearity_mm(d, n=5), 9)   # a, b, c share a plane: collinear spots
    0.0
    """
    lo, size = design.body_box()
    heights = lo[2] + size[2] * np.linspace(lo_frac, hi_frac, n)
    xy, inside = axial_crossings(design, heights)
    best = np.inf
    for h in range(len(heights)):
        pts = xy[h][inside[h]]
        for i, j, k in itertools.permutations(range(len(pts)), 3):
            if j < i:
                continue
            a, b, c = pts[i], pts[j], pts[k]
            ab = b - a
            nab = np.linalg.norm(ab)
            if nab < 1e-9:
                return 0.0
            dist = abs(ab[0] * (c - a)[1] - ab[1] * (c - a)[0]) / nab
            best = min(best, dist)
    return float(best)


def symmetries(design: Design, tol_mm: float = 0.05) -> list[list[tuple[str, str, bool]]]:
    """Non-trivial isometries (rotations or reflections) mapping the rod set onto itself.

    Two configurations of points are related by an isometry iff their distance
    matrices agree, so we search rod permutations (each rod possibly flipped end for
    end) that preserve every distance between rod end points, with backtracking.

    Parameters
    ----------
    design : Design
        The fiducial design.
    tol_mm : float
        Tolerance on each preserved distance, mm.

    Returns
    -------
    list of mappings, each a list of ``(rod_id, image_rod_id, flipped)``; empty when
    the design has no symmetry.

    Examples
    --------
    Four parallel rods at the corners of a square: the square's symmetries map them onto
    each other.

    >>> from ctbot.fiducial.design import builtin_design, design_from_dict
    >>> symmetries(builtin_design("ctbot-cube"))
    []
    >>> sq = design_from_dict({"rods": [{"id": k, "start": [x, y, 0], "end": [x, y, 40]}
    ...                                 for k, x, y in [("a", 0, 0), ("b", 10, 0), ("c", 10, 10), ("d", 0, 10)]]})
    >>> len(symmetries(sq)) > 0, symmetries(sq)[0][0]
    (True, ('a', 'a', False))
    """
    m = len(design.rods)
    ends = np.stack([design.starts, design.ends], axis=1)  # (M, 2, 3)
    D = np.linalg.norm(ends[:, None, :, None, :] - ends[None, :, None, :, :], axis=-1)  # (M, M, 2, 2)
    found: list[list[tuple[int, int, bool]]] = []

    def endpoints(rod: int, flip: bool) -> tuple[int, int]:
        return (1, 0) if flip else (0, 1)

    def consistent(assign: list[tuple[int, bool]], i: int, j: int, fj: bool) -> bool:
        ej = endpoints(j, fj)
        # the rod itself: length preserved
        if abs(D[i, i, 0, 1] - D[j, j, ej[0], ej[1]]) > tol_mm:
            return False
        for k, (l, fl) in enumerate(assign):
            el = endpoints(l, fl)
            for a in (0, 1):
                for b in (0, 1):
                    if abs(D[k, i, a, b] - D[l, j, el[a], ej[b]]) > tol_mm:
                        return False
        return True

    def search(assign: list[tuple[int, bool]], used: set[int]) -> None:
        i = len(assign)
        if i == m:
            if any(j != k or f for k, (j, f) in enumerate(assign)):
                found.append([(k, j, f) for k, (j, f) in enumerate(assign)])
            return
        for j in range(m):
            if j in used:
                continue
            for fj in (False, True):
                if consistent(assign, i, j, fj):
                    assign.append((j, fj))
                    used.add(j)
                    search(assign, used)
                    used.discard(j)
                    assign.pop()

    search([], set())
    ids = design.ids
    return [[(ids[k], ids[j], f) for k, j, f in perm] for perm in found]


#: a principal rod axis this close to one of the design's axes is taken as that axis
_SNAP_DEG = 25.0


def natural_normal(design: Design) -> np.ndarray:
    """The slicing direction a design is made for: the direction its rods cross most.

    The principal axis of the rod directions (largest eigenvector of ``Σ y yᵀ``): the
    z axis for the cubes and the Z-frame, near y for an N-wire phantom whose wires run
    along y in layers stacked along z. Within 25° of one of the design's axes it is
    taken as that axis (designs are drawn along their axes); the sign makes its largest
    component positive.

    Parameters
    ----------
    design : Design
        The fiducial design.

    Returns
    -------
    ndarray, shape (3,)
        Unit normal in the ``fid`` frame.

    Examples
    --------
    >>> from ctbot.fiducial.design import builtin_design
    >>> natural_normal(builtin_design("ctbot-cube")).tolist()
    [0.0, 0.0, 1.0]
    """
    Y = design.directions
    w, V = np.linalg.eigh(Y.T @ Y)
    n = V[:, -1]
    k = int(np.argmax(np.abs(n)))
    if np.degrees(np.arccos(min(1.0, abs(float(n[k]))))) <= _SNAP_DEG:
        n = np.zeros(3)
        n[k] = 1.0
    return n * (1.0 if n[k] > 0 else -1.0)


def normal_frame(normal) -> np.ndarray:
    """A rotation (3, 3) whose third column is the unit ``normal``; the identity for +z.

    Parameters
    ----------
    normal : array_like, shape (3,)
        A non-zero slicing normal (normalised here).

    Returns
    -------
    ndarray, shape (3, 3)
        A proper rotation ``[x, y, n]`` (columns).

    Raises
    ------
    ValueError
        For a zero or non-finite normal.

    Examples
    --------
    >>> normal_frame([0, 0, 1]).tolist()
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    >>> R = normal_frame([1.0, 2.0, 2.0])
    >>> bool(np.allclose(R[:, 2], [1 / 3, 2 / 3, 2 / 3])), round(float(np.linalg.det(R)), 9)
    (True, 1.0)
    """
    n = np.asarray(normal, float).reshape(3)
    norm = float(np.linalg.norm(n))
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"a slicing normal must be a non-zero finite 3-vector, got {n.tolist()}")
    n = n / norm
    x = np.cross([0.0, 1.0, 0.0] if abs(n[1]) < 0.9 else [1.0, 0.0, 0.0], n)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(n, x), n])


def height_range(design: Design, normal) -> tuple[float, float]:
    """Smallest and largest height (mm) of the design's body along ``normal`` (unit).

    Parameters
    ----------
    design : Design
        The fiducial design (its :meth:`~Design.body_box`).
    normal : array_like, shape (3,)
        Unit direction in the ``fid`` frame.

    Returns
    -------
    (lo, hi) : tuple of float
        mm, along ``normal`` from the ``fid`` origin.

    Examples
    --------
    >>> from ctbot.fiducial.design import builtin_design
    >>> d = builtin_design("ctbot-cube")
    >>> lo, size = d.body_box()
    >>> height_range(d, [0, 0, 1.0]) == (float(lo[2]), float(lo[2] + size[2]))
    True
    """
    lo, size = design.body_box()
    corners = lo + size * np.array(list(itertools.product((0, 1), repeat=3)), float)
    h = corners @ np.asarray(normal, float)
    return float(h.min()), float(h.max())
