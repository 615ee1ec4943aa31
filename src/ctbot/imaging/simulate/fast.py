"""The fast renderer: analytic partial volume, blur, noise, streaks; :func:`simulate_slice`, :func:`simulate_series`.

Large smooth objects (body, block, big regions) are box-integrated at pixel resolution;
small ones (rods, needles, blobs) on a grid ``supersample`` times finer, over the slab
depth, blurred by the pixel aperture and the PSF *before* sampling at pixel centres.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage

from ctbot.errors import InputError
from ctbot.fiducial.design import Design, load_design
from ctbot.transforms import as_rigid, invert
from ctbot.imaging.slice import CTSlice
from ctbot.imaging.simulate.params import (
    AIR_HU,
    FAT_HU,
    HU_MAX,
    HU_MIN,
    TISSUE_HU,
    SliceParams,
    _SEED_KINDS,
    _check_int,
    _check_positive,
    _check_shape,
    _check_spacing,
    _rng,
)
from ctbot.imaging.simulate.scene import (
    Needle,
    _Box,
    _build_scene,
    _Cyl,
    _Ellipsoid,
    _Geom,
    _Scene,
    _Sphere,
    random_pose,
    slice_geometry,
)
from ctbot.imaging.simulate.truth import SliceTruth, _truth

__all__ = ["simulate_slice", "simulate_series"]

_MAX_POINTS_PER_CHUNK = 1_500_000


def simulate_slice(design: Design | str | None = None, patient_T_fid=None, *, seed=0, shape=(512, 512),
                   pixel_spacing=(0.5, 0.5), slice_thickness: float = 1.0, slice_z: float | None = None,
                   gantry_tilt_deg: float | None = None, patient_T_slice=None, params: SliceParams | None = None,
                   needle: Needle | dict | None = None, pose_kwargs: dict | None = None,
                   **overrides) -> tuple[CTSlice, SliceTruth]:
    """Render one CT slice of a fiducial, with its ground truth.

    Parameters
    ----------
    design : Design, path, built-in name or None (the default, ``ctbot-facecube``)
    patient_T_fid : array_like (4, 4), optional
        Pose of the fiducial; default :func:`random_pose` (all rods cut, ``pose_kwargs``
        passed on).
    seed : int or numpy.random.Generator
        All randomness (pose, clutter, streaks, noise, UIDs) comes from it.
    shape : (rows, cols)
    pixel_spacing : (row_mm, col_mm)
    slice_thickness : float
        Slab thickness T, mm (rectangular profile centred on the plane).
    slice_z, gantry_tilt_deg : float, optional
        Table position (mm) and tilt (degrees) of :func:`slice_geometry`; default 0.
    patient_T_slice : array_like (4, 4), optional
        Any slice plane instead (exclusive with ``slice_z`` / ``gantry_tilt_deg``).
    params : SliceParams, optional
        How to render: noise, blur, attenuations, body, block, streaks, clutter, missing
        rods, supersampling, quantisation; default ``SliceParams()``.
    needle : Needle or dict, optional
        A control-scan needle (``{"tip": [...], "entry": [...], "diameter_mm": 1.2}``).
    pose_kwargs : dict, optional
        Passed on to :func:`random_pose` when ``patient_T_fid`` is not given.
    **overrides
        :class:`SliceParams` fields, replacing those of ``params``
        (``simulate_slice(d, noise_hu=0, n_blobs=3)``).

    Returns
    -------
    ct : CTSlice
        Pixels in HU (float32), geometry, UIDs (deterministic from ``seed``).
    truth : SliceTruth

    Raises
    ------
    InputError
        A bad parameter (named, with its value), or an unknown keyword.

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.simulate import SliceParams, simulate_slice
    >>> ct, truth = simulate_slice(builtin_design(), seed=2, shape=(96, 96), n_blobs=2)
    >>> [o["kind"] for o in truth.outliers]
    ['blob', 'blob']
    >>> clean = SliceParams(noise_hu=0, streaks=False)
    >>> _, t2 = simulate_slice(builtin_design(), seed=2, shape=(96, 96), params=clean, n_blobs=2)
    >>> t2.params["noise_hu"], t2.params["n_blobs"]
    (0.0, 2)
    """
    _rng(seed)  # validated here, used by simulate_series
    if patient_T_slice is not None and (slice_z is not None or gantry_tilt_deg is not None):
        raise InputError("give either `patient_T_slice` or `slice_z`/`gantry_tilt_deg`, not both")
    rows, cols = _check_shape(shape)
    spacing = _check_spacing(pixel_spacing)
    if patient_T_slice is None:
        P = slice_geometry((rows, cols), spacing, slice_z=0.0 if slice_z is None else slice_z,
                           gantry_tilt_deg=0.0 if gantry_tilt_deg is None else gantry_tilt_deg)
    else:
        P = as_rigid(patient_T_slice, "patient_T_slice")
    prm = SliceParams.build(params, overrides)
    out = simulate_series(design, patient_T_fid, n_slices=1, spacing_mm=1.0, seed=seed, shape=(rows, cols),
                          pixel_spacing=spacing, slice_thickness=slice_thickness, patient_T_slice=P, params=prm,
                          needle=needle, pose_kwargs=pose_kwargs)
    return out[0]


def simulate_series(design: Design | str | None = None, patient_T_fid=None, *, n_slices: int, spacing_mm: float,
                    seed=0, shape=(512, 512), pixel_spacing=(0.5, 0.5), slice_thickness: float = 1.0,
                    slice_z: float | None = None, gantry_tilt_deg: float | None = None, patient_T_slice=None,
                    params: SliceParams | None = None, needle: Needle | dict | None = None,
                    pose_kwargs: dict | None = None, **overrides) -> list[tuple[CTSlice, SliceTruth]]:
    """Render a series (a volume) of consecutive slices of one 3-D scene.

    The slices are the central plane (from ``slice_z``/``gantry_tilt_deg`` or
    ``patient_T_slice``, as in :func:`simulate_slice`) moved along the table axis
    (patient z) by ``(k - (n_slices - 1) / 2) * spacing_mm``, k = 0..n-1, as a scanner
    moves its table: with a tilted gantry the normal distance between slices is
    ``spacing_mm * cos(tilt)`` and the stack is sheared. Clutter is a 3-D scene spread
    over the series' extent, consistent from slice to slice; each slice has its own noise.
    All slices share the study and series UIDs.

    Parameters
    ----------
    n_slices : int
        1 to 10000.
    spacing_mm : float
        Table increment between slices, mm.
    design, patient_T_fid, seed, shape, pixel_spacing, slice_thickness
        As in :func:`simulate_slice`.
    slice_z, gantry_tilt_deg, patient_T_slice, params, needle, pose_kwargs, **overrides
        As in :func:`simulate_slice`.

    Returns
    -------
    list of (CTSlice, SliceTruth), in table order (increasing patient z).

    Examples
    --------
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.imaging.simulate import simulate_series
    >>> vol = simulate_series(builtin_design(), n_slices=3, spacing_mm=2.0, seed=4, shape=(96, 96))
    >>> [round(float(ct.patient_T_slice[2, 3]), 3) for ct, _ in vol]
    [-2.0, 0.0, 2.0]
    """
    design = load_design(design)
    gen = _rng(seed)
    n = _check_int(n_slices, "n_slices", 1, 10000)
    dz = _check_positive(spacing_mm, "spacing_mm")
    if patient_T_slice is not None and (slice_z is not None or gantry_tilt_deg is not None):
        raise InputError("give either `patient_T_slice` or `slice_z`/`gantry_tilt_deg`, not both")
    rows, cols = _check_shape(shape)
    spacing = _check_spacing(pixel_spacing)
    T_slab = _check_positive(slice_thickness, "slice_thickness")
    prm = SliceParams.build(params, overrides)
    unknown = sorted(set(prm.missing_rods) - set(design.ids))
    if unknown:
        raise InputError(f"`missing_rods` {unknown} are not rods of design {design.name!r} (rods: {', '.join(design.ids)})")
    ndl = None if needle is None else Needle.from_any(needle)
    if patient_T_slice is None:
        P0 = slice_geometry((rows, cols), spacing, slice_z=0.0 if slice_z is None else slice_z,
                            gantry_tilt_deg=0.0 if gantry_tilt_deg is None else gantry_tilt_deg)
    else:
        P0 = as_rigid(patient_T_slice, "patient_T_slice")
    if n > 1 and abs(P0[2, 2]) < 0.5:
        raise InputError("a series moves the table along patient z; the slice plane must be within 60 degrees of axial")
    if patient_T_fid is None:
        kw = dict(pose_kwargs or {})
        kw.setdefault("slice_thickness", T_slab)
        patient_T_fid = random_pose(design, gen, patient_T_slice=P0, shape=(rows, cols), pixel_spacing=spacing, **kw)
    elif pose_kwargs:
        raise InputError("`pose_kwargs` only applies when `patient_T_fid` is not given")
    T_fid = as_rigid(patient_T_fid, "patient_T_fid")

    offsets = (np.arange(n) - (n - 1) / 2) * dz
    planes = []
    for o in offsets:
        P = P0.copy()
        P[2, 3] += o
        planes.append(P)
    geom0 = _Geom(P0, (rows, cols), spacing, T_slab)
    normal_extent = abs(offsets[-1] - offsets[0]) * abs(P0[2, 2])
    scene = _build_scene(design, T_fid, geom0, normal_extent, ndl, prm, gen)
    salt = int(gen.integers(0, 2**62))
    record = dict(shape=[rows, cols], pixel_spacing=list(spacing), slice_thickness=T_slab,
                  gantry_tilt_deg=round(math.degrees(math.atan2(P0[2, 1], P0[1, 1])), 9), **prm.to_dict(),
                  seed=int(seed) if isinstance(seed, _SEED_KINDS) else None, n_slices=n, spacing_mm=dz,
                  hu_range=[HU_MIN, HU_MAX], simulator="ctbot.imaging.simulate")
    study_uid = _uid(salt, "study")
    series_uid = _uid(salt, "series")
    results = []
    for k, P in enumerate(planes):
        geom = _Geom(P, (rows, cols), spacing, T_slab)
        pixels = _render(scene, geom, prm, gen)
        truth = _truth(design, T_fid, geom, scene, prm.missing_rods, ndl, record)
        ct = CTSlice(pixels, pixel_spacing=spacing, slice_thickness=T_slab, patient_T_slice=P, modality="CT",
                     is_hu=True, series_uid=series_uid, instance_uid=_uid(salt, f"instance{k}"), study_uid=study_uid,
                     source=f"simulated ({design.name}, seed {record['seed']}, slice {k + 1}/{n})")
        results.append((ct, truth))
    return results


# --------------------------------------------------------------------------- rendering


def _render(scene: _Scene, geom: _Geom, prm: SliceParams, gen) -> np.ndarray:
    """One slice of ``scene`` in HU (float32): the pixels of :func:`simulate_series`."""
    rows, cols = geom.shape
    sr, sc = geom.spacing
    ss = prm.supersample
    sig = prm.blur_mm / (2 * math.sqrt(2 * math.log(2)))
    sig_px = (sig / sr, sig / sc)
    # 1. the large, smooth things, box-integrated at pixel resolution
    img = np.full((rows, cols), AIR_HU, np.float64)
    if scene.body is not None:
        _paint_body(img, scene.body, geom)
    if scene.block is not None:
        _paint(img, scene.block, geom, max(2, ss // 3), 4)
    fine, metal_cuts = [], []  # small objects for the fine path; (x, y, strength) for streaks
    prims = [pr for c in scene.clutter for pr in c.prims] + [cyl for _, cyl in scene.rods]
    if scene.needle is not None:
        prims.append(scene.needle)
    for prim in prims:
        if prim.metal or _size(prim) < 6.0:
            fine.append(prim)
        else:
            _paint(img, prim, geom, max(2, ss // 3), None)
        if prim.metal:
            metal_cuts.extend(_metal_cuts(prim, geom, prm.rod_hu))
    # 2. the small ones (rods, needles, blobs): fine grid, blurred before sampling
    adds = []
    for prim in fine:
        res = _fine_contribution(prim, geom, ss, img, sig_px)
        if res is False:  # too big for the fine grid (a long in-plane needle)
            _paint(img, prim, geom, ss, None)
        elif res is not None:
            adds.append(res)
    if prm.blur_mm > 0:
        img = ndimage.gaussian_filter(img, sig_px, mode="nearest", truncate=4.0)
    for r0, c0, v in adds:
        img[r0:r0 + v.shape[0], c0:c0 + v.shape[1]] += v
    if prm.streaks and prm.streak_hu > 0 and metal_cuts:
        _add_streaks(img, metal_cuts, geom, prm.streak_hu, np.random.default_rng([scene.streak_seed, *_plane_key(geom)]))
    if prm.noise_hu > 0:
        noise = gen.standard_normal((rows, cols))
        if prm.noise_corr_mm > 0:
            sn = prm.noise_corr_mm / (2 * math.sqrt(2 * math.log(2)))
            sn_px = (sn / sr, sn / sc)
            noise = ndimage.gaussian_filter(noise, sn_px, mode="wrap")
            delta = np.zeros((int(8 * sn_px[0]) * 2 + 3, int(8 * sn_px[1]) * 2 + 3))
            delta[delta.shape[0] // 2, delta.shape[1] // 2] = 1.0
            noise /= math.sqrt(float(np.sum(ndimage.gaussian_filter(delta, sn_px, mode="constant") ** 2)))
        img += prm.noise_hu * noise
    np.clip(img, HU_MIN, HU_MAX, out=img)
    if prm.quantize:
        np.rint(img, out=img)
    return img.astype(np.float32)


def _plane_key(geom: _Geom) -> list[int]:
    # streak pattern differs from slice to slice of a series, deterministically
    return [int(abs(round(v * 1000))) % (2**31) for v in geom.P[:3, 3]]


def _size(prim) -> float:
    if isinstance(prim, _Cyl):
        return prim.radius * 2
    if isinstance(prim, _Sphere):
        return prim.radius * 2
    if isinstance(prim, _Ellipsoid):
        return float(prim.semi.min() * 2)
    return 1e9


def _paint_body(img: np.ndarray, body: dict, geom: _Geom) -> None:
    """Elliptic cylinder along patient z: fat layer, soft tissue, a vertebra. Analytic, anti-aliased."""
    rows, cols = geom.shape
    sr, sc = geom.spacing
    P = geom.P
    # patient x, y of every pixel centre (the body is a cylinder along z: z does not matter)
    cc = np.arange(cols) * sc
    rr = np.arange(rows) * sr
    px = P[0, 3] + P[0, 0] * cc[None, :] + P[0, 1] * rr[:, None]
    py = P[1, 3] + P[1, 0] * cc[None, :] + P[1, 1] * rr[:, None]
    x = px - body["centre"][0]
    y = py - body["centre"][1]
    pix = min(sr, sc)

    def cover(a, b, cx=0.0, cy=0.0):
        xx, yy = x - cx, y - cy
        rho = np.sqrt((xx / a) ** 2 + (yy / b) ** 2)
        g = np.sqrt((xx / a**2) ** 2 + (yy / b**2) ** 2) / np.maximum(rho, 1e-9)
        sd = (rho - 1) / np.maximum(g, 1e-9)  # ~ signed distance, mm
        return np.clip(0.5 - sd / pix, 0.0, 1.0)

    a, b, f = body["a"], body["b"], body["fat_mm"]
    layers = [
        (cover(a, b), FAT_HU),
        (cover(a - f, b - f), TISSUE_HU),
        (cover(0.35 * a, 0.3 * b, -0.35 * a, -0.1 * b), 60.0),  # an organ (liver-like)
        (cover(0.10 * a, 0.09 * b, 0.0, 0.62 * b), 900.0),  # vertebral body: cortex
        (cover(0.10 * a - 1.5, 0.09 * b - 1.5, 0.0, 0.62 * b), 250.0),  # cancellous bone
    ]
    for frac, hu in layers:
        img += frac * (hu - img)


def _paint(img: np.ndarray, prim, geom: _Geom, ss: int, nd: int | None) -> None:
    res = _fraction(prim, geom, ss, nd)
    if res is None:
        return
    r0, c0, frac = res
    view = img[r0:r0 + frac.shape[0], c0:c0 + frac.shape[1]]
    view += frac * (prim.hu - view)


def _shape(prim, geom: _Geom, ss: int, nd: int | None):
    """Where and what ``prim`` is in this slab: (ext_lo, ext_hi, inside, seg2d, nd) or None.

    ``ext_lo``/``ext_hi``: its in-plane bounding box (slice x, y mm) within the slab;
    ``inside(x, y, z)``: indicator on slice-frame points (broadcasting); ``seg2d``: for
    cylinders, (a, b, limit) — points farther than ``limit`` from the 2-D segment a-b are
    outside; ``nd``: depth samples across the slab.
    """
    T = geom.T
    sr, sc = geom.spacing
    rows, cols = geom.shape
    half = T / 2
    if isinstance(prim, _Cyl):
        a = geom.to_slice(prim.p0)
        b = geom.to_slice(prim.p1)
        L = float(np.linalg.norm(b - a))
        u = (b - a) / L
        r = prim.radius
        zlo, zhi = -half - r, half + r
        if abs(u[2]) < 1e-12:
            if not zlo <= a[2] <= zhi:
                return None
            t0, t1 = 0.0, L
        else:
            ta, tb = (zlo - a[2]) / u[2], (zhi - a[2]) / u[2]
            t0, t1 = max(0.0, min(ta, tb)), min(L, max(ta, tb))
            if t0 > t1:
                return None
        qa, qb = a + t0 * u, a + t1 * u
        ext_lo = np.minimum(qa[:2], qb[:2]) - r
        ext_hi = np.maximum(qa[:2], qb[:2]) + r
        ref = qa
        lam_lo, lam_hi = -t0, L - t0
        shift_px = T * math.hypot(u[0], u[1]) / max(abs(u[2]), 1e-9) / min(sr, sc)
        if nd is None:
            nd = int(np.clip(math.ceil(max(8.0, ss * shift_px, 4 * T / r)), 8, 64))

        def inside(x, y, z):
            dx, dy, dz = x - ref[0], y - ref[1], z - ref[2]
            lam = dx * u[0] + dy * u[1] + dz * u[2]
            d2 = dx * dx + dy * dy + dz * dz - lam * lam
            return (d2 < r * r) & (lam >= lam_lo) & (lam <= lam_hi)

        seg2d = (qa[:2], qb[:2], r + 0.5 * math.hypot(sr, sc))
    elif isinstance(prim, _Sphere):
        c = geom.to_slice(prim.c)
        R = prim.radius
        if abs(c[2]) > half + R:
            return None
        ext_lo, ext_hi = c[:2] - R, c[:2] + R
        if nd is None:
            nd = int(np.clip(math.ceil(4 * T / R), 8, 32))

        def inside(x, y, z):
            return (x - c[0]) ** 2 + (y - c[1]) ** 2 + (z - c[2]) ** 2 < R * R

        seg2d = None
    elif isinstance(prim, _Ellipsoid):
        c = geom.to_slice(prim.c)
        A = geom.S[:3, :3] @ prim.axes  # columns: axes in slice frame
        s = prim.semi
        half_ext = np.sqrt(((A * s[None, :]) ** 2).sum(axis=1))
        if abs(c[2]) > half + half_ext[2]:
            return None
        ext_lo, ext_hi = c[:2] - half_ext[:2], c[:2] + half_ext[:2]
        if nd is None:
            nd = 4
        M = (A / s[None, :]).T  # rows: axis_k / s_k

        def inside(x, y, z):
            dx, dy, dz = x - c[0], y - c[1], z - c[2]
            acc = 0.0
            for k in range(3):
                acc = acc + (dx * M[k, 0] + dy * M[k, 1] + dz * M[k, 2]) ** 2
            return acc < 1.0

        seg2d = None
    elif isinstance(prim, _Box):
        F = geom.S @ prim.patient_T_box  # slice_T_box
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float) * prim.size + prim.lo
        cs = corners @ F[:3, :3].T + F[:3, 3]
        if cs[:, 2].min() > half or cs[:, 2].max() < -half:
            return None
        ext_lo, ext_hi = cs[:, :2].min(axis=0), cs[:, :2].max(axis=0)
        if nd is None:
            nd = 4
        B = invert(F)  # box_T_slice
        lo, hi = prim.lo, prim.lo + prim.size

        def inside(x, y, z):
            ok = True
            for k in range(3):
                q = x * B[k, 0] + y * B[k, 1] + z * B[k, 2] + B[k, 3]
                ok = ok & (q >= lo[k]) & (q <= hi[k])
            return ok

        seg2d = None
    else:  # pragma: no cover
        raise TypeError(prim)
    return ext_lo, ext_hi, inside, seg2d, nd


def _fraction(prim, geom: _Geom, ss: int, nd: int | None):
    """Fraction of each pixel x slab occupied by ``prim``: (r0, c0, frac (h, w)) or None.

    Box integration over the pixel (``ss`` x ``ss`` sub-samples) and the slab (``nd``).
    """
    sh = _shape(prim, geom, ss, nd)
    if sh is None:
        return None
    ext_lo, ext_hi, inside, seg2d, nd = sh
    sr, sc = geom.spacing
    rows, cols = geom.shape
    T = geom.T
    c_lo = max(0, int(math.floor(ext_lo[0] / sc - 0.5)))
    c_hi = min(cols - 1, int(math.ceil(ext_hi[0] / sc + 0.5)))
    r_lo = max(0, int(math.floor(ext_lo[1] / sr - 0.5)))
    r_hi = min(rows - 1, int(math.ceil(ext_hi[1] / sr + 0.5)))
    if c_lo > c_hi or r_lo > r_hi:
        return None
    h, w = r_hi - r_lo + 1, c_hi - c_lo + 1
    rr, cc = np.mgrid[r_lo:r_hi + 1, c_lo:c_hi + 1]
    xs = (cc * sc).ravel().astype(float)
    ys = (rr * sr).ravel().astype(float)
    idx = np.arange(h * w)
    if seg2d is not None:
        pa, pb, lim = seg2d
        keep = _dist_points_segment_2d(xs, ys, pa, pb) <= lim
        idx, xs, ys = idx[keep], xs[keep], ys[keep]
    frac = np.zeros(h * w)
    if idx.size == 0:
        return None
    off = (np.arange(ss) + 0.5) / ss - 0.5
    ox = (off[None, :] * sc + 0 * off[:, None]).ravel()  # (ss*ss,)
    oy = (off[:, None] * sr + 0 * off[None, :]).ravel()
    zs = ((np.arange(nd) + 0.5) / nd - 0.5) * T
    per_px = ss * ss * nd
    chunk = max(1, _MAX_POINTS_PER_CHUNK // per_px)
    for s0 in range(0, idx.size, chunk):
        sl = slice(s0, s0 + chunk)
        x = (xs[sl, None] + ox[None, :])[:, :, None]
        y = (ys[sl, None] + oy[None, :])[:, :, None]
        z = zs[None, None, :]
        frac[idx[sl]] = inside(x, y, z).mean(axis=(1, 2))
    frac = frac.reshape(h, w)
    if not frac.any():
        return None
    return r_lo, c_lo, frac


def _fine_contribution(prim, geom: _Geom, ss: int, I0: np.ndarray, sig_px: tuple[float, float]):
    """Blurred contribution of a small object, rendered on a grid ``ss`` times finer.

    The object's occupancy (integrated over the slab) is computed on the fine grid, turned
    into a contribution ``f * (hu - background)``, integrated over the pixel aperture
    (box of one pixel), blurred by the Gaussian PSF and *then* sampled at the pixel
    centres. Sampling after the blur keeps the centroid of a symmetric spot on its true
    centre (box integration at pixel resolution shifts it by up to ~0.05 px).

    Returns (r0, c0, values (h, w)), None when the object misses the slab, or ``False``
    when it is too large for the fine grid (the caller falls back to box integration).
    """
    sh = _shape(prim, geom, ss, None)
    if sh is None:
        return None
    ext_lo, ext_hi, inside, seg2d, nd = sh
    sr, sc = geom.spacing
    rows, cols = geom.shape
    m = int(math.ceil(4.0 * max(sig_px) + 1.0))
    c_lo = max(0, int(math.floor(ext_lo[0] / sc)) - m)
    c_hi = min(cols - 1, int(math.ceil(ext_hi[0] / sc)) + m)
    r_lo = max(0, int(math.floor(ext_lo[1] / sr)) - m)
    r_hi = min(rows - 1, int(math.ceil(ext_hi[1] / sr)) + m)
    if c_lo > c_hi or r_lo > r_hi:
        return None
    h, w = r_hi - r_lo + 1, c_hi - c_lo + 1
    H, W = h * ss, w * ss
    if H * W * nd > 2 * _MAX_POINTS_PER_CHUNK:
        return False
    half = (ss - 1) / 2
    ys_f = (r_lo + (np.arange(H) - half) / ss) * sr
    xs_f = (c_lo + (np.arange(W) - half) / ss) * sc
    Y, X = np.meshgrid(ys_f, xs_f, indexing="ij")
    xs, ys = X.ravel(), Y.ravel()
    idx = np.arange(H * W)
    if seg2d is not None:
        pa, pb, lim = seg2d
        keep = _dist_points_segment_2d(xs, ys, pa, pb) <= lim
        idx, xs, ys = idx[keep], xs[keep], ys[keep]
    if idx.size == 0:
        return None
    f = np.zeros(H * W)
    zs = ((np.arange(nd) + 0.5) / nd - 0.5) * geom.T
    chunk = max(1, _MAX_POINTS_PER_CHUNK // nd)
    for s0 in range(0, idx.size, chunk):
        sl = slice(s0, s0 + chunk)
        f[idx[sl]] = inside(xs[sl, None], ys[sl, None], zs[None, :]).mean(axis=1)
    if not f.any():
        return None
    bg = np.repeat(np.repeat(I0[r_lo:r_hi + 1, c_lo:c_hi + 1], ss, axis=0), ss, axis=1)
    contrib = f.reshape(H, W) * (prim.hu - bg)
    if ss > 1:
        contrib = ndimage.uniform_filter(contrib, size=ss, mode="constant")
    if max(sig_px) > 0:
        contrib = ndimage.gaussian_filter(contrib, (sig_px[0] * ss, sig_px[1] * ss), mode="constant", truncate=4.0)
    k0 = int(half)
    return r_lo, c_lo, contrib[k0::ss, k0::ss]


def _metal_cuts(cyl: _Cyl, geom: _Geom, rod_hu: float) -> list[tuple[float, float, float, bool]]:
    """Where a metal cylinder crosses the slab, for streaks: [(x_mm, y_mm, strength, across)]."""
    a, b = geom.to_slice(cyl.p0), geom.to_slice(cyl.p1)
    d = b - a
    L = float(np.linalg.norm(d))
    u = d / L
    strength = (cyl.radius / 0.5) ** 2 * cyl.hu / max(rod_hu, 1.0)
    half = geom.T / 2
    if abs(u[2]) > 0.3:  # across the slab: one cut
        t = -a[2] / u[2]
        if -half / abs(u[2]) <= t <= L + half / abs(u[2]):
            q = a + np.clip(t, 0, L) * u
            return [(float(q[0]), float(q[1]), strength, True)]
        return []
    # (nearly) in the slab: a row of weak cuts along the visible part
    ts = np.linspace(0, L, max(2, int(L / 5.0) + 1))
    pts = a[None, :] + ts[:, None] * u[None, :]
    vis = np.abs(pts[:, 2]) <= half + cyl.radius
    return [(float(q[0]), float(q[1]), strength / max(1, vis.sum()), False) for q in pts[vis]]


def _add_streaks(img, cuts, geom: _Geom, amp: float, srng) -> None:
    """Faint radial bright/dark streaks from each metal cut, dark bands between pairs."""
    rows, cols = geom.shape
    sr, sc = geom.spacing
    reach = 45.0  # mm
    for x0, y0, s, _ in cuts:
        c_lo, c_hi = max(0, int((x0 - reach) / sc)), min(cols, int((x0 + reach) / sc) + 1)
        r_lo, r_hi = max(0, int((y0 - reach) / sr)), min(rows, int((y0 + reach) / sr) + 1)
        if c_lo >= c_hi or r_lo >= r_hi:
            continue
        X = np.arange(c_lo, c_hi) * sc - x0
        Y = np.arange(r_lo, r_hi) * sr - y0
        X, Y = np.meshgrid(X, Y)
        rad = np.hypot(X, Y)
        taper = np.exp(-rad / 20.0) * (1 - np.exp(-(rad / 1.5) ** 2))
        acc = np.zeros_like(rad)
        for _ in range(6):
            th = srng.random() * math.pi
            a_k = (srng.random() * 2 - 1) * amp * math.sqrt(s)
            w = 0.4 + 0.6 * srng.random()
            dperp = X * math.sin(th) - Y * math.cos(th)
            acc += a_k * np.exp(-0.5 * (dperp / w) ** 2)
        img[r_lo:r_hi, c_lo:c_hi] += acc * taper
    # beam hardening: a dark band along the line between two metal objects crossing the slab
    across = [c for c in cuts if c[3]]
    for i in range(len(across)):
        for j in range(i + 1, len(across)):
            (xa, ya, sa, _), (xb, yb, sb, _) = across[i], across[j]
            L = math.hypot(xb - xa, yb - ya)
            if L < 2.0 or L > 80.0:
                continue
            c_lo, c_hi = max(0, int((min(xa, xb) - 3) / sc)), min(cols, int((max(xa, xb) + 3) / sc) + 1)
            r_lo, r_hi = max(0, int((min(ya, yb) - 3) / sr)), min(rows, int((max(ya, yb) + 3) / sr) + 1)
            if c_lo >= c_hi or r_lo >= r_hi:
                continue
            X, Y = np.meshgrid(np.arange(c_lo, c_hi) * sc - xa, np.arange(r_lo, r_hi) * sr - ya)
            ux, uy = (xb - xa) / L, (yb - ya) / L
            along = X * ux + Y * uy
            perp = -X * uy + Y * ux
            inside = np.clip(np.minimum(along, L - along) / 1.5, 0, 1)
            band = -0.6 * amp * math.sqrt(sa * sb) * np.exp(-0.5 * (perp / 0.6) ** 2) * inside
            img[r_lo:r_hi, c_lo:c_hi] += band


def _dist_points_segment_2d(xs, ys, a, b) -> np.ndarray:
    d = b - a
    dd = float(d @ d)
    if dd < 1e-18:
        return np.hypot(xs - a[0], ys - a[1])
    t = np.clip(((xs - a[0]) * d[0] + (ys - a[1]) * d[1]) / dd, 0.0, 1.0)
    return np.hypot(xs - (a[0] + t * d[0]), ys - (a[1] + t * d[1]))


def _uid(salt: int, what: str) -> str:
    from pydicom.uid import generate_uid

    return generate_uid(entropy_srcs=[f"ctbot-sim:{salt}:{what}"])
