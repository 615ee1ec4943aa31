"""The radial quantile's fixed sample, kept in the user's cache folder: the same numbers as
computed, a damaged file ignored and written anew, and a one-shot process that finds it never
imports scipy.stats (about 1 s of a `ctbot register`)."""

import os
import subprocess
import sys

import numpy as np
import pytest

from ctbot import stats


@pytest.fixture
def fresh(tmp_path, monkeypatch):
    """An empty cache folder of the test's own, and the module's in-memory copies forgotten."""
    monkeypatch.setenv("CTBOT_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(stats, "_SAMPLES", {})
    monkeypatch.setattr(stats, "_TAILS", {})
    return tmp_path


def test_the_cached_sample_is_the_computed_one(fresh):
    z = stats._normal_sample(3)  # computed (nothing cached), then stored
    path = stats._sample_path(3)
    assert path.parent == fresh and path.exists()
    stats._SAMPLES.clear()
    z2 = stats._normal_sample(3)  # read back
    assert z2 is not z and np.array_equal(z, z2)
    from scipy.stats import norm, qmc

    u = qmc.Sobol(d=3, scramble=True, seed=20240601).random_base2(16)
    assert np.array_equal(z2, norm.ppf(np.clip(u, 1e-12, 1 - 1e-12)))
    C = np.diag([4.0, 1.0, 0.25])
    r = stats.radial_quantile(C, 0.99)
    stats._SAMPLES.clear()
    stats._TAILS.clear()
    assert stats.radial_quantile(C, 0.99) == r


def test_a_damaged_cache_file_is_ignored_and_written_anew(fresh):
    z = stats._normal_sample(2)
    path = stats._sample_path(2)
    with np.load(path) as f:
        bad, digest = f["z"].copy(), str(f["sha256"])
    bad[1234, 1] += 0.5  # one number changed, the stored digest kept
    np.savez(path, z=bad, sha256=np.array(digest))
    stats._SAMPLES.clear()
    assert np.array_equal(stats._normal_sample(2), z)  # computed again: the bad file was not used
    with np.load(path) as f:
        assert np.array_equal(f["z"], z)  # and the file is good again
    path.write_bytes(b"not a numpy file")
    stats._SAMPLES.clear()
    assert np.array_equal(stats._normal_sample(2), z)


def test_a_process_that_finds_the_sample_does_not_import_scipy_stats(fresh):
    stats._normal_sample(3)  # the cache filled
    code = ("import sys, numpy as np\n"
            "from ctbot.stats import radial_quantile\n"
            "r = radial_quantile(np.diag([4.0, 1.0, 0.25]), 0.99)\n"
            "print(r, 'scipy.stats' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                         env=dict(os.environ, CTBOT_CACHE_DIR=str(fresh)))
    assert out.returncode == 0, out.stderr
    r, imported = out.stdout.split()
    assert imported == "False"
    assert float(r) == stats.radial_quantile(np.diag([4.0, 1.0, 0.25]), 0.99)
