"""A second, physics-based CT image chain: X-ray spectrum, projections, noise, FBP.

:func:`~ctbot.imaging.simulate.simulate_slice` paints a slice in HU and blurs it. This
module instead *scans* a 3-D scene and reconstructs it, the way a scanner does, so that
the artefacts the fast simulator leaves out come from the physics:

1. **Scene** (patient frame, DICOM LPS, mm): the fiducial's rods (flat-ended cylinders
   of steel or tungsten), its plastic block (``Design.body_box()``, POM), a water body
   (an elliptic cylinder along patient z) with a spine (cortical bone shell around a
   cancellous core) and, optionally, a fat layer and a liver-like organ; air elsewhere.
2. **Slab**: the detector row integrates over the slice thickness. The slab is sampled
   by ``n_planes`` thin planes (odd, >= 3, <= 0.15 mm apart); each plane's
   cross-sections are exact (a cylinder cut by a plane is an ellipse, the block a
   convex polygon, the body an ellipse) and the *intensities* of the planes are averaged
   before the log: nonlinear partial volume and the streaks that come with it.
3. **Parallel-beam projection**, analytic: chord lengths through ellipses and through
   convex polygons (the ray clipped against half-planes), per material, for every view
   and detector bin, each bin the mean of ``n_subrays`` rays across its aperture. The
   detector covers the whole scene (no truncation); the reconstruction grid is only the
   slice asked for (a reconstruction field of view smaller than the body). Rods and the
   block are evaluated only on the bins they can touch.
4. **Polychromatic**: a tungsten-anode spectrum from ``spekpy`` (default 120 kVp,
   12 deg anode, 5 mm Al + 0.1 mm Cu flat filtration, no bow-tie: HVL 7.4 mm Al),
   attenuation from ``xraylib`` (NIST XCOM, ``CS_Total_CP`` for NIST compounds, element
   mixtures for metals), in energy groups of ``energy_bin_kev`` that never straddle a
   K-edge of a material in the scene. ``I = sum_E S(E) exp(-sum_m mu_m(E) L_m)``.
5. **Noise**: Poisson photon counts with ``i0`` photons per bin per view unattenuated,
   optional Gaussian electronic noise, counts clamped to >= 1 (photon starvation).
6. **Log and water precorrection**: ``p = -ln(I / I0)``, mapped through a polynomial
   fitted to the spectrum's water curve so that water of any thickness reconstructs to
   ``mu_ref``, the water attenuation at the effective energy (the beam's effective
   attenuation behind 200 mm of water: 66.6 keV for the default spectrum).
   Bone, plastic and metal are left to beam hardening: dark streaks between rods,
   blooming.
7. **FBP**: a 360 deg scan with a quarter-detector offset is rebinned into 180 deg of
   interleaved projections at half the bin pitch (as scanners do); ramp filter (Kak &
   Slaney's spatial form, so the DC is exact) with the kernel's window; linear-
   interpolation backprojection onto the slice grid; HU = 1000 (mu / mu_ref - 1), so
   water reads 0 and air -1000 by construction; 12-bit clip and rounding.

Frames follow ``shared/CONVENTIONS.md``: ``img`` (row, col), ``slice`` (x along col,
y along row, z = x × y, mm, origin at pixel (0, 0)), ``patient`` (DICOM LPS). The scan
itself is done in the slice plane: view angle theta, detector coordinate
``s = (x - x_rot) cos(theta) + (y - y_rot) sin(theta)`` (mm) about a rotation centre
``(x_rot, y_rot)`` chosen to keep the detector small.

The truth comes from :func:`ctbot.imaging.simulate.fiducial_truth`: the same truth as
for every other image chain.

Examples
--------
>>> from ctbot.fiducial import builtin_design
>>> ct, truth = physics_slice(builtin_design(), seed=1, shape=(96, 96), pixel_spacing=(0.8, 0.8),
...                           params=PhysicsParams(n_views=360, body=False))
>>> ct.pixels.shape, len(truth.spots)
((96, 96), 6)
>>> float(ct.pixels.max())
3071.0
"""

from __future__ import annotations

import functools
import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from typing import Any, Sequence

import numpy as np

from ctbot.errors import InputError
from ctbot.fiducial.design import Design, load_design
from ctbot.imaging.slice import CTSlice
from ctbot.transforms import as_rigid, invert

__all__ = [
    "MATERIALS",
    "KERNELS",
    "PhysicsParams",
    "physics_slice",
    "physics_phantom_slice",
    "spectrum",
    "attenuation",
    "water_precorrection",
]

HU_MIN = -1024.0  #: lowest value a 12-bit scanner stores
HU_MAX = 3071.0  #: highest value a 12-bit scanner stores

#: Materials by name: (kind, xraylib spec, density g/cm³). ``"nist"``: a NIST compound of
#: xraylib's list (``xraylib.GetCompoundDataNISTList()``); ``"elements"``: (Z, mass
#: fraction) pairs. Steel is AISI 304 stainless.
MATERIALS: dict[str, tuple[str, Any, float]] = {
    "water": ("nist", "Water, Liquid", 1.0),
    "pom": ("nist", "Polyoxymethylene", 1.425),  # acetal, Delrin
    "pmma": ("nist", "Polymethyl Methacralate (Lucite, Perspex)", 1.19),
    "bone": ("nist", "Bone, Cortical (ICRP)", 1.85),
    "soft_tissue": ("nist", "Tissue, Soft (ICRP)", 1.06),
    "adipose": ("nist", "Adipose Tissue (ICRP)", 0.92),
    "steel": ("elements", ((26, 0.695), (24, 0.19), (28, 0.095), (25, 0.02)), 7.93),
    "tungsten": ("elements", ((74, 1.0),), 19.3),
    "titanium": ("elements", ((22, 1.0),), 4.51),
    "aluminium": ("elements", ((13, 1.0),), 2.70),
}

#: Reconstruction kernels (see :class:`PhysicsParams`).
KERNELS = ("ram-lak", "shepp-logan", "standard", "sharp")

