"""Slices that came out ``ok`` while more than 2 mm off 80 mm away in the coverage
benchmark's silent-wrong count (benchmarks/bench_coverage.py --wrong: rods rendered into
real CT slices, 3-5 mm slabs), kept as cases: each must now be refused, or right."""

from __future__ import annotations

import pytest

from ctbot.study.cases import Setting, available_backgrounds, score

# (design, slab mm, seed) on pydicom-data's 512² CT at 0.43 mm; what went wrong
CASES = [
    # a rod's spot merged with bone pulled the 6-rod fit; leaving out that spot, or either of
    # two good ones, fitted the rest as well; a good one went: 2.8 mm off
    ("ctbot-cube", 3.0, 500663),
    ("ctbot-cube", 3.0, 500384),  # the same, 2.2 mm off
    # tilted rods through a 5 mm slab on the skin's edge: two centroids 1-2.7 px off that
    # agree with one wrong pose (reduced chi² 0.3): 3.4 mm off
    ("ctbot-facecube", 5.0, 520443),
    ("ctbot-facecube", 5.0, 520231),  # centroids 0.2 px off on bone, 5 rods: 2.0 mm off
]


@pytest.mark.parametrize("design,slab,seed", CASES)
def test_a_former_silent_wrong_is_refused_or_right(design, slab, seed):
    if "ct-512-0.43mm" not in available_backgrounds():
        pytest.skip("pydicom-data's CT slices are not installed")
    out = score(Setting("real", design, 0.0, slab, 0.0, seed, background="ct-512-0.43mm"))
    if out["status"] == "ok":
        assert out["err6_max_mm"] <= 2.0, out
    else:
        assert out["reason"], out


def test_which_spot_is_wrong_cannot_be_told_is_ambiguous_and_says_so():
    if "ct-512-0.43mm" not in available_backgrounds():
        pytest.skip("pydicom-data's CT slices are not installed")
    out = score(Setting("real", "ctbot-cube", 0.0, 3.0, 0.0, 500663, background="ct-512-0.43mm"))
    assert out["status"] == "ambiguous", out
    assert "which cannot be told" in out["reason"] and "rod b" in out["reason"].replace(", b", " rod b"), out["reason"]
