"""The JSON files users give ctbot, as pydantic models: the one place their formats live.

Four files, exactly as ``shared/CONVENTIONS.md`` fixes them (field names, optional fields,
units) and as the loaders accepted them before these models:

- :class:`DesignFile`: a fiducial design (``ctbot.fiducial.design``);
- :class:`FiducialSetFile`: several fiducials on one robot base (``ctbot.fiducial.fiducial_set``);
- :class:`SpotsFile`: ``SPOTS.json`` of ``ctbot register --spots`` (``ctbot.registration.api``);
- :class:`GeometryFile`: the robot's geometry (``ctbot.robot.geometry``).

Keys the format does not name are ignored (files carry ``"description"``); an optional
key, when present, must be valid (``null`` is not "absent", except a spot's
``"sigma_px"``). Numbers are read as the loaders always read them: a vector of mm is
anything ``numpy.asarray(..., float)`` makes the right shape, finite; a plain number is
anything ``float()`` takes, finite; a diameter and a spot's sigma must be JSON numbers.

The loaders build ctbot's own objects from a validated model; what needs them (a design
file named inside a set, a slice's orientation) is checked there. :func:`parse` turns
pydantic's errors into one line naming the file, the field path and what is wrong.

Examples
--------
>>> rods = [{"id": k, "start": [i, 0, 0], "end": [0, i, 40]} for i, k in enumerate("abcd", 1)]
>>> m = parse(DesignFile, {"rods": rods}, "d.json", what="a design")
>>> m.rods[0].end, m.rods[0].diameter, m.name is None
((0.0, 1.0, 40.0), 1.0, True)
>>> rods[3]["start"] = [0, 0]
>>> parse(DesignFile, {"rods": rods}, "d.json", what="a design")
Traceback (most recent call last):
...
ctbot.errors.InputError: d.json: rods[3].start: must be 3 numbers [x, y, z] in mm, got [0, 0]
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Callable, TypeVar

import numpy as np
from pydantic import (BaseModel, BeforeValidator, ConfigDict, Discriminator, Tag, ValidationError,
                      model_validator)

from ctbot.errors import InputError
from ctbot.transforms import rigid_problem

__all__ = ["DesignFile", "RodSpec", "BodySpec", "FiducialSetFile", "MemberSpec", "SpotsFile", "SpotSpec",
           "GeometryFile", "StageSpec", "NeedleDriverSpec", "HomeSpec", "ToleranceSpec", "parse", "describe"]

M = TypeVar("M", bound=BaseModel)

#: a rod's end points must be at least this far apart (mm)
MIN_ROD_LENGTH_MM = 1.0
#: two rods whose end points agree to this (mm) are the same segment
DUPLICATE_TOL_MM = 1e-3
_IDENTITY = ((1.0, 0.0, 0.0, 0.0), (0.0, 1.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0))


# ---------------------------------------------------------------------------- leaf types
# Each leaf check is a BeforeValidator on the raw JSON value raising ValueError with the
# sentence the message ends with; pydantic gives the path.


class _At(ValueError):
    """A model-level problem at a field below the model (``rods[4].id``)."""

    def __init__(self, path: str, text: str):
        super().__init__(f"{path}: {text}")
        self.path, self.text = path, text


def _got(value: Any) -> str:
    r = repr(value)
    return r if len(r) <= 80 else r[:77] + "..."


def _vector(n: int, what: str, *, flatten: bool = False, positive: bool = False) -> BeforeValidator:
    expected = f"must be {n} {'positive ' if positive else ''}{what}"

    def check(value: Any) -> tuple[float, ...]:
        try:
            a = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise ValueError(f"{expected}, got {_got(value)}") from None
        if flatten:
            a = a.reshape(-1)
        if a.shape != (n,):
            raise ValueError(f"{expected}, got {_got(value)}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"contains NaN or infinite values: {_got(value)}")
        if positive and np.any(a <= 0):
            raise ValueError(f"{expected}, got {a.tolist()}")
        return tuple(a.tolist())

    return BeforeValidator(check)


def _range(what: str, *, positive: bool = False) -> BeforeValidator:
    vec = _vector(2, what).func

    def check(value: Any) -> tuple[float, float]:
        lo, hi = vec(value)
        if not lo < hi:
            raise ValueError(f"must be [min, max] with min < max, got {[lo, hi]}")
        if positive and lo <= 0:
            raise ValueError(f"must be positive, got {[lo, hi]}")
        return lo, hi

    return BeforeValidator(check)


def _number(*, positive: bool = False, check: Callable[[float], str | None] | None = None) -> BeforeValidator:
    def validate(value: Any) -> float:
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ValueError(f"must be a number, got {_got(value)}") from None
        if not math.isfinite(v):
            raise ValueError(f"must be finite, got {v}")
        if positive and v <= 0:
            raise ValueError(f"must be > 0, got {v}")
        problem = check(v) if check else None
        if problem:
            raise ValueError(problem)
        return v

    return BeforeValidator(validate)


def _json_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _positive_mm(value: Any) -> float:
    if not (_json_number(value) and math.isfinite(value) and value > 0):
        raise ValueError(f"must be a positive number of mm, got {_got(value)}")
    return float(value)


def _rod_id(value: Any) -> str:
    if isinstance(value, str) or (isinstance(value, int) and not isinstance(value, bool)):
        return str(value)
    raise ValueError(f"must be a string, got {_got(value)}")


def _name(value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise ValueError(f"must be a non-empty string, got {_got(value)}")
    return value


def _rigid(value: Any) -> tuple[tuple[float, ...], ...]:
    problem = "must be a 4 x 4 matrix, got None" if value is None else rigid_problem(value)
    if problem is not None:
        raise ValueError(problem)
    return tuple(tuple(row) for row in np.asarray(value, float).tolist())


def _sigma_px(value: Any) -> tuple[float, float] | None:
    if value is None:
        return None
    v = [value, value] if _json_number(value) else value
    if not (isinstance(v, list) and len(v) == 2 and all(_json_number(x) and math.isfinite(x) and x > 0 for x in v)):
        raise ValueError(f"must be a positive number of pixels or [col, row], got {_got(value)}")
    return float(v[0]), float(v[1])


def _at_least(n: int, message: str) -> BeforeValidator:
    def check(value: Any) -> Any:
        if isinstance(value, list) and len(value) < n:
            raise ValueError(message.format(n=n, got=len(value)))
        return value

    return BeforeValidator(check)


Vec3mm = Annotated[tuple[float, float, float], _vector(3, "numbers [x, y, z] in mm")]
Rigid = Annotated[tuple[tuple[float, ...], ...], BeforeValidator(_rigid)]
Name = Annotated[str, BeforeValidator(_name)]
Number = Annotated[float, _number()]
Positive = Annotated[float, _number(positive=True)]


class _Spec(BaseModel):
    # unnamed keys ignored, as the loaders always did; an optional key's default is not
    # validated, so ``null`` for it is refused like any other bad value
    model_config = ConfigDict(extra="ignore", frozen=True)


# ---------------------------------------------------------------------------- fiducial design


class RodSpec(_Spec):
    """One rod of a design file: end points in mm, ``fid`` frame; ``diameter`` mm.

    Examples
    --------
    >>> RodSpec.model_validate({"id": 3, "start": [0, 0, 0], "end": ["0", 30, 40]})
    RodSpec(id='3', start=(0.0, 0.0, 0.0), end=(0.0, 30.0, 40.0), diameter=1.0)
    """

    id: Annotated[str, BeforeValidator(_rod_id)] = None  # type: ignore[assignment]  # default: its index
    start: Vec3mm
    end: Vec3mm
    diameter: Annotated[float, BeforeValidator(_positive_mm)] = 1.0

    @model_validator(mode="after")
    def _long_enough(self) -> RodSpec:
        length = math.dist(self.start, self.end)
        if length < MIN_ROD_LENGTH_MM:
            rod = f"rod {self.id!r}" if self.id is not None else "the rod"
            raise ValueError(f"{rod} has length {length:.3g} mm: start and end must be at least "
                             f"{MIN_ROD_LENGTH_MM} mm apart")
        return self


class BodySpec(_Spec):
    """The plastic body: ``size`` [x, y, z] mm, positive; ``origin`` its corner, ``fid``, mm."""

    size: Annotated[tuple[float, float, float], _vector(3, "numbers [x, y, z] in mm", positive=True)]
    origin: Vec3mm = (0.0, 0.0, 0.0)


class DesignFile(_Spec):
    """A fiducial design file (CONVENTIONS.md): ``name``, ``rods`` (>= 4, ids unique, no two
    the same segment), optional ``base_T_fid`` (rigid, mm; identity) and ``body``.

    Examples
    --------
    >>> rods = [{"start": [i, 0, 0], "end": [0, i, 40]} for i in range(1, 5)]
    >>> DesignFile.model_validate({"rods": rods}).ids
    ['0', '1', '2', '3']
    >>> parse(DesignFile, {"rods": rods + [rods[0]]}, "d.json", what="a design")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: d.json: rods[4]: rods '0' and '4' are duplicates (the same segment)
    """

    name: Name = None  # type: ignore[assignment]  # default: the file's stem
    rods: Annotated[list[RodSpec], _at_least(4, "a design needs at least {n} rods, got {got}")]
    base_T_fid: Rigid = _IDENTITY
    body: BodySpec = None  # type: ignore[assignment]

    @property
    def ids(self) -> list[str]:
        """The rods' ids, a rod without one named by its index."""
        return [r.id if r.id is not None else str(i) for i, r in enumerate(self.rods)]

    @model_validator(mode="after")
    def _distinct_rods(self) -> DesignFile:
        ids = self.ids
        first: dict[str, int] = {}
        for j, rid in enumerate(ids):
            if rid in first:
                raise _At(f"rods[{j}].id", f"rod ids must be unique, {rid!r} repeats rods[{first[rid]}]")
            first[rid] = j
        S, E = np.array([r.start for r in self.rods]), np.array([r.end for r in self.rods])
        for j in range(1, len(ids)):
            same = (np.abs(S[:j] - S[j]).max(1) <= DUPLICATE_TOL_MM) & (np.abs(E[:j] - E[j]).max(1) <= DUPLICATE_TOL_MM)
            flip = (np.abs(S[:j] - E[j]).max(1) <= DUPLICATE_TOL_MM) & (np.abs(E[:j] - S[j]).max(1) <= DUPLICATE_TOL_MM)
            if (same | flip).any():
                i = int(np.flatnonzero(same | flip)[0])
                raise _At(f"rods[{j}]", f"rods {ids[i]!r} and {ids[j]!r} are duplicates (the same segment)")
        return self