_REF_WATER_MM = 200.0  # the effective energy is that of this much water
_FIT_WATER_MM = 600.0  # the precorrection is fitted over 0..this much water
_FIT_DEGREE = 6
_CHUNK_RAYS = 131_072  # rays per chunk of the polychromatic sum (memory ~ E x this x 4 B)


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class PhysicsParams:
    """Parameters of the physics chain. Validated on construction (``InputError``).

    Attributes
    ----------
    kvp : float
        Tube voltage, kV (30..150, spekpy's tungsten-anode model).
    filtration : tuple of (str, float)
        Flat filtration: (spekpy material, mm) pairs. Default 5 mm Al + 0.1 mm Cu
        (HVL 7.4 mm Al at 120 kVp, a CT tube's inherent plus flat filtration; no bow-tie).
    anode_angle_deg : float
        Anode angle, degrees.
    energy_bin_kev : float
        Width of the energy groups of the polychromatic sum, keV (groups never straddle
        a K-edge of a scene material).
    i0 : float
        Unattenuated photons per detector bin per view (at the chosen ``bin_mm`` and
        slab). Default 1e5: abdominal CT at ~ 200 mAs with 0.5 mm bins and a 1 mm row.
    noise : bool
        Poisson (quantum) noise on the counts; without it counts are their mean.
    electronic_noise : float
        Standard deviation of additive Gaussian electronic noise, photons per bin.
    water_correction : bool
        Apply the water beam-hardening precorrection (off: water cups, as without it).
    n_views : int
        Views over ``arc_deg`` (even for a 360 deg scan).
    arc_deg : float
        180 or 360. A 360 deg scan is rebinned into 180 deg before FBP (interleaved with
        ``quarter_offset``, else the conjugate rays are averaged).
    quarter_offset : bool
        Shift the detector by a quarter bin (360 deg scans): conjugate rays interleave,
        doubling the sampling.
    bin_mm : float
        Detector bin pitch at the isocentre, mm.
    n_subrays : int
        Rays per bin across its aperture (box of ``bin_mm``).
    kernel : str
        ``"ram-lak"`` (ramp to the sinogram's Nyquist frequency), ``"shepp-logan"``
        (ramp x sinc), ``"standard"`` (ramp x Hann, cut-off at the image's Nyquist
        frequency 1 / (2 pixel)), ``"sharp"`` (ramp x cosine, cut-off at 1 / pixel or the
        sinogram's Nyquist frequency, whichever is lower).
    rod_material, block_material, body_material, bone_material : str
        Keys of :data:`MATERIALS`.
    rods, block : bool
        Render the fiducial's rods / its plastic block.
    body : bool
        Render the body (an elliptic cylinder along patient z).
    body_semi_axes_mm : (float, float)
        Semi-axes of the body along patient x (left-right) and y (anterior-posterior).
    body_centre_mm : (float, float) or None
        Patient (x, y) of the body's axis. None: at the image centre's patient x, and as
        far posterior as it takes for its anterior skin to pass ``body_gap_mm`` behind the
        fiducial block (the fiducial lies on the patient, the body never overlaps it); for
        a phantom, the image centre.
    body_gap_mm : float
        Gap between block and skin for the automatic placement.
    bone : bool
        A spine: elliptic cylinder of cortical bone (``cortex_mm`` shell) around a
        cancellous core (``cancellous_fraction`` bone by volume, the rest water).
    bone_offset_mm : (float, float) or None
        Patient (x, y) of the spine relative to the body's axis; None: ``(0, 0.6 b)``
        (posterior).
    bone_semi_axes_mm : (float, float)
    cortex_mm : float
    cancellous_fraction : float
    soft_tissue : bool
        Add a subcutaneous fat layer (``fat_mm``, adipose) and a liver-like organ (soft
        tissue, 1.06 g/cm³) to the water body.
    fat_mm : float
    n_planes : int or None
        Planes across the slab (odd); None: the fewest odd number >= 3 with spacing
        <= ``plane_spacing_mm``.
    plane_spacing_mm : float
    clip : bool
        Clip to the 12-bit range [-1024, 3071] HU.
    quantize : bool
        Round to integer HU.
    n_threads : int
        Worker threads (numpy releases the GIL in the heavy loops).

    Examples
    --------
    >>> p = PhysicsParams(kvp=100.0, noise=False)
    >>> p.kvp, p.noise, p.n_views
    (100.0, False, 1000)
    >>> PhysicsParams(kvp=10)
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `kvp` must be a finite number in [30.0, 150.0], got 10
    """

    kvp: float = 120.0
    filtration: tuple = (("Al", 5.0), ("Cu", 0.1))
    anode_angle_deg: float = 12.0
    energy_bin_kev: float = 2.0
    i0: float = 1.0e5
    noise: bool = True
    electronic_noise: float = 0.0
    water_correction: bool = True
    n_views: int = 1000
    arc_deg: float = 360.0
    quarter_offset: bool = True
    bin_mm: float = 0.5
    n_subrays: int = 3
    kernel: str = "standard"
    rod_material: str = "steel"
    block_material: str = "pom"
    body_material: str = "water"
    bone_material: str = "bone"
    rods: bool = True
    block: bool = True
    body: bool = True
    body_semi_axes_mm: tuple = (150.0, 110.0)
    body_centre_mm: tuple | None = None
    body_gap_mm: float = 2.0
    bone: bool = True
    bone_offset_mm: tuple | None = None
    bone_semi_axes_mm: tuple = (22.0, 18.0)
    cortex_mm: float = 2.5
    cancellous_fraction: float = 0.3
    soft_tissue: bool = False
    fat_mm: float = 10.0
    n_planes: int | None = None
    plane_spacing_mm: float = 0.15
    clip: bool = True
    quantize: bool = True
    n_threads: int = 2

    def __post_init__(self) -> None:
        f = object.__setattr__
        f(self, "kvp", _num(self.kvp, "kvp", 30.0, 150.0))
        filt = self.filtration
        if isinstance(filt, (str, bytes)) or not isinstance(filt, Sequence):
            raise InputError(f"`filtration` must be a sequence of (material, mm) pairs, got {filt!r}")
        out = []
        for item in filt:
            if not (isinstance(item, Sequence) and len(item) == 2 and isinstance(item[0], str)):
                raise InputError(f"`filtration` entries must be (material, mm) pairs, got {item!r}")
            out.append((item[0], _num(item[1], f"filtration thickness of {item[0]}", 0.0, 100.0)))
        f(self, "filtration", tuple(out))
        f(self, "anode_angle_deg", _num(self.anode_angle_deg, "anode_angle_deg", 5.0, 30.0))
        f(self, "energy_bin_kev", _num(self.energy_bin_kev, "energy_bin_kev", 0.5, 20.0))
        f(self, "i0", _num(self.i0, "i0", 10.0, 1e12))
        f(self, "electronic_noise", _num(self.electronic_noise, "electronic_noise", 0.0, 1e6))
        f(self, "arc_deg", _num(self.arc_deg, "arc_deg", 180.0, 360.0))
        if self.arc_deg not in (180.0, 360.0):
            raise InputError(f"`arc_deg` must be 180 or 360, got {self.arc_deg!r}")
        f(self, "n_views", _int(self.n_views, "n_views", 16, 20000))
        if self.arc_deg == 360.0 and self.n_views % 2:
            raise InputError(f"`n_views` must be even for a 360 deg scan, got {self.n_views}")
        f(self, "bin_mm", _num(self.bin_mm, "bin_mm", 0.05, 5.0, open_lo=True))
        f(self, "n_subrays", _int(self.n_subrays, "n_subrays", 1, 15))
        if self.kernel not in KERNELS:
            raise InputError(f"`kernel` must be one of {', '.join(KERNELS)}, got {self.kernel!r}")
        for name in ("rod_material", "block_material", "body_material", "bone_material"):
            v = getattr(self, name)
            if v not in MATERIALS:
                raise InputError(f"`{name}` must be one of {', '.join(MATERIALS)}, got {v!r}")
        for name in ("noise", "water_correction", "quarter_offset", "rods", "block", "body", "bone", "soft_tissue", "clip", "quantize"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise InputError(f"`{name}` must be True or False, got {getattr(self, name)!r}")
            f(self, name, bool(getattr(self, name)))
        f(self, "body_semi_axes_mm", _pair(self.body_semi_axes_mm, "body_semi_axes_mm", positive=True))
        if self.body_centre_mm is not None:
            f(self, "body_centre_mm", _pair(self.body_centre_mm, "body_centre_mm"))
        f(self, "body_gap_mm", _num(self.body_gap_mm, "body_gap_mm", 0.0, 1000.0))
        if self.bone_offset_mm is not None:
            f(self, "bone_offset_mm", _pair(self.bone_offset_mm, "bone_offset_mm"))
        f(self, "bone_semi_axes_mm", _pair(self.bone_semi_axes_mm, "bone_semi_axes_mm", positive=True))
        f(self, "cortex_mm", _num(self.cortex_mm, "cortex_mm", 0.0, 1000.0))
        if self.cortex_mm >= min(self.bone_semi_axes_mm):
            raise InputError(f"`cortex_mm` must be less than the bone's smaller semi-axis "
                             f"{min(self.bone_semi_axes_mm)}, got {self.cortex_mm}")
        f(self, "cancellous_fraction", _num(self.cancellous_fraction, "cancellous_fraction", 0.0, 1.0))
        f(self, "fat_mm", _num(self.fat_mm, "fat_mm", 0.0, 1000.0))
        if self.soft_tissue and self.fat_mm >= min(self.body_semi_axes_mm):
            raise InputError(f"`fat_mm` must be less than the body's smaller semi-axis, got {self.fat_mm}")
        if self.n_planes is not None:
            n = _int(self.n_planes, "n_planes", 1, 999)
            if n % 2 == 0:
                raise InputError(f"`n_planes` must be odd (the mid-plane is one of them), got {n}")
            f(self, "n_planes", n)
        f(self, "plane_spacing_mm", _num(self.plane_spacing_mm, "plane_spacing_mm", 0.001, 10.0))
        f(self, "n_threads", _int(self.n_threads, "n_threads", 1, 64))

    def planes(self, slice_thickness: float) -> np.ndarray:
        """Offsets (mm, along the slice normal) of the planes sampling the slab."""
        n = self.n_planes
        if n is None:
            n = max(3, math.ceil(slice_thickness / self.plane_spacing_mm - 1e-9))
            n += 1 - n % 2
        return ((np.arange(n) + 0.5) / n - 0.5) * slice_thickness

    def to_dict(self) -> dict:
        """JSON-ready dict of the parameters."""
        d = asdict(self)
        d["filtration"] = [list(x) for x in self.filtration]
        for k in ("body_semi_axes_mm", "body_centre_mm", "bone_offset_mm", "bone_semi_axes_mm"):
            if d[k] is not None:
                d[k] = list(d[k])
        return d


# --------------------------------------------------------------------------- spectra and materials


@functools.cache
def _fine_spectrum(kvp: float, filtration: tuple, anode_deg: float) -> tuple[np.ndarray, np.ndarray, float]:
    try:
        import spekpy
    except ImportError as e:  # pragma: no cover
        raise InputError("the physics chain needs spekpy (pip install 'ctbot[sim]')") from e
    s = spekpy.Spek(kvp=kvp, th=anode_deg, dk=0.5)
    for mat, mm in filtration:
        try:
            s.filter(mat, mm)
        except Exception:  # spekpy raises a bare Exception for an unknown material
            raise InputError(f"`filtration`: spekpy does not know the material {mat!r}") from None
    k, phi = s.get_spectrum()
    k, phi = np.asarray(k, float), np.asarray(phi, float)
    keep = phi > phi.max() * 1e-6
    return k[keep], phi[keep] / phi[keep].sum(), float(s.get_hvl1())


def spectrum(kvp: float = 120.0, filtration=(("Al", 5.0), ("Cu", 0.1)), anode_angle_deg: float = 12.0):
    """Photon fluence spectrum of a tungsten-anode tube (spekpy), normalised to sum 1.

    Parameters
    ----------
    kvp : float
        Tube voltage, kV.
    filtration : sequence of (str, float)
        (spekpy material, mm) pairs.
    anode_angle_deg : float

    Returns
    -------
    energies_kev : ndarray
        Bin centres, 0.5 keV bins.
    fluence : ndarray
        Relative photon fluence per bin (sums to 1).
    hvl_mm_al : float
        First half-value layer, mm Al.

    Examples
    --------
    >>> E, S, hvl = spectrum()
    >>> round(float(E @ S), 1), round(hvl, 1)
    (62.2, 7.4)
    """
    p = PhysicsParams(kvp=kvp, filtration=filtration, anode_angle_deg=anode_angle_deg)
    k, phi, hvl = _fine_spectrum(p.kvp, p.filtration, p.anode_angle_deg)
    return k.copy(), phi.copy(), hvl


@functools.cache
def _mu_cached(material: str, energies: tuple) -> np.ndarray:
    try:
        import xraylib
    except ImportError as e:  # pragma: no cover
        raise InputError("the physics chain needs xraylib (pip install 'ctbot[sim]')") from e
    kind, spec, rho = MATERIALS[material]
    if kind == "nist":
        cs = [xraylib.CS_Total_CP(spec, float(e)) for e in energies]
    else:
        cs = [sum(w * xraylib.CS_Total(z, float(e)) for z, w in spec) for e in energies]
    mu = np.asarray(cs, float) * rho / 10.0  # cm²/g · g/cm³ = 1/cm → 1/mm
    mu.setflags(write=False)
    return mu


def attenuation(material: str, energies_kev) -> np.ndarray:
    """Linear attenuation coefficient (1/mm) of a material of :data:`MATERIALS`.

    Total cross-section with coherent scattering (xraylib ``CS_Total_CP`` /
    ``CS_Total``) times the density.

    Parameters
    ----------
    material : str
        One of :data:`MATERIALS`.
    energies_kev : array_like, shape (E,)
        Photon energies in (1, 500] keV.

    Returns
    -------
    ndarray, shape (E,)
        1/mm.

    Raises
    ------
    InputError
        An unknown material or energies out of range.

    Examples
    --------
    >>> round(float(attenuation("water", [70.0])[0]), 4)
    0.0193
    >>> mu = attenuation("steel", [40.0, 80.0, 120.0])
    >>> bool(np.all(np.diff(mu) < 0))          # no K-edge here: falls with energy
    True
    """
    if material not in MATERIALS:
        raise InputError(f"`material` must be one of {', '.join(MATERIALS)}, got {material!r}")
    e = np.atleast_1d(np.asarray(energies_kev, float))
    if e.ndim != 1 or not np.all(np.isfinite(e)) or np.any(e <= 1.0) or np.any(e > 500.0):
        raise InputError(f"`energies_kev` must be finite energies in (1, 500] keV, got {energies_kev!r}")
    return _mu_cached(material, tuple(e.tolist())).copy()


def _k_edges(material: str) -> list[float]:
    import xraylib

    kind, spec, _ = MATERIALS[material]
    if kind == "nist":
        zs = xraylib.GetCompoundDataNISTByName(spec)["Elements"]
    else:
        zs = [z for z, _ in spec]
    return [float(xraylib.EdgeEnergy(int(z), xraylib.K_SHELL)) for z in zs if z >= 20]


@dataclass(frozen=True)
class _Spectral:
    energies: np.ndarray  # (E,) group mean energies, keV
    weights: np.ndarray  # (E,) group fluence, sums to 1
    mu: dict  # material -> (E,) group mean mu, 1/mm
    hvl_mm_al: float
    coeffs: np.ndarray  # precorrection polynomial, p_corr = sum c_k (p / p_fit_max)^k, k = 1..deg
    p_fit_max: float
    slope_end: float
    mu_ref: float  # 1/mm, water at the effective energy
    e_eff_kev: float
    fit_residual_hu: float  # worst error of the fit over 20..600 mm of water, HU-equivalent


@functools.cache
def _spectral(kvp: float, filtration: tuple, anode_deg: float, de: float, materials: tuple) -> _Spectral:
    k, phi, hvl = _fine_spectrum(kvp, filtration, anode_deg)
    edges = list(np.arange(k[0] - 0.25, k[-1] + 0.25 + de, de))
    for m in materials:
        edges += [e for e in _k_edges(m) if k[0] < e < k[-1]]
    edges = np.unique(np.asarray(edges))
    g = np.searchsorted(edges, k, side="right") - 1
    _, g = np.unique(g, return_inverse=True)
    w = np.bincount(g, phi)
    energies = np.bincount(g, phi * k) / w
    mus = {}
    for m in materials:
        mus[m] = np.bincount(g, phi * _mu_cached(m, tuple(k.tolist()))) / w
    water = mus.get("water")
    if water is None:
        water = np.bincount(g, phi * _mu_cached("water", tuple(k.tolist()))) / w
    # water precorrection: polychromatic projection of water -> mu_ref * thickness, with
    # mu_ref the beam's effective attenuation behind 200 mm of water (the local slope)
    L = np.linspace(0.0, _FIT_WATER_MM, 1201)
    p = -np.log(np.exp(-np.outer(L, water)) @ w)
    i_ref = int(np.searchsorted(L, _REF_WATER_MM))
    mu_ref = float((p[i_ref + 1] - p[i_ref - 1]) / (L[i_ref + 1] - L[i_ref - 1]))
    p_max = float(p[-1])
    A = (p / p_max)[:, None] ** np.arange(1, _FIT_DEGREE + 1)[None, :]
    coeffs = np.linalg.lstsq(A, mu_ref * L, rcond=None)[0]
    fit = A @ coeffs
    sel = L >= 20.0
    resid = float(np.max(np.abs(fit[sel] - mu_ref * L[sel]) / (mu_ref * L[sel]))) * 1000.0
    slope = float(sum(kk * c for kk, c in enumerate(coeffs, start=1))) / p_max
    # effective energy: where water's (fine) mu equals mu_ref
    ef = np.linspace(max(k[0], 15.0), k[-1], 2000)
    mw = _mu_cached("water", tuple(ef.tolist()))
    e_eff = float(np.interp(mu_ref, mw[::-1], ef[::-1]))
    return _Spectral(energies, w, mus, hvl, coeffs, p_max, slope, mu_ref, e_eff, resid)


def water_precorrection(params: PhysicsParams | None = None):
    """The water beam-hardening precorrection of a spectrum.

    Parameters
    ----------
    params : PhysicsParams, optional
        The tube (``kvp``, ``filtration``, ``anode_angle_deg``, ``energy_bin_kev``);
        default :class:`PhysicsParams`.

    Returns
    -------
    correct : callable
        ``correct(p)`` maps polychromatic projections ``p = -ln(I / I0)`` to
        monochromatic water-equivalent ones, ``mu_ref * water thickness``: a polynomial of
        degree 6 in ``p / p(600 mm)`` (no constant term) fitted over 0..600 mm of water
        (worst error 0.3 HU-equivalent beyond 20 mm), continued linearly
        beyond.
    mu_ref : float
        Water's attenuation at the effective energy, 1/mm.
    e_eff_kev : float
        The effective energy: where water's mu equals the slope of the spectrum's water
        curve ``dp/dL`` at 200 mm of water (the beam's attenuation behind that much water).

    Examples
    --------
    >>> correct, mu_ref, e_eff = water_precorrection()
    >>> bool(abs(correct(np.array([0.0]))[0]) < 1e-12), round(e_eff, 1)
    (True, 66.6)
    """
    p = params or PhysicsParams()
    sp = _spectral(p.kvp, p.filtration, p.anode_angle_deg, p.energy_bin_kev, ("water",))
    return functools.partial(_precorrect, sp=sp), sp.mu_ref, sp.e_eff_kev


def _precorrect(p: np.ndarray, sp: _Spectral) -> np.ndarray:
    p = np.asarray(p, float)
    x = np.clip(p, None, sp.p_fit_max) / sp.p_fit_max
    out = np.zeros_like(p)
    for c in sp.coeffs[::-1]:  # Horner in p / p_max, no constant term
        out = (out + c) * x
    beyond = p > sp.p_fit_max
    if np.any(beyond):
        out[beyond] += sp.slope_end * (p[beyond] - sp.p_fit_max)
    return out


# --------------------------------------------------------------------------- scene


@dataclass
class _Ellipse:
    """Elliptic cylinder along patient z, cut by the planes: 2-D ellipse in slice x, y.

    ``(p - c(z))ᵀ A (p - c(z)) <= 1`` with ``c(z) = c0 + z * shift`` (plane offset z)."""
    A: np.ndarray  # (2, 2)
    c0: np.ndarray  # (2,)
    shift: np.ndarray  # (2,)
    weights: dict  # material -> coefficient of its chord length


@dataclass
class _Rod:
    a: np.ndarray  # start, slice frame (3,)
    d: np.ndarray  # unit direction (3,)
    length: float
    radius: float
    material: str


@dataclass
class _Block:
    B: np.ndarray  # box_T_slice (4, 4)
    mid: np.ndarray  # (3,) box centre, box frame
    half: np.ndarray  # (3,) half sizes
    material: str
    corners_slice: np.ndarray  # (8, 3)


@dataclass
class _Scene:
    ellipses: list
    rods: list
    block: _Block | None
    body_centre_patient: tuple | None


def _elliptic_cylinder(P: np.ndarray, centre_xy, semi, weights) -> _Ellipse:
    """Elliptic cylinder along patient z (centre (x, y), semi-axes (a, b)) in the slice planes."""
    S = invert(P)
    R = P[:3, :3]  # patient <- slice
    Qp = np.diag([1.0 / semi[0] ** 2, 1.0 / semi[1] ** 2, 0.0])
    Qs = R.T @ Qp @ R
    C = np.array([centre_xy[0], centre_xy[1], P[2, 3]])
    Cs = S[:3, :3] @ C + S[:3, 3]
    A = Qs[:2, :2]
    q = Qs[:2, 2]
    Ainv_q = np.linalg.solve(A, q)
    shift = -Ainv_q
    c0 = Cs[:2] + Cs[2] * Ainv_q
    return _Ellipse(A, c0, shift, dict(weights))


def _block_of(design: Design, P: np.ndarray, T_fid: np.ndarray, material: str) -> _Block:
    lo, size = design.body_box()
    lo, size = np.asarray(lo, float), np.asarray(size, float)
    slice_T_box = invert(P) @ T_fid
    B = invert(slice_T_box)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float) * size + lo
    cs = corners @ slice_T_box[:3, :3].T + slice_T_box[:3, 3]
    return _Block(B, lo + size / 2, size / 2, material, cs)


