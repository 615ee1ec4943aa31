"""The registration result, its quality gate and the JSON of ``ctbot register``.

The JSON object is fixed by ``shared/CONVENTIONS.md`` (keys ``input``, ``status``,
``reason``, ``patient_T_fid``, ``rms_residual_mm``, ``rms_residual_px``,
``matches``, ``unmatched_spots``, ``timing_ms``, and ``candidates`` when
ambiguous). ctbot adds, without changing those: ``n_rods`` (rods explained),
``rods_expected`` (rods the pose says cross the slice), ``fid_T_slice``,
``predicted_tre_mm`` (RMS target error predicted at ``tre_distance_mm`` from the
fiducial's centre, worst of ±x, ±y, ±z), ``pose_covariance`` (6 × 6, left
perturbation (ω rad, v mm) of ``patient_T_fid`` in the patient frame),
``sigma_px`` (the centroid noise used), ``design`` and ``gate`` (thresholds used).

Quality gate defaults (``QualityGate``):

- ``min_rods``: 5 for designs of 6 rods or more, else 4. With 4 rods the pose has
  2 redundant equations, which a wrong match of rod-like clutter can satisfy; with
  5 it has 4, and a wrong match must also land a fifth spot. A user who knows a rod
  is missing can lower it to 4.
- ``max_rms_mm`` 0.5 and ``max_rms_px`` 1.5: residuals of a good registration are
  ~0.1 px; larger means a bent or mismatched rod, or a slice with motion.
- ``max_tre99_mm`` 2.0 at ``tre_distance_mm`` 80: the 99 % quantile of the error of a
  target 80 mm from the fiducial (worst of ±x, ±y, ±z), from the pose covariance with
  the calibrated centroid model (docs/registration.md, "Centroid model"); a needle
  placement needs ~1-2 mm overall. ``max_tre_mm`` (1.5, on the RMS prediction
  ``predicted_tre_mm``) is kept as a second, looser limit.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

__all__ = ["QualityGate", "RegistrationResult", "OK", "FAILED", "AMBIGUOUS"]

OK, FAILED, AMBIGUOUS = "ok", "failed", "ambiguous"


@dataclass
class QualityGate:
    """Thresholds an accepted registration must meet (defaults documented in the module).

    Attributes
    ----------
    min_rods : int or None
        Rods that must be matched; None: 5 for designs with >= 6 rods, else 4.
    max_rms_mm, max_rms_px : float
        Largest RMS in-plane residual, mm and px.
    max_tre_mm : float
        Largest predicted RMS error at ``tre_distance_mm`` from the fiducial, mm.
    tre_distance_mm : float
        Where the predicted error is evaluated, mm.
    max_tre99_mm : float
        Largest 99 % quantile of that error, mm.

    Examples
    --------
    >>> g = QualityGate()
    >>> g.rods_needed(6), g.rods_needed(4), QualityGate(min_rods=6).rods_needed(9)
    (5, 4, 6)
    >>> QualityGate(min_rods=3)
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `min_rods` must be an integer >= 4 (a pose needs 4 rods), got 3
    """

    min_rods: int | None = None  # None: 5 for designs with >= 6 rods, else 4
    max_rms_mm: float = 0.5
    max_rms_px: float = 1.5
    max_tre_mm: float = 1.5
    tre_distance_mm: float = 80.0
    max_tre99_mm: float = 2.0

    def __post_init__(self) -> None:
        from ctbot.errors import InputError

        if self.min_rods is not None and (int(self.min_rods) != self.min_rods or self.min_rods < 4):
            raise InputError(f"`min_rods` must be an integer >= 4 (a pose needs 4 rods), got {self.min_rods}")
        for name in ("max_rms_mm", "max_rms_px", "max_tre_mm", "tre_distance_mm", "max_tre99_mm"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise InputError(f"`{name}` must be a positive number, got {v!r}")

    def rods_needed(self, n_design_rods: int) -> int:
        if self.min_rods is not None:
            return int(self.min_rods)
        return 5 if n_design_rods >= 6 else 4


def _r(x, nd=4):
    return None if x is None or not np.isfinite(x) else round(float(x), nd)


def _mat(T):
    """A matrix at full float precision: poses and covariances read back from the JSON must
    stay rigid and positive semi-definite (rounding breaks both)."""
    return None if T is None else [[float(v) for v in row] for row in np.asarray(T)]


@dataclass
class RegistrationResult:
    """Outcome of registering one slice. Truthy only when ``status == "ok"``.

    Attributes
    ----------
    status : "ok" | "failed" | "ambiguous"
    reason : str or None
        A sentence for a radiologist when not ok.
    patient_T_fid : ndarray (4, 4) or None
        The pose (None unless ok).
    fid_T_slice : ndarray (4, 4) or None
    matches : list of dict
        ``{"rod", "row", "col", "residual_mm"}`` for each matched spot, and ``"sigma_px"``
        (``[col, row]``, the centre's standard deviation the fit used) when known.
    unmatched_rc : ndarray (K, 2)
        Spots (row, col) explained by no rod.
    rms_mm, rms_px : float
    pose_cov_patient : ndarray (6, 6) or None
    predicted_tre_mm : float
        RMS error predicted at ``gate.tre_distance_mm`` (worst of ±x, ±y, ±z).
    predicted_tre99_mm : float
        The 99 % quantile of that error (what the gate checks).
    detection : dict
        ``threshold_hu`` used and a ``note`` when rods may have been missed.
    candidates : list of (4, 4) poses when ambiguous.
    cross_check : dict
        For designs with N-wire patterns: the ratio method's pose compared with the
        line fit (:func:`ctbot.registration.nwire.cross_check`); empty otherwise.
    timing_ms : dict

    Examples
    --------
    >>> bad = RegistrationResult("failed", "only 3 spots found; the design needs 4", input="a.dcm")
    >>> d = bad.to_dict()
    >>> bool(bad), d["status"], d["patient_T_fid"], d["reason"]
    (False, 'failed', None, 'only 3 spots found; the design needs 4')
    >>> ok = RegistrationResult("ok", patient_T_fid=np.eye(4), fid_T_slice=np.eye(4))
    >>> bool(ok), ok.to_dict()["patient_T_fid"][3]
    (True, [0.0, 0.0, 0.0, 1.0])
    """

    status: str
    reason: str | None = None
    input: str = ""
    patient_T_fid: np.ndarray | None = None
    fid_T_slice: np.ndarray | None = None
    matches: list[dict] = field(default_factory=list)
    unmatched_rc: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    rms_mm: float = float("nan")
    rms_px: float = float("nan")
    n_rods: int = 0
    rods_expected: int = 0
    pose_cov_patient: np.ndarray | None = None
    predicted_tre_mm: float = float("nan")
    predicted_tre99_mm: float = float("nan")
    detection: dict[str, Any] = field(default_factory=dict)
    candidates: list[np.ndarray] = field(default_factory=list)
    cross_check: dict[str, Any] = field(default_factory=dict)
    timing_ms: dict[str, float] = field(default_factory=dict)
    sigma_px: float = float("nan")
    design_name: str = ""
    gate: QualityGate | None = None
    stats: dict[str, Any] = field(default_factory=dict)

    def __bool__(self) -> bool:
        return self.status == OK

    @property
    def ok(self) -> bool:
        return self.status == OK

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of CONVENTIONS.md (plus the documented extra keys)."""
        d: dict[str, Any] = {
            "input": self.input,
            "status": self.status,
            "reason": self.reason,
            "patient_T_fid": _mat(self.patient_T_fid) if self.status == OK else None,
            "rms_residual_mm": _r(self.rms_mm),
            "rms_residual_px": _r(self.rms_px),
            "matches": [
                {"rod": m["rod"], "col": round(float(m["col"]), 3), "row": round(float(m["row"]), 3),
                 "residual_mm": round(float(m["residual_mm"]), 4),
                 **({"sigma_px": [round(float(v), 4) for v in m["sigma_px"]]} if "sigma_px" in m else {})}
                for m in self.matches
            ],
            "unmatched_spots": [{"col": round(float(c), 3), "row": round(float(r), 3)} for r, c in np.asarray(self.unmatched_rc).reshape(-1, 2)],
            "timing_ms": {k: round(float(v), 3) for k, v in self.timing_ms.items()},
        }
        if self.status == AMBIGUOUS:
            d["candidates"] = [_mat(T) for T in self.candidates]
        d["n_rods"] = int(self.n_rods)
        d["rods_expected"] = int(self.rods_expected)
        d["fid_T_slice"] = _mat(self.fid_T_slice) if self.status == OK else None
        d["predicted_tre_mm"] = _r(self.predicted_tre_mm)
        d["predicted_tre99_mm"] = _r(self.predicted_tre99_mm)
        if self.detection:
            d["detection"] = dict(self.detection)
        if self.cross_check:
            d["cross_check"] = {k: (_r(v) if isinstance(v, float) else v) for k, v in self.cross_check.items()}
        d["pose_covariance"] = (
            None if self.pose_cov_patient is None or self.status != OK
            else _mat(self.pose_cov_patient)
        )
        d["sigma_px"] = _r(self.sigma_px)
        d["design"] = self.design_name
        if self.gate is not None:
            d["gate"] = asdict(self.gate)
        return d
