import json

import numpy as np
import pytest

from ctbot.errors import DesignError
from ctbot.fiducial import builtin_design, load_design, plucker
from ctbot.fiducial.analysis import coplanar_triples, min_collinearity_mm, parallel_pairs, symmetries


def write(tmp_path, obj, name="d.json"):
    p = tmp_path / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


def rods4():
    return [
        {"id": "a", "start": [0, 0, 0], "end": [0, 30, 40]},
        {"id": "b", "start": [30, 0, 0], "end": [10, 30, 40]},
        {"id": "c", "start": [0, 30, 0], "end": [30, 10, 40]},
        {"id": "d", "start": [15, 0, 0], "end": [30, 30, 40], "diameter": 0.8},
    ]


def test_plucker_sign_pinned():
    # CONVENTIONS: w = y x p. Line along +z through (1, 0, 0): y = (0,0,1), w = (0,0,1) x (1,0,0) = (0,1,0)... with p=(1,0,0)
    y, w = plucker([1.0, 0, 0], [1.0, 0, 5])
    assert y.tolist() == [0.0, 0.0, 1.0]
    assert np.allclose(w, np.cross([0, 0, 1.0], [1.0, 0, 0]))
    assert np.allclose(w, [0.0, 1.0, 0.0])
    # any point on the line gives the same moment
    assert np.allclose(np.cross(y, [1.0, 0, 3.7]), w)


def test_load_roundtrip(tmp_path):
    p = write(tmp_path, {"name": "t", "rods": rods4()})
    d = load_design(p)
    assert d.ids == ["a", "b", "c", "d"]
    assert d.diameters.tolist() == [1.0, 1.0, 1.0, 0.8]
    assert np.allclose(d.base_T_fid, np.eye(4))
    assert np.allclose(np.linalg.norm(d.directions, axis=1), 1)
    assert np.allclose(np.einsum("ij,ij->i", d.moments, d.ends), 0)
    d2 = load_design(write(tmp_path, d.to_dict(), "e.json"))
    assert np.allclose(d2.starts, d.starts) and d2.ids == d.ids


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        ({"name": "x"}, "missing key 'rods'"),
        ({"rods": rods4()[:3]}, "rods: a design needs at least 4 rods, got 3"),
        ({"rods": rods4()[:3] + [{"id": "z", "start": [1, 1, 1], "end": [1, 1, 1]}]}, r"rods\[3\]: rod 'z' has length 0 mm: start and end must be at least 1.0 mm apart"),
        ({"rods": rods4() + [dict(rods4()[0], id="e")]}, r"rods\[4\]: rods 'a' and 'e' are duplicates"),
        ({"rods": rods4() + [dict(rods4()[1], id="a", start=[1, 2, 3])]}, r"rods\[4\]\.id: rod ids must be unique, 'a' repeats rods\[0\]"),
        ('{"rods": [{"start": [NaN, 0, 0], "end": [0, 0, 1]}, {}, {}, {}]}', r"rods\[0\]\.start: contains NaN or infinite values"),
        ({"rods": rods4()[:3] + [{"id": "q", "start": [0, 0], "end": [1, 1, 1]}]}, r"rods\[3\]\.start: must be 3 numbers \[x, y, z\] in mm, got \[0, 0\]"),
        ({"rods": rods4()[:3] + [{"id": "q", "end": [1, 1, 1]}]}, r"rods\[3\]: missing key 'start'"),
        ({"rods": rods4(), "base_T_fid": [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}, "base_T_fid: must be a rigid transform: the rotation part is not orthonormal"),
        ({"rods": [dict(r, diameter=-1) for r in rods4()]}, r"rods\[0\]\.diameter: must be a positive number of mm, got -1 \(and 3 other problems\)"),
        ([1, 2], "must be a JSON object"),
    ],
)
def test_bad_design_files(tmp_path, content, message):
    with pytest.raises(DesignError, match=message):
        load_design(write(tmp_path, content))


def test_missing_file_and_unknown_builtin(tmp_path):
    with pytest.raises(DesignError, match="design file not found"):
        load_design(tmp_path / "nope.json")
    with pytest.raises(DesignError, match="no built-in design"):
        builtin_design("nope")


def test_builtin_cube_properties():
    d = builtin_design("ctbot-cube")
    assert len(d.rods) == 6 and set(d.diameters) == {1.0}
    lo, size = d.body_box()
    assert size.tolist() == [30.0, 30.0, 40.0]
    assert np.all(d.starts >= lo) and np.all(d.ends <= lo + size)
    assert parallel_pairs(d, angle_tol_deg=15) == []
    assert coplanar_triples(d) == []
    assert min_collinearity_mm(d, 0.1, 0.9, n=161) > 1.5
    assert symmetries(d) == []


def test_symmetry_detected_on_symmetric_design():
    # a square prism of 4 rods twisted the same way has a 4-fold rotation symmetry
    rods = []
    for k in range(4):
        a0, a1 = np.pi / 2 * k, np.pi / 2 * k + 1.0
        rods.append({"id": str(k), "start": [10 * np.cos(a0), 10 * np.sin(a0), 0], "end": [10 * np.cos(a1), 10 * np.sin(a1), 40]})
    from ctbot.fiducial import design_from_dict

    d = design_from_dict({"rods": rods})
    syms = symmetries(d)
    assert len(syms) >= 3  # rotations by 90, 180, 270 degrees (and a half-turn flip)
    assert any(all(not f for _, _, f in s) for s in syms)


def test_intersect_plane_respects_extent():
    d = builtin_design()
    # slice frame = fid frame shifted up by 20 mm: all six rods cross
    T = np.eye(4)
    T[2, 3] = 20.0
    xy, inside, lam = d.intersect_plane(T)
    assert inside.all()
    mid = (d.starts + d.ends) / 2
    assert np.allclose(xy, mid[:, :2])
    T[2, 3] = 45.0  # above the cube: no spot
    _, inside, _ = d.intersect_plane(T)
    assert not inside.any()
