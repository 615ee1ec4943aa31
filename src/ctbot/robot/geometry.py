"""Robot geometry file: every dimension and limit of the 5-DOF positioner and needle driver.

The mechanism (see ``docs/robot.md``) is two stacked planar five-bar stages in planes
``z = const`` of the ``base`` frame, each placing one point of the needle guide, plus a
telescopic guide extension along the needle line. A real robot's numbers are set by
writing another JSON file of the same shape; no code changes.

File format (lengths mm, angles degrees)::

    {"name": "ctbot-5dof",
     "stages": [{"name": "lower", "z_mm": -40, "origin_mm": [0, 0], "yaw_deg": 0,
                 "pivot_half_spacing_mm": 25, "pivot_offset_mm": 70,
                 "proximal_mm": 50, "distal_mm": 65,
                 "joint_min_deg": [60, -20], "joint_max_deg": [200, 120]},
                {"name": "upper", "z_mm": -80, ...}],
     "extension_mm": [20, 60],
     "max_tilt_deg": 40, "min_inverse_condition": 0.15, "guide_exit_z_mm": -5,
     "needle_driver": {"depth_mm": [0, 150], "spin_deg": [-720, 720],
                       "depth_velocity_mm_s": 10, "depth_acceleration_mm_s2": 50,
                       "spin_velocity_deg_s": 180, "spin_acceleration_deg_s2": 720},
     "joint_velocity_limits": [40, 40, 40, 40, 20],       # deg/s x4, mm/s
     "joint_acceleration_limits": [200, 200, 200, 200, 100],
     "home": {"entry_mm": [0, 0, -5], "direction": [0, 0, 1]}}

The first stage listed is the *lower* one (nearer the patient, larger ``z``): the guide is
fixed to its joint; the guide slides through the joint of the *upper* stage.

Examples
--------
>>> g = builtin_geometry()
>>> g.name, [s.name for s in g.stages]
('ctbot-5dof', ['lower', 'upper'])
>>> round(float(g.stages[0].z), 1), round(float(g.stages[1].z), 1)
(-40.0, -80.0)
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ctbot.schemas import GeometryFile, StageSpec, parse
from ctbot.transforms import read_json

__all__ = ["FiveBarStage", "NeedleDriver", "RobotGeometry", "load_geometry", "builtin_geometry", "geometry_from_dict"]

BUILTIN_NAME = "ctbot-5dof"


@dataclass(frozen=True)
class FiveBarStage:
    """One planar five-bar stage in the plane ``z = z`` of the base frame.

    In the stage's own 2-D frame (origin ``origin`` in base x/y, rotated by ``yaw`` about
    base z) the two actuated pivots are at ``(-a, -c)`` and ``(+a, -c)``; each carries a
    proximal link of length ``l1`` at angle ``theta_i`` from the stage x axis; the two
    distal links (length ``l2``) meet at the stage's guide joint ``P``.

    Attributes
    ----------
    name : str
        The stage's name ("lower", "upper").
    z : float
        Plane height in base z, mm.
    origin : ndarray, shape (2,)
        Stage centre in base x, y, mm.
    yaw : float
        Stage x axis from base x about base z, rad.
    a, c : float
        Half spacing of the pivots and distance from the stage centre to the pivot line, mm.
    l1, l2 : float
        Proximal and distal link lengths, mm.
    joint_min, joint_max : ndarray, shape (2,)
        Limits of the two actuated joints, rad.

    Examples
    --------
    >>> g = builtin_geometry()
    >>> st = g.lower
    >>> st.pivots.tolist() == [[-st.a, -st.c], [st.a, -st.c]]
    True
    >>> import numpy as np
    >>> bool(np.allclose(st.rotation @ st.rotation.T, np.eye(2)))
    True
    """

    name: str
    z: float  #: plane height in base z, mm
    origin: np.ndarray  #: (2,) stage centre in base x, y, mm
    yaw: float  #: rad, stage x axis from base x about base z
    a: float  #: half spacing of the pivots, mm
    c: float  #: distance from the stage centre to the pivot line, mm
    l1: float  #: proximal link length, mm
    l2: float  #: distal link length, mm
    joint_min: np.ndarray  #: (2,) rad
    joint_max: np.ndarray  #: (2,) rad

    @property
    def pivots(self) -> np.ndarray:
        """Pivot positions in the stage frame, shape (2, 2), mm."""
        return np.array([[-self.a, -self.c], [self.a, -self.c]])

    @property
    def rotation(self) -> np.ndarray:
        """``base_R_stage`` (2x2) in the x/y plane."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s], [s, c]])