def _box_edge_points_patient(design: Design, T_fid: np.ndarray, n: int = 41) -> np.ndarray:
    lo, size = design.body_box()
    lo, size = np.asarray(lo, float), np.asarray(size, float)
    t = np.linspace(0.0, 1.0, n)
    pts = []
    for axis in range(3):
        others = [k for k in range(3) if k != axis]
        for i in (0, 1):
            for j in (0, 1):
                q = np.zeros((n, 3))
                q[:, axis] = t
                q[:, others[0]] = i
                q[:, others[1]] = j
                pts.append(q)
    box = np.vstack(pts) * size + lo
    return box @ T_fid[:3, :3].T + T_fid[:3, 3]


def _auto_body_centre(pts_patient: np.ndarray, semi, gap: float, cx: float) -> tuple[float, float]:
    """Body axis at patient x = ``cx``, its anterior skin ``gap`` posterior of the block's points."""
    x, y = pts_patient[:, 0], pts_patient[:, 1]
    a, b = semi
    u = np.clip((x - cx) / a, -1.0, 1.0)
    cy = float(np.max(y + b * np.sqrt(1.0 - u * u))) + gap
    return float(cx), cy


def _overlaps(pts_patient: np.ndarray, centre, semi) -> bool:
    x = (pts_patient[:, 0] - centre[0]) / semi[0]
    y = (pts_patient[:, 1] - centre[1]) / semi[1]
    return bool(np.any(x * x + y * y < 1.0))


