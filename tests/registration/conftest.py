"""Synthetic spots for registration tests: exact crossings + Gaussian noise + outliers."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation


def random_fid_T_slice(design, rng, max_tilt_deg=30.0, height_frac=(0.15, 0.85), image_mm=(60.0, 190.0)):
    """A slice plane cutting the fiducial: normal within max_tilt of fid z, random in-plane angle."""
    lo, size = design.body_box()
    tilt = np.radians(rng.uniform(0, max_tilt_deg))
    az = rng.uniform(0, 2 * np.pi)
    spin = rng.uniform(0, 2 * np.pi)
    R = Rotation.from_euler("zyz", [az, tilt, spin]).as_matrix()  # columns: slice x, y, normal in fid
    c = design.centre().copy()
    c[2] = lo[2] + size[2] * rng.uniform(*height_frac)
    X0, Y0 = rng.uniform(*image_mm, size=2)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c - X0 * R[:, 0] - Y0 * R[:, 1]
    return T


def make_spots(design, fid_T_slice, rng, sigma_mm=0.05, n_out=0, missing=(), spread_mm=40.0):
    """Observed spots (shuffled) and the truth: rod index per spot (-1 outlier)."""
    xy, inside, _ = design.intersect_plane(fid_T_slice)
    idx = [i for i in np.flatnonzero(inside) if design.ids[i] not in missing]
    pts = xy[idx] + rng.normal(0, sigma_mm, (len(idx), 2))
    lab = list(idx)
    if n_out:
        c = xy[idx].mean(axis=0) if idx else np.array([100.0, 100.0])
        out = c + rng.uniform(-spread_mm, spread_mm, (n_out, 2))
        pts = np.vstack([pts, out])
        lab += [-1] * n_out
    perm = rng.permutation(len(pts))
    return pts[perm], np.array(lab)[perm]


@pytest.fixture
def synth():
    class S:
        random_fid_T_slice = staticmethod(random_fid_T_slice)
        make_spots = staticmethod(make_spots)

    return S