@dataclass(frozen=True)
class NeedleDriver:
    """Needle driver unit on the guide: insertion depth and spin about the needle axis.

    Attributes
    ----------
    depth_range : ndarray, shape (2,)
        Insertion depth [min, max], mm; 0 = needle tip at the guide exit.
    spin_range : ndarray, shape (2,)
        Spin [min, max], rad.
    depth_velocity, depth_acceleration : float
        Insertion speed and acceleration limits, mm/s and mm/s².
    spin_velocity, spin_acceleration : float
        Spin speed and acceleration limits, rad/s and rad/s².

    Examples
    --------
    >>> nd = builtin_geometry().needle
    >>> bool(nd.depth_range[0] < nd.depth_range[1]), nd.depth_velocity > 0
    (True, True)
    """

    depth_range: np.ndarray  #: (2,) mm, 0 = needle tip at the guide exit
    spin_range: np.ndarray  #: (2,) rad
    depth_velocity: float  #: mm/s
    depth_acceleration: float  #: mm/s^2
    spin_velocity: float  #: rad/s
    spin_acceleration: float  #: rad/s^2


@dataclass(frozen=True)
class RobotGeometry:
    """All dimensions and limits of the positioner (5 joints) and the needle driver.

    Joint vector ``q`` of the positioner, shape (5,): ``[theta_lower_1, theta_lower_2,
    theta_upper_1, theta_upper_2, extension]`` (rad x 4, mm).

    Attributes
    ----------
    name : str
        The robot's name.
    stages : tuple of FiveBarStage
        (lower, upper); the lower stage, nearer the patient, has the larger base z.
    extension_range : ndarray, shape (2,)
        Guide extension from the lower joint to the guide exit [min, max], mm.
    max_tilt : float
        Cone of the passive spherical joints about base z, rad.
    min_inverse_condition : float
        Below this a stage is "too close to a singularity".
    guide_exit_z : float
        Base-z plane the guide exit is placed in for a target, mm.
    needle : NeedleDriver
        The needle driver's ranges and limits.
    velocity_limits, acceleration_limits : ndarray, shape (5,)
        Joint limits, rad/s (x4) and mm/s; rad/s² (x4) and mm/s².
    home_entry : ndarray, shape (3,)
        Home guide exit point, base, mm.
    home_direction : ndarray, shape (3,)
        Home needle direction, base, unit.
    source : str
        Where the geometry came from (a path or the built-in name).
    target_tolerance_mm, target_tolerance_deg : float
        How far the robot's reachable target may lie from the plan and still be accepted.
    fingerprint : str
        sha256 of the geometry file's canonical JSON: the version a plan is bound to.

    Examples
    --------
    >>> g = builtin_geometry()
    >>> g.lower is g.stages[0], bool(g.lower.z > g.upper.z), g.joint_min.shape
    (True, True, (5,))
    >>> bool((g.joint_min < g.joint_max).all()), len(g.fingerprint)
    (True, 64)
    """

    name: str
    stages: tuple[FiveBarStage, FiveBarStage]  #: (lower, upper)
    extension_range: np.ndarray  #: (2,) mm, from the lower joint to the guide exit
    max_tilt: float  #: rad, cone of the passive spherical joints about base z
    min_inverse_condition: float  #: below this a stage is "too close to a singularity"
    guide_exit_z: float  #: mm, base-z plane the guide exit is placed in for a target
    needle: NeedleDriver
    velocity_limits: np.ndarray  #: (5,) rad/s x4, mm/s
    acceleration_limits: np.ndarray  #: (5,) rad/s^2 x4, mm/s^2
    home_entry: np.ndarray  #: (3,) base, mm
    home_direction: np.ndarray  #: (3,) base, unit
    source: str = BUILTIN_NAME
    #: how far the robot's reachable target may lie from the plan and still be accepted
    target_tolerance_mm: float = 0.5
    target_tolerance_deg: float = 0.5
    #: sha256 of the geometry file's content (canonical JSON): the version a plan is bound to
    fingerprint: str = ""

    @property
    def lower(self) -> FiveBarStage:
        return self.stages[0]

    @property
    def upper(self) -> FiveBarStage:
        return self.stages[1]

    @property
    def joint_min(self) -> np.ndarray:
        """Lower limits of the 5 positioner joints (rad x4, mm)."""
        return np.r_[self.lower.joint_min, self.upper.joint_min, self.extension_range[0]]

    @property
    def joint_max(self) -> np.ndarray:
        """Upper limits of the 5 positioner joints (rad x4, mm)."""
        return np.r_[self.lower.joint_max, self.upper.joint_max, self.extension_range[1]]