def _body_ellipses(P: np.ndarray, centre, prm: PhysicsParams) -> list[_Ellipse]:
    a, b = prm.body_semi_axes_mm
    body = prm.body_material
    out = [_elliptic_cylinder(P, centre, (a, b), {body: 1.0})]
    if prm.soft_tissue:
        f = prm.fat_mm
        if f > 0:
            out.append(_elliptic_cylinder(P, centre, (a, b), {"adipose": 1.0, body: -1.0}))
            out.append(_elliptic_cylinder(P, centre, (a - f, b - f), {"adipose": -1.0, body: 1.0}))
        liver_c = (centre[0] - 0.35 * a, centre[1] - 0.1 * b)
        out.append(_elliptic_cylinder(P, liver_c, (0.35 * a, 0.3 * b), {"soft_tissue": 1.0, body: -1.0}))
    if prm.bone:
        off = prm.bone_offset_mm if prm.bone_offset_mm is not None else (0.0, 0.6 * b)
        bc = (centre[0] + off[0], centre[1] + off[1])
        ba, bb = prm.bone_semi_axes_mm
        bone, keep = prm.bone_material, 1.0 - prm.cancellous_fraction
        out.append(_elliptic_cylinder(P, bc, (ba, bb), {bone: 1.0, body: -1.0}))
        if keep > 0 and prm.cortex_mm > 0:
            out.append(_elliptic_cylinder(P, bc, (ba - prm.cortex_mm, bb - prm.cortex_mm), {bone: -keep, body: keep}))
        elif keep > 0:
            out[-1] = _elliptic_cylinder(P, bc, (ba, bb), {bone: prm.cancellous_fraction, body: -keep})
    return out


def _rod_of(p0_patient, p1_patient, diameter: float, P: np.ndarray, material: str) -> _Rod:
    S = invert(P)
    a = S[:3, :3] @ np.asarray(p0_patient, float) + S[:3, 3]
    b = S[:3, :3] @ np.asarray(p1_patient, float) + S[:3, 3]
    L = float(np.linalg.norm(b - a))
    return _Rod(a, (b - a) / L, L, diameter / 2, material)


# --------------------------------------------------------------------------- projection


@dataclass
class _Scan:
    theta: np.ndarray  # (V,)
    n: np.ndarray  # (V, 2) cos, sin
    m: np.ndarray  # (V, 2) -sin, cos
    rot: np.ndarray  # (2,) rotation centre, slice x, y mm
    s: np.ndarray  # (B,) bin centres, mm from the rotation centre
    bin_mm: float
    offset: float  # in bins
    delta: np.ndarray  # (n_sub,) sub-ray offsets, mm
    z: np.ndarray  # (n_planes,) plane offsets, mm
    half_T: float  # half the slab thickness, mm

    @property
    def n_bins(self) -> int:
        return self.s.size

    def window(self, s_lo: np.ndarray, s_hi: np.ndarray) -> tuple[np.ndarray, int]:
        """Per view, the first bin of a window of W bins whose rays can touch [s_lo, s_hi]."""
        c = (self.n_bins - 1) / 2 + self.offset
        half = 0.5 * self.bin_mm + 1e-6
        b_lo = np.floor((s_lo - half) / self.bin_mm + c).astype(int)
        b_hi = np.ceil((s_hi + half) / self.bin_mm + c).astype(int)
        W = int(min(self.n_bins, max(1, int(np.max(b_hi - b_lo)) + 1)))
        return np.clip(b_lo, 0, self.n_bins - W), W


def _support_points(scene: _Scene, half_T: float) -> np.ndarray:
    """Points (slice x, y) whose convex hull holds the block's and rods' part in the slab."""
    pts = []
    if scene.block is not None:
        pts.append(_box_in_slab(scene.block, half_T))
    for r in scene.rods:
        vis = _rod_visible(r, half_T)
        if vis is not None:
            qa, qb = vis
            for q in (qa, qb):
                pts.append((q[:2] + r.radius * np.array([[1, 0], [-1, 0], [0, 1], [0, -1], [0.7072, 0.7072],
                                                         [-0.7072, 0.7072], [0.7072, -0.7072], [-0.7072, -0.7072]])))
    pts = [p for p in pts if p is not None and len(p)]
    return np.vstack(pts) if pts else np.zeros((0, 2))


def _box_in_slab(block: _Block, half_T: float) -> np.ndarray | None:
    """Vertices (slice x, y) of the box cut to the slab |z| <= half_T."""
    cs = block.corners_slice
    pts = [c[:2] for c in cs if abs(c[2]) <= half_T]
    idx = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    for i, j in idx:
        a, b = cs[i], cs[j]
        for zc in (-half_T, half_T):
            if (a[2] - zc) * (b[2] - zc) < 0:
                t = (zc - a[2]) / (b[2] - a[2])
                pts.append((a + t * (b - a))[:2])
    return np.array(pts) if pts else None