# ---------------------------------------------------------------------------- fiducial set


def _design_kind(value: Any) -> str | None:
    if isinstance(value, dict):
        return "inline"
    return "named" if isinstance(value, str) and value else None


class MemberSpec(_Spec):
    """One fiducial of a set: ``design`` (a built-in name, a path relative to the set file,
    or a design object inline) and optionally its ``base_T_fid`` (rigid, mm), which
    overrides the design's own."""

    design: Annotated[
        Annotated[str, Tag("named")] | Annotated[DesignFile, Tag("inline")],
        Discriminator(_design_kind, custom_error_type="design_ref",
                      custom_error_message="must be a built-in name, a path or a design object"),
    ]
    base_T_fid: Rigid = None  # type: ignore[assignment]  # default: the design's own


class FiducialSetFile(_Spec):
    """A fiducial set file (CONVENTIONS.md): ``name`` and a non-empty list ``fiducials``.

    Examples
    --------
    >>> s = FiducialSetFile.model_validate({"fiducials": [{"design": "ctbot-cube"}]})
    >>> s.fiducials[0].design, s.fiducials[0].base_T_fid is None
    ('ctbot-cube', True)
    >>> parse(FiducialSetFile, {"fiducials": [{"design": 5}]}, "s.json", what="a fiducial set")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: s.json: fiducials[0].design: must be a built-in name, a path or a design object, got 5
    """

    name: Name = None  # type: ignore[assignment]  # default: the file's stem
    fiducials: Annotated[list[MemberSpec], _at_least(1, 'must be a non-empty list of {{"design": ..., "base_T_fid": ...}}')]


