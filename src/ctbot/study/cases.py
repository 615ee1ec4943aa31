"""One simulated case of a fiducial: a seeded slice from one of three image chains,
registered by ctbot, scored against its truth. Shared by ``ctbot design study``, the
coverage benchmark (``benchmarks/bench_coverage.py``) and ``benchmarks/bench_study.py``.

Chains:

- ``fast``: ctbot's own renderer (``ctbot.imaging.simulate.simulate_slice``);
- ``physics``: the independent physics chain (polychromatic forward projection, Poisson
  noise, water precorrection, FBP: ``ctbot.imaging.simulate.physics``), slices cached
  on disk between runs (``cache``);
- ``real``: rods rendered (by the fast renderer, no body, no noise) into real scanner CT
  slices shipped with pydicom and pydicom-data: real anatomy, noise and texture around
  the rods.

A :class:`Setting` is everything a case depends on: chain, design, pixel size, slab,
gantry tilt, dose (relative to the chains' defaults: the fast chain's noise scales as
``1 / sqrt(dose)``, the physics chain's photon count as ``dose``), clutter (blobs and
needle-like metal near the fiducial, fast chain), a cut near one end of the rods, and
the seed of every random draw.

A case's score: the status; the error of a target 80 mm from the fiducial's centre in a
random direction against the plan's 95 % / 99 % bounds computed from the result's
``pose_covariance`` (``radial_quantile``); the largest error over the six points
``predicted_tre_mm`` is predicted at (±x, ±y, ±z at 80 mm) and that prediction; and,
per matched spot, the centroid's error against the true crossing with the spot's
features (for the centroid model).

A design whose natural slicing direction is not its z axis (the fCal N-wire phantom's
is y) is posed by its natural direction: :func:`random_pose` stands the design's z axis
upright, so the case renders a copy of the design turned to put that direction along z,
and maps the truth back to the design's own frame (:func:`upright`).

Examples
--------
>>> s = Setting("fast", "ctbot-cube", 0.5, 1.0, 0.0, 7, shape=128)
>>> r = score(s)
>>> r["status"], r["n_truth"]
('ok', 6)
>>> r["err_mm"] < 0.5
True
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import numpy as np

TARGET_MM = 80.0
FAST_NOISE_HU = 15.0  # the fast chain's default noise (SliceParams.noise_hu) at dose 1
PHYSICS_I0 = 1e5  # the physics chain's default photons per bin per view (PhysicsParams.i0) at dose 1
CLUTTER_RADIUS_MM = 40.0

# Real CT slices (pydicom test data and pydicom-data): name -> (file, frame or None)
REAL_BACKGROUNDS = {
    "head-512-0.48mm": "693_UNCR.dcm",
    "ct-128-0.66mm": "CT_small.dcm",
    "ct-512-0.86mm": "explicit_VR-UN.dcm",
    "ct-512-0.43mm": "J2K_pixelrep_mismatch.dcm",
}


@dataclass(frozen=True)
class Setting:
    chain: str  # fast | physics | real
    design: str
    pixel_mm: float
    slab_mm: float
    tilt_deg: float  # gantry tilt (fast, physics); 0 for real backgrounds
    seed: int
    background: str | None = None  # real chain only
    shape: int = 256
    dose: float = 1.0  # relative to the chain's default
    n_blobs: int = 0  # clutter (fast chain): small bright blobs near the fiducial
    n_needles: int = 0  # clutter (fast chain): needle-like metal near the fiducial
    near_end: bool = False  # the slice cuts the rods near one end (outer 15 % of their height)

    def key(self) -> str:
        """A digest of the setting (the physics cache's file name); fields at their defaults
        after ``shape`` are left out, so that settings made before they existed keep their key."""
        d = asdict(self)
        for f in fields(self)[8:]:
            if d[f.name] == f.default:
                del d[f.name]
        return hashlib.sha1(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@functools.cache
def _background(name: str):
    from pydicom.data import get_testdata_file

    from ctbot.imaging.dicom import read_slice

    path = get_testdata_file(REAL_BACKGROUNDS[name])
    if path is None:
        raise FileNotFoundError(f"pydicom test file {REAL_BACKGROUNDS[name]} not found (install pydicom-data)")
    return read_slice(path)


def available_backgrounds() -> list[str]:
    out = []
    for name in REAL_BACKGROUNDS:
        try:
            _background(name)
            out.append(name)
        except Exception:  # noqa: BLE001 - a background that cannot be read is left out, and said
            pass
    return out


def rods_into(bg, design, patient_T_fid, slab_mm: float, seed: int):
    """The fiducial's rods rendered into a real slice ``bg`` (a CTSlice in HU): the rods
    alone (fast renderer, no body, no block, no noise) are added to the real pixels, then
    clipped to 12 bits; the slab thickness of the result is ``slab_mm``."""
    from dataclasses import replace

    from ctbot.imaging.simulate import HU_MAX, HU_MIN, simulate_slice

    rods, truth = simulate_slice(design, patient_T_fid, seed=seed, shape=bg.pixels.shape,
                                 pixel_spacing=bg.pixel_spacing, slice_thickness=slab_mm,
                                 patient_T_slice=bg.patient_T_slice, noise_hu=0.0, body=False,
                                 fiducial_body=False, streaks=False, quantize=False)
    air = -1000.0
    px = np.clip(bg.pixels.astype(np.float32) + (rods.pixels - air), HU_MIN, HU_MAX)
    return replace(bg, pixels=np.round(px).astype(np.float32), slice_thickness=float(slab_mm)), truth


@functools.lru_cache(maxsize=16)
def _upright_cached(text: str):
    from ctbot.fiducial import design_from_dict
    from ctbot.fiducial.analysis import natural_normal, normal_frame

    d = design_from_dict(json.loads(text))
    n = natural_normal(d)
    T = np.eye(4)
    if np.allclose(n, [0.0, 0.0, 1.0]):
        return d, T
    R = normal_frame(n)  # fid_R_up: its third column is the design's natural normal
    T[:3, :3] = R.T  # up_T_fid
    data = d.to_dict()
    for r in data["rods"]:
        r["start"], r["end"] = (R.T @ np.asarray(r["start"])).tolist(), (R.T @ np.asarray(r["end"])).tolist()
    body = data.pop("body", None)
    if body is not None and np.allclose(np.abs(R.T), np.round(np.abs(R.T))):  # an axis permutation: still a box
        lo, size = np.asarray(body["origin"], float), np.asarray(body["size"], float)
        corners = np.array([lo, lo + size]) @ R  # rows: R.T @ corner
        data["body"] = {"origin": corners.min(axis=0).tolist(), "size": np.abs(size @ R).tolist()}
    return design_from_dict(data, source=f"{d.name} turned upright"), T


def upright(design):
    """``(design_up, up_T_fid)``: the design turned so that its natural slicing direction
    (:func:`~ctbot.fiducial.analysis.natural_normal`) is its z axis, and the rotation from
    the design's frame to the turned one (the identity for the cubes and the Z-frame).
    A pose of the turned copy maps back as ``patient_T_fid = patient_T_up @ up_T_fid``."""
    return _upright_cached(json.dumps(design.to_dict(), sort_keys=True))


def _height_frac(design, patient_T_fid, P) -> float:
    """Where the slice plane crosses the body's centre line, as a fraction of the rods'
    extent along the design's z axis (0: the rods' low ends, 1: their high ends)."""
    from ctbot.transforms import invert

    F = invert(patient_T_fid) @ P  # fid_T_slice
    n, p0 = F[:3, 2], F[:3, 3]
    c = design.centre()
    if abs(n[2]) < 1e-9:
        return float("nan")
    z = c[2] + float(n @ (p0 - c)) / n[2]
    zs = np.concatenate([design.starts[:, 2], design.ends[:, 2]])
    return float((z - zs.min()) / max(zs.max() - zs.min(), 1e-9))


def _pose(d, rng, s: "Setting", P, shape, spacing):
    """The case's pose of the (upright) design ``d``: all rods cut (``random_pose``), or with
    ``near_end`` the gate's fewest rods cut by a plane in the outer 15 % of the rods' height."""
    from ctbot.imaging.simulate import random_pose
    from ctbot.registration.result import QualityGate

    kw = dict(patient_T_slice=P, shape=shape, pixel_spacing=spacing, slice_thickness=s.slab_mm)
    if not s.near_end:
        return random_pose(d, rng, **kw)
    need = QualityGate().rods_needed(len(d.rods))
    T = None
    for _ in range(200):
        T = random_pose(d, rng, min_rods=need, **kw)
        f = _height_frac(d, T, P)
        if min(f, 1 - f) < 0.15:
            return T
    return T  # no cut that near an end shows enough rods: the nearest drawn


def render(s: Setting, cache: Path | None = None, design=None):
    """(CTSlice, SliceTruth) of a setting; physics slices are cached under ``cache``.

    ``design`` (a Design) overrides the setting's name (a design not built in, e.g. a study's
    file); the truth's ``patient_T_fid`` is always in the design's own frame.
    """
    from dataclasses import replace

    from ctbot.fiducial import load_design
    from ctbot.imaging.simulate import slice_geometry, simulate_slice

    d0 = load_design(s.design if design is None else design)
    d, up_T_fid = upright(d0)
    rng = np.random.default_rng(s.seed)
    if s.chain == "real":
        bg = _background(s.background)
        T = _pose(d, rng, s, bg.patient_T_slice, bg.pixels.shape, bg.pixel_spacing)
        ct, truth = rods_into(bg, d, T, s.slab_mm, s.seed)
        return ct, replace(truth, patient_T_fid=truth.patient_T_fid @ up_T_fid)
    shape = (s.shape, s.shape)
    sp = (s.pixel_mm, s.pixel_mm)
    P = slice_geometry(shape, sp, gantry_tilt_deg=s.tilt_deg)
    T = _pose(d, rng, s, P, shape, sp)
    if s.chain == "fast":
        extra = {}
        if s.dose != 1.0:
            extra["noise_hu"] = FAST_NOISE_HU / math.sqrt(s.dose)
        if s.n_blobs or s.n_needles:
            extra.update(n_blobs=s.n_blobs, n_needles=s.n_needles, clutter_radius_mm=CLUTTER_RADIUS_MM)
        ct, truth = simulate_slice(d, T, seed=s.seed, shape=shape, pixel_spacing=sp, slice_thickness=s.slab_mm,
                                   patient_T_slice=P, **extra)
        return ct, replace(truth, patient_T_fid=truth.patient_T_fid @ up_T_fid)
    if s.chain != "physics":
        raise ValueError(f"unknown chain {s.chain!r}")
    from ctbot.imaging.simulate import SliceTruth
    from ctbot.imaging.simulate.physics import PhysicsParams, physics_slice

    f = None if cache is None else Path(cache) / f"{s.key()}.npz"
    if f is not None and f.exists():
        z = np.load(f, allow_pickle=False)
        ct, _ = simulate_slice(d, T, seed=s.seed, shape=(8, 8), pixel_spacing=sp,
                               slice_thickness=s.slab_mm, patient_T_slice=P, noise_hu=0.0)
        ct = replace(ct, pixels=z["pixels"], patient_T_slice=P)
        truth = SliceTruth.from_dict(json.loads(str(z["truth"])))
        return ct, replace(truth, patient_T_fid=truth.patient_T_fid @ up_T_fid)
    prm = PhysicsParams(i0=PHYSICS_I0 * s.dose) if s.dose != 1.0 else None
    ct, truth = physics_slice(d, T, seed=s.seed, patient_T_slice=P, shape=shape, pixel_spacing=sp,
                              slice_thickness=s.slab_mm, params=prm)
    if f is not None:
        f.parent.mkdir(parents=True, exist_ok=True)
        tmp = f.with_suffix(".tmp.npz")
        np.savez_compressed(tmp, pixels=ct.pixels, truth=json.dumps(truth.to_dict()))
        tmp.replace(f)
    return ct, replace(truth, patient_T_fid=truth.patient_T_fid @ up_T_fid)


def _prior(design_name: str) -> dict:
    """The registration prior a user of the design gives: the Z-frame is symmetric under a
    half-turn, and its users give the prior its docs ask for, the direction its +z points to
    (random_pose: within 30 deg of patient +z; "normal" would be wrong for a real slice whose
    normal points to -z). No prior for the others."""
    return {"prior_z": [0.0, 0.0, 1.0]} if design_name == "zframe" else {}


def _random_unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def score(s: Setting, cache: Path | None = None, design=None) -> dict:
    """Register the case's slice and score it against the truth (a JSON-ready dict).

    ``design`` (a Design) overrides the setting's design name, as in :func:`render`.
    """
    import time

    from ctbot.fiducial import load_design
    from ctbot.imaging.detect import detect_spots
    from ctbot.registration import register

    d = load_design(s.design if design is None else design)
    t0 = time.perf_counter()
    ct, truth = render(s, cache, design=d)
    t1 = time.perf_counter()
    r = register(ct, d, **_prior(s.design))
    t2 = time.perf_counter()
    spots = detect_spots(ct, d)
    out = dict(setting=asdict(s), status=r.status, reason=r.reason, n_rods=r.n_rods,
               n_truth=len(truth.spots), sigma_px=r.sigma_px, predicted_tre_mm=r.predicted_tre_mm,
               noise_scale=r.stats.get("noise_scale") if r.stats else None,
               n_candidates=len(r.candidates), height_frac=_height_frac(d, truth.patient_T_fid, truth.patient_T_slice),
               render_ms=(t1 - t0) * 1e3, register_ms=(t2 - t1) * 1e3)
    # the spots: every detected centre within 1.5 px of a true crossing, with its features
    trc = truth.spots_rc
    spacing_xy = np.array(ct.pixel_spacing)[::-1]
    truth_xy = trc[:, ::-1] * spacing_xy
    sp_list = []
    for k, t in enumerate(truth.spots):
        if not len(spots) or t.get("partial"):
            continue
        dd = np.linalg.norm(spots.rc_img - trc[k], axis=1)
        i = int(np.argmin(dd))
        if dd[i] > 1.5:
            continue
        others = np.delete(truth_xy, k, axis=0)
        near = float(np.min(np.linalg.norm(others - truth_xy[k], axis=1))) if len(others) else float("inf")
        sp_list.append(dict(rod=t["rod"], d_row=float(spots.rc_img[i, 0] - trc[k, 0]),
                            d_col=float(spots.rc_img[i, 1] - trc[k, 1]), sigma_px=float(spots.sigma_px[i]),
                            width_mm=float(spots.width_mm[i]), length_mm=float(spots.length_mm[i]),
                            peak=float(spots.peak[i]), neighbour_mm=near))
    out["spots"] = sp_list
    # the centres the registration used (re-measured once the pose was known), same truth
    by_rod = {t["rod"]: trc[k] for k, t in enumerate(truth.spots) if not t.get("partial")}
    out["final_spots"] = [dict(rod=m["rod"], d_row=float(m["row"] - by_rod[m["rod"]][0]),
                               d_col=float(m["col"] - by_rod[m["rod"]][1]),
                               sigma_col=m.get("sigma_px", [math.nan] * 2)[0],
                               sigma_row=m.get("sigma_px", [math.nan] * 2)[1])
                          for m in r.matches if m["rod"] in by_rod]
    out.update(chi2=r.stats.get("chi2") if r.stats else None, dof=r.stats.get("dof") if r.stats else None,
               predicted_tre99_mm=r.predicted_tre99_mm)
    # the pose against the truth; for a pose the gate refused, under "refused": what a
    # different bound would have let through
    if r.patient_T_fid is not None:
        out.update(_pose_scores(d, s, truth, r.patient_T_fid, r.pose_cov_patient))
    elif r.fid_T_slice is not None and r.pose_cov_patient is not None:
        out["refused"] = _pose_scores(d, s, truth, ct.patient_T_slice @ np.linalg.inv(r.fid_T_slice),
                                      r.pose_cov_patient)
    return out


def _pose_scores(d, s: Setting, truth, Te, cov) -> dict:
    """A pose's error against the truth 80 mm away, with its 95/99 % bounds."""
    from ctbot.planning.uncertainty import radial_quantile, registration_point_cov

    rng = np.random.default_rng(s.seed + 7919)
    c = d.centre()
    Tt = truth.patient_T_fid
    u = _random_unit(rng)
    p_fid = np.append(c + TARGET_MM * u, 1.0)
    e = (Te - Tt) @ p_fid
    C = registration_point_cov(cov, (Te @ p_fid)[:3])
    out = dict(err_mm=float(np.linalg.norm(e[:3])), bound95_mm=radial_quantile(C, 0.95),
               bound99_mm=radial_quantile(C, 0.99))
    six = np.column_stack([c + TARGET_MM * np.vstack([np.eye(3), -np.eye(3)]), np.ones(6)])
    E6 = np.linalg.norm(((Te - Tt) @ six.T)[:3], axis=0)
    out["err6_max_mm"] = float(E6.max())
    # the error at the point predicted_tre_mm refers to: worst predicted of the six
    pred6 = [math.sqrt(np.trace(registration_point_cov(cov, (Te @ q)[:3]))) for q in six]
    out["err_at_pred_mm"] = float(E6[int(np.argmax(pred6))])
    return out