def _rod_visible(r: _Rod, half_T: float):
    """Part of the rod's axis whose cylinder can reach the slab: (qa, qb) or None."""
    zlo, zhi = -half_T - r.radius, half_T + r.radius
    if abs(r.d[2]) < 1e-12:
        if not zlo <= r.a[2] <= zhi:
            return None
        t0, t1 = 0.0, r.length
    else:
        ta, tb = (zlo - r.a[2]) / r.d[2], (zhi - r.a[2]) / r.d[2]
        t0, t1 = max(0.0, min(ta, tb)), min(r.length, max(ta, tb))
        if t0 > t1:
            return None
    return r.a + t0 * r.d, r.a + t1 * r.d


def _make_scan(scene: _Scene, prm: PhysicsParams, P: np.ndarray, shape, spacing, T: float) -> _Scan:
    rows, cols = shape
    sr, sc = spacing
    # everything that must lie on the detector: the image, the body, the block, the rods
    fov = np.array([[-0.5 * sc, -0.5 * sr], [(cols - 0.5) * sc, -0.5 * sr],
                    [-0.5 * sc, (rows - 0.5) * sr], [(cols - 0.5) * sc, (rows - 0.5) * sr]])
    local = _support_points(scene, T / 2)
    lo = np.minimum(fov.min(axis=0), local.min(axis=0) if len(local) else np.inf)
    hi = np.maximum(fov.max(axis=0), local.max(axis=0) if len(local) else -np.inf)
    ell = [e for e in scene.ellipses]
    for e in ell:
        h = np.sqrt(np.diag(np.linalg.inv(e.A)))
        for z in (-T / 2, T / 2):
            c = e.c0 + z * e.shift
            lo, hi = np.minimum(lo, c - h), np.maximum(hi, c + h)
    rot = (lo + hi) / 2
    arc = math.radians(prm.arc_deg)
    theta = np.arange(prm.n_views) * arc / prm.n_views
    n = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    m = np.stack([-np.sin(theta), np.cos(theta)], axis=1)
    pts = np.vstack([fov, local]) - rot if len(local) else fov - rot
    ext = np.abs(pts @ n.T).max()
    for e in ell:
        Ainv = np.linalg.inv(e.A)
        hs = np.sqrt(np.einsum("vi,ij,vj->v", n, Ainv, n))
        for z in (-T / 2, T / 2):
            sc_ = (e.c0 + z * e.shift - rot) @ n.T
            ext = max(ext, float(np.max(np.abs(sc_) + hs)))
    offset = 0.25 if (prm.arc_deg == 360.0 and prm.quarter_offset) else 0.0
    nb = 2 * int(math.ceil((ext + 2 * prm.bin_mm) / prm.bin_mm)) + 2
    s = (np.arange(nb) - (nb - 1) / 2 + offset) * prm.bin_mm
    ns = prm.n_subrays
    delta = ((np.arange(ns) + 0.5) / ns - 0.5) * prm.bin_mm
    return _Scan(theta, n, m, rot, s, prm.bin_mm, offset, delta, prm.planes(T), T / 2)


def _ellipse_chords(e: _Ellipse, scan: _Scan, z: float, s: np.ndarray) -> np.ndarray:
    """Chord lengths (float32) through the ellipse's cut at plane z, for rays at detector
    positions ``s`` (mm, shape (..., V, W): per view along the second-last axis)."""
    c = e.c0 + z * e.shift - scan.rot
    a_m = np.einsum("vi,ij,vj->v", scan.m, e.A, scan.m)  # m^T A m
    det = float(np.linalg.det(e.A))
    sc_ = scan.n @ c  # projected centre per view
    u = (s - sc_[:, None]).astype(np.float32)
    np.multiply(u, u, out=u)
    u *= np.float32(det)
    am = a_m.astype(np.float32)[:, None]
    np.subtract(am, u, out=u)
    np.maximum(u, 0.0, out=u)
    np.sqrt(u, out=u)
    u *= (2.0 / am)
    return u


def _bg_paths(ellipses: list, scan: _Scan, z: float, s: np.ndarray, idx: dict) -> np.ndarray:
    """Path lengths per material (len(idx), ...) through the background's cut at plane z."""
    L = np.zeros((len(idx),) + np.broadcast_shapes(s.shape, (len(scan.theta), 1)), np.float32)
    for e in ellipses:
        ch = _ellipse_chords(e, scan, z, s)
        for mat, coef in e.weights.items():
            if coef == 1.0:
                L[idx[mat]] += ch
            else:
                L[idx[mat]] += np.float32(coef) * ch
    np.maximum(L, 0.0, out=L)  # rounding in differences of chords
    return L


def _slab_average(t0: np.ndarray, scan: _Scan, shift: np.ndarray) -> np.ndarray:
    """Mean over the slab's planes and the sub-rays of a background transmission.

    The background's cross-sections have the same shape in every plane and move by
    ``z * shift`` (slice mm) from plane to plane, so plane z sees the mid-plane's
    transmission shifted along the detector by ``z * (n . shift)``: interpolated
    linearly on the sub-ray grid (pitch ``bin_mm / n_subrays``).
    """
    ns, V, B = t0.shape
    n = B * ns
    F = np.ascontiguousarray(t0.transpose(1, 2, 0)).reshape(V, n)
    u = -np.outer(scan.z, scan.n @ shift) / (scan.bin_mm / ns)  # (K, V) shift in fine samples
    j0 = np.floor(u).astype(int)
    f = u - j0
    lo, hi = int(j0.min()), int(j0.max()) + 1
    taps = np.zeros((V, hi - lo + 1))  # per view: the planes' interpolation weights, summed
    rows = np.arange(V)
    for k in range(len(scan.z)):
        taps[rows, j0[k] - lo] += 1.0 - f[k]
        taps[rows, j0[k] + 1 - lo] += f[k]
    taps /= len(scan.z)
    pad = max(abs(lo), abs(hi))
    Fp = np.pad(F, ((0, 0), (pad, pad)), mode="edge")  # the detector's ends see air
    acc = np.zeros((V, n))
    for j in range(hi - lo + 1):
        o = pad + lo + j
        acc += taps[:, j:j + 1] * Fp[:, o:o + n]
    return acc.reshape(V, B, ns).mean(axis=2)


def _rod_lengths(r: _Rod, scan: _Scan, b0: np.ndarray, W: int) -> np.ndarray:
    """Path lengths (n_planes, n_sub, V, W) through a capped cylinder, float64 then float32."""
    d = r.d
    n3 = np.c_[scan.n, np.zeros(len(scan.n))]
    m3 = np.c_[scan.m, np.zeros(len(scan.m))]
    nd = n3 @ d  # (V,)
    md = m3 @ d
    s = scan.s[b0[:, None] + np.arange(W)[None, :]]  # (V, W)
    s = s[None, :, :] + scan.delta[:, None, None]  # (n_sub, V, W)
    s = s[None]  # (1, n_sub, V, W)
    g = np.c_[np.tile(scan.rot - r.a[:2], (len(scan.z), 1)), scan.z - r.a[2]]  # (K, 3)
    gd = g @ d  # (K,)
    gn = g @ n3.T  # (K, V)
    gm = g @ m3.T
    gg = np.einsum("ki,ki->k", g, g)
    # e = g + s n (3-D offset from the rod's start), M = m (ray direction)
    a2 = np.maximum(1.0 - md * md, 1e-12)[None, None, :, None]
    pg_pm = (gm - gd[:, None] * md[None, :])[:, None, :, None]  # (Pg).(Pm)
    pn_pm = (-nd * md)[None, None, :, None]
    b2 = pg_pm + s * pn_pm
    pg_pg = (gg - gd * gd)[:, None, None, None]
    pg_pn = (gn - gd[:, None] * nd[None, :])[:, None, :, None]
    pn_pn = (1.0 - nd * nd)[None, None, :, None]
    c2 = pg_pg + s * (2.0 * pg_pn + s * pn_pn) - r.radius ** 2
    disc = b2 * b2 - a2 * c2
    root = np.sqrt(np.maximum(disc, 0.0))
    t0 = (-b2 - root) / a2
    t1 = (-b2 + root) / a2
    # caps: 0 <= lambda = gd + s nd + t md <= L
    lam0 = gd[:, None, None, None] + s * nd[None, None, :, None]
    mds = md.copy()
    small = np.abs(mds) < 1e-9
    mds[small] = 1e-9
    mds = mds[None, None, :, None]
    ta = -lam0 / mds
    tb = (r.length - lam0) / mds
    lo = np.maximum(t0, np.minimum(ta, tb))
    hi = np.minimum(t1, np.maximum(ta, tb))
    out = np.where(disc > 0, np.maximum(hi - lo, 0.0), 0.0)
    return out.astype(np.float32)