# ---------------------------------------------------------------------------- SPOTS.json


class SpotSpec(_Spec):
    """One spot: ``col``, ``row`` (px) and optionally ``sigma_px`` (a number or [col, row], px)."""

    col: Number
    row: Number
    sigma_px: Annotated[tuple[float, float] | None, BeforeValidator(_sigma_px)] = None


class SpotsFile(_Spec):
    """SPOTS.json (CONVENTIONS.md): ``pixel_spacing`` [row mm, col mm], optional
    ``image_position`` (mm, LPS; [0, 0, 0]) and ``image_orientation`` (axial), ``spots``.

    Examples
    --------
    >>> s = SpotsFile.model_validate({"pixel_spacing": [0.5, 0.6], "spots": [{"col": 1, "row": "2", "sigma_px": 0.1}]})
    >>> s.spots[0], s.image_orientation
    (SpotSpec(col=1.0, row=2.0, sigma_px=(0.1, 0.1)), (1.0, 0.0, 0.0, 0.0, 1.0, 0.0))
    """

    pixel_spacing: Annotated[tuple[float, float], _vector(2, "numbers [row mm, col mm]", flatten=True, positive=True)]
    image_position: Annotated[tuple[float, float, float], _vector(3, "numbers [x, y, z] in mm", flatten=True)] = (0.0, 0.0, 0.0)
    image_orientation: Annotated[tuple[float, ...], _vector(6, "direction cosines (row, then column)", flatten=True)] = (
        1.0, 0.0, 0.0, 0.0, 1.0, 0.0)
    spots: list[SpotSpec]