def _stage(m: StageSpec, default_name: str) -> FiveBarStage:
    name = str(m.name) if "name" in m.model_fields_set else default_name
    return FiveBarStage(name, m.z_mm, np.array(m.origin_mm), math.radians(m.yaw_deg), m.pivot_half_spacing_mm,
                        m.pivot_offset_mm, m.proximal_mm, m.distal_mm, np.radians(m.joint_min_deg),
                        np.radians(m.joint_max_deg))


def geometry_from_dict(data: Any, source: str = "geometry") -> RobotGeometry:
    """Build and validate a :class:`RobotGeometry` from a parsed geometry file.

    Parameters
    ----------
    data : dict
        The parsed JSON (:class:`~ctbot.schemas.GeometryFile`, keys as in
        ``src/ctbot/robot/ctbot-5dof.json``; lengths in mm, angles in degrees).
    source : str
        Where it came from, for the messages and :attr:`RobotGeometry.source`.

    Returns
    -------
    RobotGeometry

    Raises
    ------
    InputError
        Naming the file, the field (``stages[1].distal_mm``) and the problem: missing or
        non-numeric keys, inverted ranges, stages not stacked (the lower stage must have
        the larger base z), non-unit home direction...

    Examples
    --------
    >>> import json
    >>> from importlib import resources
    >>> data = json.loads(resources.files("ctbot.robot").joinpath("ctbot-5dof.json").read_text())
    >>> geometry_from_dict(data).fingerprint == builtin_geometry().fingerprint
    True
    >>> data["stages"] = data["stages"][::-1]
    >>> geometry_from_dict(data, "my.json")  # doctest: +ELLIPSIS
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: my.json: stages[0] ('lower', nearer the patient) must have a larger base z than stages[1]; ...
    """
    m = parse(GeometryFile, data, source, what="a robot geometry")
    lower, upper = (_stage(st, f"{source}: stages[{i}]") for i, st in enumerate(m.stages))
    nd = m.needle_driver
    needle = NeedleDriver(np.array(nd.depth_mm), np.radians(nd.spin_deg), nd.depth_velocity_mm_s,
                          nd.depth_acceleration_mm_s2, math.radians(nd.spin_velocity_deg_s),
                          math.radians(nd.spin_acceleration_deg_s2))
    conv = np.r_[np.radians(np.ones(4)), 1.0]
    fingerprint = hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":")).encode()).hexdigest()
    return RobotGeometry(
        str(m.name) if "name" in m.model_fields_set else source, (lower, upper), np.array(m.extension_mm),
        math.radians(m.max_tilt_deg), m.min_inverse_condition, m.guide_exit_z_mm, needle,
        np.array(m.joint_velocity_limits) * conv, np.array(m.joint_acceleration_limits) * conv,
        np.array(m.home.entry_mm), np.array(m.home.direction), source,
        m.target_tolerance.position_mm, m.target_tolerance.angle_deg, fingerprint,
    )


def load_geometry(source: str | Path | RobotGeometry | None = None) -> RobotGeometry:
    """Load a robot geometry: a JSON file path, the built-in name, or an existing geometry.

    Parameters
    ----------
    source : str or Path or RobotGeometry or None
        A geometry file, ``"ctbot-5dof"``, a geometry (returned as is), or ``None`` for the
        built-in ``ctbot-5dof`` reference robot.

    Returns
    -------
    RobotGeometry

    Raises
    ------
    InputError
        Unreadable file, bad JSON, or invalid content (see :func:`geometry_from_dict`).

    Examples
    --------
    >>> load_geometry() is builtin_geometry() is load_geometry("ctbot-5dof")
    True
    >>> load_geometry("/nonexistent/robot.json")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: robot geometry file not found: /nonexistent/robot.json
    """
    if isinstance(source, RobotGeometry):
        return source
    if source is None or str(source) == BUILTIN_NAME:
        return builtin_geometry()
    path = Path(source)
    return geometry_from_dict(read_json(path, "robot geometry file"), str(path))


_BUILTIN: RobotGeometry | None = None


def builtin_geometry() -> RobotGeometry:
    """The reference robot shipped with ctbot (``src/ctbot/robot/ctbot-5dof.json``).

    Returns
    -------
    RobotGeometry
        Parsed once and cached.

    Examples
    --------
    >>> g = builtin_geometry()
    >>> g.source, g is builtin_geometry()
    ('ctbot-5dof', True)
    """
    global _BUILTIN
    if _BUILTIN is None:
        text = resources.files("ctbot.robot").joinpath(f"{BUILTIN_NAME}.json").read_text(encoding="utf-8")
        _BUILTIN = geometry_from_dict(json.loads(text), BUILTIN_NAME)
    return _BUILTIN