def _block_lengths(blk: _Block, scan: _Scan, b0: np.ndarray, W: int) -> np.ndarray:
    """Path lengths (n_planes, n_sub, V, W) through the box, each plane's cut a convex polygon."""
    s = scan.s[b0[:, None] + np.arange(W)[None, :]]
    s = (s[None, :, :] + scan.delta[:, None, None]).astype(np.float32)[None]  # (1, n_sub, V, W)
    lo = np.full((len(scan.z),) + s.shape[1:], -np.inf, np.float32)
    hi = np.full_like(lo, np.inf)
    B = blk.B
    for k in range(3):
        Bk = B[k, :3]
        q0 = (Bk[:2] @ scan.rot + Bk[2] * scan.z + B[k, 3] - blk.mid[k])  # (K,)
        qn = scan.n @ Bk[:2]  # (V,)
        qm = scan.m @ Bk[:2]
        qm = np.where(np.abs(qm) < 1e-6, np.where(qm < 0, -1e-6, 1e-6), qm)
        h = blk.half[k]
        q = (q0[:, None, None, None].astype(np.float32) + s * qn[None, None, :, None].astype(np.float32))
        inv = (1.0 / qm).astype(np.float32)[None, None, :, None]
        ta = (-h - q) * inv
        tb = (h - q) * inv
        np.maximum(lo, np.minimum(ta, tb), out=lo)
        np.minimum(hi, np.maximum(ta, tb), out=hi)
    out = hi - lo
    np.maximum(out, 0.0, out=out)
    return out


def _poly_sum(L: np.ndarray, mu: np.ndarray, w: np.ndarray) -> np.ndarray:
    """sum_E w(E) exp(-mu(E, :) @ L), L (M, N) float32 → (N,) float64."""
    X = mu @ L
    np.negative(X, out=X)
    np.exp(X, out=X)
    return w @ X


def _transmission(Ls: np.ndarray, mu: np.ndarray, w: np.ndarray, pool) -> np.ndarray:
    """Mean-normalised transmission for paths Ls (M, N): chunks run on the pool."""
    N = Ls.shape[1]
    starts = range(0, N, _CHUNK_RAYS)
    parts = list(pool.map(lambda k: _poly_sum(Ls[:, k:k + _CHUNK_RAYS], mu, w), starts))
    return np.concatenate(parts) if parts else np.zeros(0)