# ---------------------------------------------------------------------------- robot geometry


class StageSpec(_Spec):
    """One five-bar stage: lengths mm, angles degrees; joint limits min < max <= min + 360."""

    name: Any = None  # any value, as text; default its place in the file
    z_mm: Number
    origin_mm: Annotated[tuple[float, float], _vector(2, "numbers [x, y] in mm")]
    yaw_deg: Number
    pivot_half_spacing_mm: Positive
    pivot_offset_mm: Number
    proximal_mm: Positive
    distal_mm: Positive
    joint_min_deg: Annotated[tuple[float, float], _vector(2, "finite numbers (deg)")]
    joint_max_deg: Annotated[tuple[float, float], _vector(2, "finite numbers (deg)")]

    @model_validator(mode="after")
    def _limits(self) -> StageSpec:
        lo, hi = np.array(self.joint_min_deg), np.array(self.joint_max_deg)
        if np.any(lo >= hi) or np.any(np.radians(hi) - np.radians(lo) > 2 * math.pi):
            raise ValueError(f"joint limits must satisfy min < max <= min + 360 deg, got min {lo.tolist()} max {hi.tolist()}")
        return self


class NeedleDriverSpec(_Spec):
    """The needle driver: ranges [min, max] (mm, deg), speed and acceleration limits > 0."""

    depth_mm: Annotated[tuple[float, float], _range("numbers [min, max] in mm")]
    spin_deg: Annotated[tuple[float, float], _range("numbers [min, max] in deg")]
    depth_velocity_mm_s: Positive
    depth_acceleration_mm_s2: Positive
    spin_velocity_deg_s: Positive
    spin_acceleration_deg_s2: Positive


def _unit(value: Any) -> tuple[float, float, float]:
    v = _vector(3, "numbers").func(value)
    norm = math.sqrt(sum(x * x for x in v))
    if abs(norm - 1) > 1e-6:
        raise ValueError(f"must be a unit vector, got norm {norm:.6f}")
    return v


class HomeSpec(_Spec):
    """Home pose: guide exit ``entry_mm`` (base, mm) and needle ``direction`` (unit)."""

    entry_mm: Vec3mm
    direction: Annotated[tuple[float, float, float], BeforeValidator(_unit)]


class ToleranceSpec(_Spec):
    """How far the reachable target may lie from the plan: mm and degrees, both > 0."""

    position_mm: Positive
    angle_deg: Positive


def _below_90(v: float) -> str | None:
    return None if v < 90 else f"must be < 90, got {v}"


def _unit_interval(v: float) -> str | None:
    return None if 0 <= v < 1 else f"must be in [0, 1), got {v}"


def _exactly_2(value: Any) -> Any:
    if not isinstance(value, list) or len(value) != 2:
        raise ValueError(f"must be a list of 2 five-bar stages (lower, upper), got {_got(value)}")
    return value


def _limits5(value: Any) -> tuple[float, ...]:
    v = _vector(5, "numbers (deg/s or deg/s² x 4, then mm/s or mm/s²)").func(value)
    if min(v) <= 0:
        raise ValueError(f"joint velocity and acceleration limits must be > 0, got {list(v)}")
    return v


