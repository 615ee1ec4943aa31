"""Detection on real data no one on this project made: the 7-rod Z-frame MR volume."""

from pathlib import Path

import numpy as np
import pytest

from ctbot.fiducial import builtin_design
from ctbot.imaging.detect import detect_spots
from ctbot.imaging.nrrd import read_nrrd_slices

ZFRAME = Path(__file__).resolve().parents[3] / "shared" / "data" / "zframe-mr" / "CoverTemplateMasked.nrrd"

pytestmark = pytest.mark.skipif(not ZFRAME.exists(), reason=f"test data not found at {ZFRAME}")


@pytest.fixture(scope="module")
def zframe_slices():
    return read_nrrd_slices(ZFRAME)


@pytest.mark.parametrize("k", range(5, 12))
def test_seven_spots_on_slices_5_to_11(zframe_slices, k):
    spots = detect_spots(zframe_slices[k], builtin_design("zframe"), threshold=300)
    assert len(spots) == 7, (spots.rc_img, spots.rejected_reason)
    # the four round spots (rods along z) sit at the corners of a 60 mm square
    xy = spots.xy_slice(zframe_slices[k])
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    assert np.isclose(d.max(), 60 * np.sqrt(2), atol=4.0)


@pytest.mark.parametrize("k", [0, 1, 2, 3, 4, 12, 15, 19])
def test_nothing_on_empty_slices(zframe_slices, k):
    assert len(detect_spots(zframe_slices[k], builtin_design("zframe"), threshold=300)) == 0


def test_mr_without_threshold_is_refused(zframe_slices):
    from ctbot.errors import InputError

    with pytest.raises(InputError, match="not CT in Hounsfield units"):
        detect_spots(zframe_slices[7], builtin_design("zframe"))
