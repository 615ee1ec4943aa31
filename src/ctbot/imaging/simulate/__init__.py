"""CT slices of a fiducial with exact ground truth: the simulator behind every test and benchmark.

Two image chains share one slice geometry, pose model and truth (:func:`fiducial_truth`):

- **fast** (this package's :func:`simulate_slice` / :func:`simulate_series`): an analytic
  renderer in the image domain, accurate where finding the rods' cross-sections to a
  fraction of a pixel needs it. **Partial volume** over the pixel area *and* the slab
  (metal integrated over ``supersample``² sub-pixel positions times 8–64 depths, so an
  oblique rod makes the elongated spot of an oblique cylinder cut by a slab); metal at its
  true attenuation (+8000 HU for the rods) before the scanner's **blur** (Gaussian PSF on
  top of the pixel aperture), **noise** (white or correlated), 12-bit **clipping** to
  [-1024, 3071] HU and rounding to integer HU; a soft-tissue **body**, the fiducial's
  **plastic block**, faint metal **streaks**; **clutter** with its own truth (blobs, some
  exactly rod-sized; needle-like metal; bone or contrast regions); a control **needle**;
  anisotropic pixels, gantry tilt, series.
- **physics** (``ctbot.imaging.simulate.physics``, imported on its own): an independent
  chain from tube spectra and attenuation data through a polychromatic forward
  projection, Poisson noise and water precorrection to FBP (needs the ``sim`` extra).

How the fast chain renders is one :class:`SliceParams`; the keywords of
:func:`simulate_slice` override its fields. Modules: ``params`` (SliceParams, HU
constants, checks), ``scene`` (geometry, poses, the 3-D scene), ``fast`` (the renderer),
``truth`` (SliceTruth). Frames follow ``shared/CONVENTIONS.md``: ``img`` (row, col),
``slice`` (x along col, y along row, mm, origin at pixel (0, 0)), ``patient`` (DICOM LPS).

Examples
--------
>>> from ctbot.fiducial import builtin_design
>>> from ctbot.imaging.simulate import simulate_slice
>>> ct, truth = simulate_slice(builtin_design(), seed=1, shape=(128, 128))
>>> ct.pixels.shape, len(truth.spots)
((128, 128), 6)
>>> float(ct.pixels.max()) <= 3071.0
True
"""

from ctbot.imaging.simulate.fast import simulate_series, simulate_slice
from ctbot.imaging.simulate.params import (
    HU_MAX,
    HU_MIN,
    NEEDLE_HU,
    PLASTIC_HU,
    ROD_HU,
    SliceParams,
)
from ctbot.imaging.simulate.scene import Needle, random_pose, slice_geometry
from ctbot.imaging.simulate.truth import SliceTruth, fiducial_truth

__all__ = [
    "HU_MIN",
    "HU_MAX",
    "ROD_HU",
    "PLASTIC_HU",
    "NEEDLE_HU",
    "Needle",
    "SliceParams",
    "SliceTruth",
    "slice_geometry",
    "random_pose",
    "simulate_slice",
    "simulate_series",
    "fiducial_truth",
]