def _project(scene: _Scene, scan: _Scan, sp: _Spectral, materials: list, pool) -> np.ndarray:
    """Mean transmission I / I0 (V, B) of the scene, averaged over planes and sub-rays."""
    V, Bn, ns, K = len(scan.theta), scan.n_bins, len(scan.delta), len(scan.z)
    idx = {m: i for i, m in enumerate(materials)}
    mu = np.stack([sp.mu[m] for m in materials], axis=1).astype(np.float32)  # (E, M)
    w = sp.weights.astype(np.float32)
    M = len(materials)
    # background (body, bone, tissue): elliptic cylinders along patient z, whose cuts have
    # one shape in every plane and move by z * shift (not at all for an axial slice)
    shifts = np.array([e.shift for e in scene.ellipses]).reshape(-1, 2)
    span = float(scan.z.max() - scan.z.min())
    invariant = len(shifts) == 0 or float(np.abs(shifts).max()) * span < 1e-4
    if not invariant and float(np.abs(shifts - shifts[0]).max()) > 1e-9:  # pragma: no cover - one axis for all
        raise AssertionError("background cylinders must share their axis")
    bg_z = [0.0] if invariant else list(scan.z)
    bg_mats = sorted({m for e in scene.ellipses for m in e.weights}, key=idx.get)
    idx_bg = {m: i for i, m in enumerate(bg_mats)}
    sel = [idx[m] for m in bg_mats]
    # local objects (block, rods): windows of bins per view
    objs = []
    if scene.block is not None:
        pts = _box_in_slab(scene.block, scan.half_T + 1e-3)
        if pts is not None:
            proj = (pts - scan.rot) @ scan.n.T  # (P, V)
            b0, W = scan.window(proj.min(axis=0), proj.max(axis=0))
            objs.append(("block", scene.block, b0, W))
    for r in scene.rods:
        vis = _rod_visible(r, scan.half_T)
        if vis is None:
            continue
        qa, qb = vis
        pa, pb = (qa[:2] - scan.rot) @ scan.n.T, (qb[:2] - scan.rot) @ scan.n.T
        b0, W = scan.window(np.minimum(pa, pb) - r.radius, np.maximum(pa, pb) + r.radius)
        objs.append(("rod", r, b0, W))
    if objs:
        lo_b = np.min([o[2] for o in objs], axis=0)
        hi_b = np.max([o[2] + o[3] for o in objs], axis=0)
        Wu = int(np.max(hi_b - lo_b))
        w0 = np.clip(lo_b, 0, Bn - Wu)
        win = w0[:, None] + np.arange(Wu)[None, :]  # (V, Wu)
        vv = np.arange(V)[:, None]
        L_loc = np.zeros((M, K, ns, V, Wu), np.float32)
        for kind, ob, b0, W in objs:
            Lk = _block_lengths(ob, scan, b0, W) if kind == "block" else _rod_lengths(ob, scan, b0, W)
            cols = (b0 - w0)[:, None] + np.arange(W)[None, :]
            L_loc[idx[ob.material]][:, :, vv, cols] += Lk
        s_win = scan.s[win][None] + scan.delta[:, None, None]  # (ns, V, Wu)
        L_bg_win = np.stack([_bg_paths(scene.ellipses, scan, z, s_win, idx_bg) for z in bg_z], axis=1)
    # background over the whole detector, in the mid-plane
    if sel:
        s_full = scan.s[None, None, :] + scan.delta[:, None, None]  # (ns, 1, B)
        L_bg = _bg_paths(scene.ellipses, scan, 0.0, s_full, idx_bg)
        t0 = _transmission(L_bg.reshape(len(sel), -1), mu[:, sel], w, pool).reshape(ns, V, Bn)
        del L_bg
        I = t0.mean(axis=0) if invariant else _slab_average(t0, scan, shifts[0])
        del t0
        if not invariant:
            # where an ellipse's rim is tangent to the rays the transmission is too steep to
            # interpolate: there, every plane exactly
            reach = float(np.abs(scan.z).max()) * np.abs(scan.n @ shifts[0]) + 1e-3
            cols = []
            for e in scene.ellipses:
                sc_ = scan.n @ (e.c0 - scan.rot)
                h = np.sqrt(np.einsum("vi,ij,vj->v", scan.n, np.linalg.inv(e.A), scan.n))
                for edge in (sc_ - h, sc_ + h):
                    b0, W = scan.window(edge - reach, edge + reach)
                    cols.append(b0[:, None] + np.arange(W)[None, :])
            cols = np.concatenate(cols, axis=1)  # (V, C); overlaps get the same values twice
            s_e = scan.s[cols][None] + scan.delta[:, None, None]
            L_e = np.stack([_bg_paths(scene.ellipses, scan, z, s_e, idx_bg) for z in scan.z], axis=1)
            t_e = _transmission(L_e.reshape(len(sel), -1), mu[:, sel], w, pool)
            I[np.arange(V)[:, None], cols] = t_e.reshape(K, ns, V, cols.shape[1]).mean(axis=(0, 1))
    else:
        I = np.ones((V, Bn))
    if objs:
        # the windows: every material, every plane, every sub-ray
        vchunk = max(1, _CHUNK_RAYS // (K * ns * Wu))

        def one(v0: int) -> np.ndarray:
            v1 = min(V, v0 + vchunk)
            Ll = L_loc[:, :, :, v0:v1].copy()  # (M, K, ns, v, Wu)
            if sel:  # the background's paths, broadcast over the planes if it is the same in all
                Ll[sel] += L_bg_win[:, :, :, v0:v1]
            t = _poly_sum(Ll.reshape(M, -1), mu, w).reshape(K, ns, v1 - v0, Wu)
            return t.mean(axis=(0, 1))

        parts = list(pool.map(one, range(0, V, vchunk)))
        I[np.arange(V)[:, None], win] = np.concatenate(parts, axis=0)
    return I


# --------------------------------------------------------------------------- reconstruction


def _kernel_window(name: str, f: np.ndarray, f_nyq: float, pixel_mm: float) -> np.ndarray:
    af = np.abs(f)
    if name == "ram-lak":
        return np.ones_like(f)
    if name == "shepp-logan":
        return np.sinc(af / (2 * f_nyq))
    if name == "standard":
        fc = min(f_nyq, 1.0 / (2 * pixel_mm))
        return np.where(af < fc, 0.5 * (1 + np.cos(np.pi * af / fc)), 0.0)
    fc = min(f_nyq, 1.0 / pixel_mm)  # sharp
    return np.where(af < fc, np.cos(0.5 * np.pi * af / fc), 0.0)


def _rebin(p: np.ndarray, scan: _Scan, prm: PhysicsParams):
    """360 → 180 deg: (p (V', B'), theta (V',), s (B',), tau)."""
    V = p.shape[0]
    if prm.arc_deg == 180.0:
        return p, scan.theta, scan.s, scan.bin_mm
    h = V // 2
    direct, conj = p[:h], p[h:, ::-1]
    if scan.offset:
        out = np.empty((h, 2 * p.shape[1]))
        out[:, 1::2] = direct
        out[:, 0::2] = conj
        nb = p.shape[1]
        s = (np.arange(2 * nb) / 2 - (nb - 1) / 2 - 0.25) * scan.bin_mm
        return out, scan.theta[:h], s, scan.bin_mm / 2
    return 0.5 * (direct + conj), scan.theta[:h], scan.s, scan.bin_mm


def _fbp(p: np.ndarray, theta: np.ndarray, s: np.ndarray, tau: float, kernel: str, rot: np.ndarray,
         shape, spacing, pool, n_threads: int) -> np.ndarray:
    """Filtered backprojection of parallel projections over 180 deg onto the slice grid (1/mm)."""
    V, nb = p.shape
    npad = 1 << int(math.ceil(math.log2(2 * nb)))
    k = np.arange(npad)
    k = np.where(k < npad // 2, k, k - npad)
    h = np.zeros(npad)
    h[0] = 1.0 / (4 * tau * tau)
    odd = k % 2 == 1
    h[odd] = -1.0 / (np.pi * k[odd] * tau) ** 2
    H = np.real(np.fft.rfft(h)) * tau
    f = np.fft.rfftfreq(npad, tau)
    H *= _kernel_window(kernel, f, 1.0 / (2 * tau), min(spacing))
    q = np.fft.irfft(np.fft.rfft(p, npad, axis=1) * H[None, :], npad, axis=1)[:, :nb]
    qp = np.zeros((V, nb + 2), np.float32)
    qp[:, 1:-1] = q
    dq = np.zeros_like(qp)
    dq[:, :-1] = qp[:, 1:] - qp[:, :-1]
    rows, cols = shape
    sr, sc = spacing
    X = (np.arange(cols) * sc - rot[0]).astype(np.float64)
    Y = (np.arange(rows) * sr - rot[1]).astype(np.float64)
    s0 = s[0] - tau  # the pad column
    hi = nb  # largest valid left index in the padded row (keeps i + 1 in range)

    def bp(views) -> np.ndarray:
        img = np.zeros((rows, cols), np.float32)
        for v in views:
            c, sn = math.cos(theta[v]), math.sin(theta[v])
            fx = (X * (c / tau) - s0 / tau).astype(np.float32)
            fy = (Y * (sn / tau)).astype(np.float32)
            t = fy[:, None] + fx[None, :]
            np.clip(t, 0.0, hi, out=t)
            i0 = t.astype(np.int32)
            t -= i0
            img += qp[v].take(i0)
            t *= dq[v].take(i0)
            img += t
        return img

    groups = [range(j, V, n_threads) for j in range(n_threads)]
    img = sum(pool.map(bp, groups))
    return img.astype(np.float64) * (np.pi / V)


# --------------------------------------------------------------------------- the chain


def _chain(scene: _Scene, prm: PhysicsParams, P: np.ndarray, shape, spacing, T: float, gen) -> tuple[np.ndarray, dict]:
    materials = []
    for e in scene.ellipses:
        materials += [m for m in e.weights if m not in materials]
    if scene.block is not None and scene.block.material not in materials:
        materials.append(scene.block.material)
    for r in scene.rods:
        if r.material not in materials:
            materials.append(r.material)
    if "water" not in materials:
        materials.append("water")
    sp = _spectral(prm.kvp, prm.filtration, prm.anode_angle_deg, prm.energy_bin_kev, tuple(sorted(materials)))
    scan = _make_scan(scene, prm, P, shape, spacing, T)
    with ThreadPoolExecutor(max_workers=prm.n_threads) as pool:
        I = _project(scene, scan, sp, materials, pool)
        # photon counts
        lam = prm.i0 * I
        counts = gen.poisson(lam).astype(np.float64) if prm.noise else lam
        if prm.electronic_noise > 0:
            counts = counts + gen.normal(0.0, prm.electronic_noise, counts.shape)
        np.maximum(counts, 1.0, out=counts)
        p = -np.log(counts / prm.i0)
        if prm.water_correction:
            p = _precorrect(p, sp)
        pr, th, s, tau = _rebin(p, scan, prm)
        mu_img = _fbp(pr, th, s, tau, prm.kernel, scan.rot, shape, spacing, pool, prm.n_threads)
    hu = 1000.0 * (mu_img / sp.mu_ref - 1.0)
    if prm.clip:
        np.clip(hu, HU_MIN, HU_MAX, out=hu)
    if prm.quantize:
        np.rint(hu, out=hu)
    info = dict(mu_ref_per_mm=sp.mu_ref, e_eff_kev=round(sp.e_eff_kev, 3), hvl_mm_al=round(sp.hvl_mm_al, 3),
                n_energy_groups=int(sp.energies.size), n_planes=int(len(scan.z)), n_bins=int(scan.n_bins),
                rotation_centre_slice_mm=scan.rot.tolist(), precorrection_fit_max_hu=round(sp.fit_residual_hu, 4))
    return hu.astype(np.float32), info


def _geometry(shape, pixel_spacing, slice_thickness, patient_T_slice):
    from ctbot.imaging.simulate import slice_geometry

    rows, cols = _shape(shape)
    sp = _pair(pixel_spacing, "pixel_spacing", positive=True)
    if sp[0] > 50 or sp[1] > 50:
        raise InputError(f"`pixel_spacing` must be at most 50 mm, got {pixel_spacing!r}")
    T = _num(slice_thickness, "slice_thickness", 0.0, 100.0, open_lo=True)
    P = slice_geometry((rows, cols), sp) if patient_T_slice is None else as_rigid(patient_T_slice, "patient_T_slice")
    if abs(P[2, 2]) < 0.5:
        raise InputError("the physics chain scans about patient z: the slice plane must be within 60 degrees of "
                         f"axial (|normal . z| >= 0.5), got a normal {np.round(P[:3, 2], 4).tolist()}")
    return (rows, cols), sp, T, P


def _uids(salt: int) -> tuple[str, str, str]:
    from pydicom.uid import generate_uid

    return tuple(generate_uid(entropy_srcs=[f"ctbot-physics:{salt}:{w}"]) for w in ("study", "series", "instance"))


def physics_slice(design: Design | str | None = None, patient_T_fid=None, *, seed=0, patient_T_slice=None,
                  shape=(320, 320), pixel_spacing=(0.5, 0.5), slice_thickness: float = 1.0,
                  params: PhysicsParams | None = None):
    """Scan and reconstruct one CT slice of a fiducial with the physics chain.

    Parameters
    ----------
    design : Design, path, built-in name or None (the default, ``ctbot-facecube``)
    patient_T_fid : array_like (4, 4), optional
        Pose of the fiducial (``fid`` → patient LPS, mm). Default:
        :func:`ctbot.imaging.simulate.random_pose` on this slice (all rods cut).
    seed : int or numpy.random.Generator
        All randomness (pose, noise, UIDs).
    patient_T_slice : array_like (4, 4), optional
        The slice plane (``slice`` → patient); default
        :func:`ctbot.imaging.simulate.slice_geometry` (axial, centred on patient (0, 0, 0)).
        Its normal must be within 60 deg of patient z.
    shape : (rows, cols)
        The reconstruction grid (the reconstruction field of view).
    pixel_spacing : (row_mm, col_mm)
    slice_thickness : float
        Slab thickness, mm (rectangular sensitivity profile centred on the plane).
    params : PhysicsParams, optional

    Returns
    -------
    ct : CTSlice
        HU, float32, with geometry and UIDs (deterministic from ``seed``), ready for
        :func:`ctbot.imaging.dicom_write.write_dicom`.
    truth : SliceTruth
        From :func:`ctbot.imaging.simulate.fiducial_truth`; ``params`` holds the chain's
        parameters and what it derived (effective energy, mu_ref, body centre, ...).

    Raises
    ------
    InputError
        Bad parameters, or a body placed over the fiducial block.

    Examples
    --------
    A small, coarse scan (90 views): every rod's truth spot is bright steel, clipped at the
    12-bit top of the HU range.

    >>> ct, truth = physics_slice(seed=0, shape=(96, 96), params=PhysicsParams(n_views=90))
    >>> len(truth.spots), ct.is_hu, ct.shape
    (6, True, (96, 96))
    >>> [round(float(ct.pixels[round(s["row"]), round(s["col"])])) for s in truth.spots]
    [3071, 3071, 3071, 3071, 3071, 3071]
    """
    from ctbot.imaging.simulate import fiducial_truth, random_pose

    design = load_design(design)
    prm = params if params is not None else PhysicsParams()
    if not isinstance(prm, PhysicsParams):
        raise InputError(f"`params` must be a PhysicsParams, got {type(prm).__name__}")
    gen = _gen(seed)
    shape, spacing, T, P = _geometry(shape, pixel_spacing, slice_thickness, patient_T_slice)
    if patient_T_fid is None:
        patient_T_fid = random_pose(design, gen, patient_T_slice=P, shape=shape, pixel_spacing=spacing,
                                    slice_thickness=T)
    T_fid = as_rigid(patient_T_fid, "patient_T_fid")
    scene, centre = _fiducial_scene(design, T_fid, P, prm, shape, spacing)
    salt = int(gen.integers(0, 2**62))
    pixels, info = _chain(scene, prm, P, shape, spacing, T, gen)
    pdict = dict(prm.to_dict(), **info, shape=list(shape), pixel_spacing=list(spacing), slice_thickness=T,
                 seed=int(seed) if isinstance(seed, (int, np.integer)) else None,
                 body_centre_patient_mm=None if centre is None else [round(c, 6) for c in centre],
                 hu_range=[HU_MIN, HU_MAX], simulator="ctbot.imaging.simulate.physics")
    study, series, inst = _uids(salt)
    ct = CTSlice(pixels, pixel_spacing=spacing, slice_thickness=T, patient_T_slice=P, modality="CT", is_hu=True,
                 series_uid=series, instance_uid=inst, study_uid=study,
                 source=f"physics-simulated ({design.name}, seed {pdict['seed']})")
    truth = fiducial_truth(design, T_fid, P, shape=shape, pixel_spacing=spacing, slice_thickness=T, params=pdict)
    return ct, truth


def _image_centre_patient(P: np.ndarray, shape, spacing) -> np.ndarray:
    rows, cols = shape
    return P[:3, :3] @ np.array([(cols - 1) * spacing[1] / 2, (rows - 1) * spacing[0] / 2, 0.0]) + P[:3, 3]


def _fiducial_scene(design: Design, T_fid: np.ndarray, P: np.ndarray, prm: PhysicsParams, shape, spacing):
    ellipses, centre = [], None
    if prm.body:
        pts = _box_edge_points_patient(design, T_fid)
        semi = prm.body_semi_axes_mm
        if prm.body_centre_mm is None:
            cx = float(_image_centre_patient(P, shape, spacing)[0])
            centre = _auto_body_centre(pts, semi, prm.body_gap_mm, cx)
        else:
            centre = prm.body_centre_mm
            if _overlaps(pts, centre, semi):
                raise InputError(f"`body_centre_mm` {list(centre)} with `body_semi_axes_mm` {list(semi)} puts the "
                                 "body over the fiducial block; move it or leave body_centre_mm=None")
        ellipses = _body_ellipses(P, centre, prm)
    block = _block_of(design, P, T_fid, prm.block_material) if prm.block else None
    rods = []
    if prm.rods:
        for r in design.rods:
            a = T_fid[:3, :3] @ r.start + T_fid[:3, 3]
            b = T_fid[:3, :3] @ r.end + T_fid[:3, 3]
            rods.append(_rod_of(a, b, r.diameter, P, prm.rod_material))
    return _Scene(ellipses, rods, block, centre), centre


def physics_phantom_slice(*, rods: Sequence = (), seed=0, patient_T_slice=None, shape=(320, 320),
                          pixel_spacing=(0.5, 0.5), slice_thickness: float = 1.0,
                          params: PhysicsParams | None = None):
    """Scan a phantom without a fiducial: the body (water, spine, ...) and optional loose rods.

    Parameters
    ----------
    rods : sequence of (start, end, diameter)
        Cylinders of ``params.rod_material``: start and end (3,) mm in the patient frame,
        diameter mm.
    seed, patient_T_slice, shape, pixel_spacing, slice_thickness, params
        As :func:`physics_slice`. The body is centred on the image centre unless
        ``params.body_centre_mm`` says otherwise.

    Returns
    -------
    ct : CTSlice
    info : dict
        The parameters and what the chain derived (``mu_ref_per_mm``, ``e_eff_kev``,
        ``body_centre_patient_mm``, ...).

    Examples
    --------
    >>> ct, info = physics_phantom_slice(shape=(64, 64), pixel_spacing=(1.0, 1.0),
    ...     params=PhysicsParams(n_views=360, body_semi_axes_mm=(60.0, 50.0), bone=False, noise=False))
    >>> abs(float(ct.pixels[28:36, 28:36].mean())) < 5.0
    True
    """
    prm = params if params is not None else PhysicsParams()
    if not isinstance(prm, PhysicsParams):
        raise InputError(f"`params` must be a PhysicsParams, got {type(prm).__name__}")
    gen = _gen(seed)
    shape, spacing, T, P = _geometry(shape, pixel_spacing, slice_thickness, patient_T_slice)
    rod_objs = []
    if isinstance(rods, (str, bytes)) or not isinstance(rods, Sequence):
        raise InputError(f"`rods` must be a sequence of (start, end, diameter), got {rods!r}")
    for i, item in enumerate(rods):
        try:
            a, b, dia = item
            a, b = np.asarray(a, float).reshape(3), np.asarray(b, float).reshape(3)
            dia = float(dia)
        except (TypeError, ValueError):
            raise InputError(f"`rods[{i}]` must be (start (3,), end (3,), diameter) in mm, got {item!r}") from None
        if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b)) and math.isfinite(dia) and dia > 0):
            raise InputError(f"`rods[{i}]` must have finite end points and a positive diameter, got {item!r}")
        if np.linalg.norm(b - a) < 0.1:
            raise InputError(f"`rods[{i}]`: start and end must be at least 0.1 mm apart")
        rod_objs.append(_rod_of(a, b, dia, P, prm.rod_material))
    centre = None
    ellipses = []
    if prm.body:
        if prm.body_centre_mm is None:
            c = _image_centre_patient(P, shape, spacing)
            centre = (float(c[0]), float(c[1]))
        else:
            centre = prm.body_centre_mm
        ellipses = _body_ellipses(P, centre, prm)
    scene = _Scene(ellipses, rod_objs, None, centre)
    salt = int(gen.integers(0, 2**62))
    pixels, info = _chain(scene, prm, P, shape, spacing, T, gen)
    study, series, inst = _uids(salt)
    ct = CTSlice(pixels, pixel_spacing=spacing, slice_thickness=T, patient_T_slice=P, modality="CT", is_hu=True,
                 series_uid=series, instance_uid=inst, study_uid=study, source="physics-simulated phantom")
    out = dict(prm.to_dict(), **info, body_centre_patient_mm=None if centre is None else list(centre),
               simulator="ctbot.imaging.simulate.physics")
    return ct, out