def thick_slab(s: Setting, cache: Path | None = None) -> dict:
    """Share of the true rod crossings found (a detected spot within 1 px) with the fixed
    +2000 HU threshold and with the design-derived one, and the slice's registration
    status with each."""
    from ctbot.fiducial import load_design
    from ctbot.imaging.detect import detect_spots
    from ctbot.registration import register_slice

    d = load_design(s.design)
    ct, truth = render(s, cache)
    trc = truth.spots_rc
    prior = _prior(s.design)
    out = {"setting": asdict(s), "n_truth": len(trc)}
    for name, thr in (("fixed", 2000.0), ("derived", None)):
        sp = detect_spots(ct, d, threshold=thr)
        found = 0
        if len(sp) and len(trc):
            D = np.linalg.norm(trc[:, None] - sp.rc_img[None], axis=2)
            found = int((D.min(axis=1) < 1.0).sum())
        r = register_slice(ct, d, threshold=thr, **prior)
        out[name] = {"found": found, "threshold": float(sp.threshold), "status": r.status,
                     "false_spots": int(len(sp) - found)}
    return out


def touching(s: Setting, cache: Path | None = None) -> dict:
    """A bright blob (1.2 mm FWHM-ish, +6000 HU) rendered 1-2 mm from one rod's spot, plus
    ``clutter`` 30 blobs and 3 needle-like objects around the fiducial (fast chain): the
    robust fit should leave the merged spot out and still give the pose from the others."""
    from dataclasses import replace

    from ctbot.fiducial import load_design
    from ctbot.imaging.simulate import HU_MAX, HU_MIN, random_pose, slice_geometry, simulate_slice
    from ctbot.registration import register_slice

    d = load_design(s.design)
    rng = np.random.default_rng(s.seed)
    shape = (s.shape, s.shape)
    sp = (s.pixel_mm, s.pixel_mm)
    P = slice_geometry(shape, sp, gantry_tilt_deg=s.tilt_deg)
    T = random_pose(d, rng, patient_T_slice=P, shape=shape, pixel_spacing=sp, slice_thickness=s.slab_mm)
    ct, truth = simulate_slice(d, T, seed=s.seed, shape=shape, pixel_spacing=sp, slice_thickness=s.slab_mm,
                               patient_T_slice=P, n_blobs=30, n_needles=3, clutter_radius_mm=40.0)
    rc = truth.spots_rc
    k = int(rng.integers(len(rc)))
    ang = rng.uniform(0, 2 * np.pi)
    dist = rng.uniform(1.0, 2.0) + float(d.diameters[k]) / 2
    c = rc[k] + dist / s.pixel_mm * np.array([np.sin(ang), np.cos(ang)])
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    blob = 6000.0 * np.exp(-((yy - c[0]) ** 2 + (xx - c[1]) ** 2) / (2 * (0.5 / s.pixel_mm) ** 2))
    ct = replace(ct, pixels=np.round(np.clip(ct.pixels + blob, HU_MIN, HU_MAX)).astype(np.float32))
    prior = _prior(s.design)
    r = register_slice(ct, d, **prior)
    out = {"setting": asdict(s), "status": r.status, "reason": r.reason, "touched_rod": truth.spots[k]["rod"],
           "dropped": (r.stats or {}).get("dropped_spots", []), "gap_mm": dist - float(d.diameters[k]) / 2}
    if r.patient_T_fid is not None:
        c0 = d.centre()
        six = np.column_stack([c0 + TARGET_MM * np.vstack([np.eye(3), -np.eye(3)]), np.ones(6)])
        out["err6_max_mm"] = float(np.linalg.norm(((r.patient_T_fid - truth.patient_T_fid) @ six.T)[:3], axis=0).max())
        out["touched_matched"] = any(m["rod"] == truth.spots[k]["rod"] for m in r.matches)
    return out