class GeometryFile(_Spec):
    """The robot geometry file (``src/ctbot/robot/ctbot-5dof.json``; lengths mm, angles deg).

    Examples
    --------
    >>> import json
    >>> from importlib import resources
    >>> data = json.loads(resources.files("ctbot.robot").joinpath("ctbot-5dof.json").read_text())
    >>> GeometryFile.model_validate(data).stages[1].distal_mm
    95.0
    >>> data["needle_driver"]["spin_deg"] = [720, -720]
    >>> parse(GeometryFile, data, "r.json", what="a robot geometry")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: r.json: needle_driver.spin_deg: must be [min, max] with min < max, got [720.0, -720.0]
    """

    name: Any = None  # any value, as text; default the file's name
    stages: Annotated[list[StageSpec], BeforeValidator(_exactly_2)]
    needle_driver: NeedleDriverSpec
    extension_mm: Annotated[tuple[float, float], _range("numbers [min, max] in mm", positive=True)]
    max_tilt_deg: Annotated[float, _number(positive=True, check=_below_90)]
    min_inverse_condition: Annotated[float, _number(check=_unit_interval)]
    joint_velocity_limits: Annotated[tuple[float, ...], BeforeValidator(_limits5)]
    joint_acceleration_limits: Annotated[tuple[float, ...], BeforeValidator(_limits5)]
    home: HomeSpec
    target_tolerance: ToleranceSpec = ToleranceSpec(position_mm=0.5, angle_deg=0.5)
    guide_exit_z_mm: Number

    @model_validator(mode="after")
    def _stacked(self) -> GeometryFile:
        lower, upper = self.stages
        if not lower.z_mm > upper.z_mm:
            raise ValueError(f"stages[0] ('lower', nearer the patient) must have a larger base z than "
                             f"stages[1]; got z = {lower.z_mm} and {upper.z_mm} mm")
        return self


# ---------------------------------------------------------------------------- messages


def _path(loc: tuple) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part not in ("named", "inline"):  # the design reference's union tags
            out += f".{part}" if out else str(part)
    return out


def _json_type(value: Any) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean", type(None): "null",
            int: "a number", float: "a number"}.get(type(value), type(value).__name__)


def _sentence(err: dict) -> str:
    kind, loc, value = err["type"], tuple(err["loc"]), err.get("input")
    if kind == "missing":
        where = _path(loc[:-1])
        return f"{where + ': ' if where else ''}missing key '{loc[-1]}'"
    where = _path(loc)
    if kind in ("value_error", "assertion_error"):
        e = err["ctx"]["error"]
        if isinstance(e, _At):  # a model's check naming a field below it
            where, text = (f"{where}.{e.path}" if where and not e.path.startswith("[") else where + e.path), e.text
        else:
            text = str(e)
    elif kind in ("model_type", "model_attributes_type", "dict_type"):
        text = f"must be an object, got {_json_type(value)}"
    elif kind in ("list_type", "tuple_type"):
        text = f"must be a list, got {_json_type(value)}"
    elif kind == "design_ref":
        text = f"{err['msg']}, got {_got(value)}"
    else:  # not reached by the formats above; pydantic's sentence, still with its path
        text = f"{err['msg'][0].lower()}{err['msg'][1:]}, got {_got(value)}"
    return f"{where}: {text}" if where else text


def describe(error: ValidationError) -> str:
    """One line for a pydantic :class:`~pydantic.ValidationError` of one of these files:
    the first problem (field path, what is wrong, what came), and how many others.

    Parameters
    ----------
    error : pydantic.ValidationError
        From ``<Model>.model_validate``.

    Returns
    -------
    str

    Examples
    --------
    >>> try:
    ...     SpotsFile.model_validate({"pixel_spacing": [0.5, 0.5], "spots": [{"col": 1}, {"row": 2}]})
    ... except ValidationError as e:
    ...     describe(e)
    "spots[0]: missing key 'row' (and 1 other problem)"
    """
    errs = error.errors(include_url=False)
    more = len(errs) - 1
    tail = f" (and {more} other problem{'s' if more > 1 else ''})" if more else ""
    return _sentence(errs[0]) + tail


def parse(model: type[M], data: Any, source: str, *, what: str, error: type[Exception] = InputError) -> M:
    """Validate parsed JSON against one of these models, or raise ``error`` in one line.

    Parameters
    ----------
    model : type
        :class:`DesignFile`, :class:`FiducialSetFile`, :class:`SpotsFile` or :class:`GeometryFile`.
    data : object
        The parsed JSON value.
    source : str
        The file (or "built-in design ...") the message starts with.
    what : str
        What the file holds, for a value that is not an object ("a design").
    error : type of Exception
        Raised with ``"<source>: <field path>: <what is wrong>"``.

    Returns
    -------
    model
        The validated model.

    Examples
    --------
    >>> parse(SpotsFile, [1], "s.json", what="a spots file")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: s.json: a spots file must be a JSON object, got list
    >>> parse(SpotsFile, {"pixel_spacing": [0.5, 0], "spots": []}, "s.json", what="a spots file")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: s.json: pixel_spacing: must be 2 positive numbers [row mm, col mm], got [0.5, 0.0]
    """
    if not isinstance(data, dict):
        raise error(f"{source}: {what} must be a JSON object, got {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        raise error(f"{source}: {describe(e)}") from None