# --------------------------------------------------------------------------- validation helpers


def _gen(seed) -> np.random.Generator:
    if isinstance(seed, np.random.Generator):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"`seed` must be an int >= 0 or a numpy.random.Generator, got {seed!r}")
    return np.random.default_rng(int(seed))


def _num(v, name: str, lo: float, hi: float, open_lo: bool = False) -> float:
    if isinstance(v, (bool, np.bool_)):
        raise InputError(f"`{name}` must be a number, got {v!r}")
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise InputError(f"`{name}` must be a number, got {v!r}") from None
    if not math.isfinite(x) or x > hi or x < lo or (open_lo and x <= lo):
        rng = f"({lo}, {hi}]" if open_lo else f"[{lo}, {hi}]"
        raise InputError(f"`{name}` must be a finite number in {rng}, got {v!r}")
    return x


def _int(v, name: str, lo: int, hi: int) -> int:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise InputError(f"`{name}` must be an integer, got {v!r}")
    if not lo <= int(v) <= hi:
        raise InputError(f"`{name}` must be between {lo} and {hi}, got {v!r}")
    return int(v)


def _pair(v, name: str, positive: bool = False) -> tuple[float, float]:
    try:
        a = np.asarray(v, float).reshape(-1) if not isinstance(v, (str, bytes)) else np.zeros(0)
    except (TypeError, ValueError):
        a = np.zeros(0)
    if a.shape != (2,) or not np.all(np.isfinite(a)) or (positive and np.any(a <= 0)):
        what = "2 positive numbers" if positive else "2 finite numbers"
        raise InputError(f"`{name}` must be {what}, got {v!r}")
    return float(a[0]), float(a[1])


def _shape(shape) -> tuple[int, int]:
    try:
        r, c = (int(x) for x in shape)
        ok = len(tuple(shape)) == 2 and all(float(x) == int(x) for x in shape)
    except (TypeError, ValueError):
        ok = False
    if not ok or not (8 <= r <= 4096 and 8 <= c <= 4096):
        raise InputError(f"`shape` must be 2 integers (rows, cols) between 8 and 4096, got {shape!r}")
    return r, c

