"""The JSON files users give ctbot (ctbot.schemas): nested fields named by their path, one
line, the formats of CONVENTIONS.md kept to the letter (what was valid stays valid, what was
refused stays refused)."""

import json
import subprocess
import sys
from importlib import resources

import numpy as np
import pytest

from ctbot.errors import DesignError, InputError
from ctbot.fiducial import builtin_design, design_from_dict, load_design
from ctbot.fiducial.fiducial_set import fiducial_set_from_dict, load_fiducial
from ctbot.registration import load_spots_json
from ctbot.robot.geometry import geometry_from_dict


def rods4():
    return [{"id": k, "start": [i, 0, 0], "end": [0, i, 40]} for i, k in enumerate("abcd", 1)]


def geometry():
    return json.loads(resources.files("ctbot.robot").joinpath("ctbot-5dof.json").read_text())


def spots():
    return {"pixel_spacing": [0.5, 0.5], "spots": [{"col": 1, "row": 2}, {"col": 3, "row": 4}, {"col": 5, "row": 6}]}


def _one_plain_line(message):
    # a sentence of ours, never pydantic's dump
    assert "\n" not in message
    for dump in ("pydantic", "validation error", "Input should", "For further information", "type="):
        assert dump not in message


def _set(tmp_path, data, name="set.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return p


@pytest.mark.parametrize("mutate, message", [
    (lambda s: s["fiducials"][1]["design"]["rods"][2].update(end=[1, 2]),
     r"set.json: fiducials\[1\]\.design\.rods\[2\]\.end: must be 3 numbers \[x, y, z\] in mm, got \[1, 2\]"),
    (lambda s: s["fiducials"][1]["design"]["rods"][0].update(diameter="1"),
     r"set.json: fiducials\[1\]\.design\.rods\[0\]\.diameter: must be a positive number of mm, got '1'"),
    (lambda s: s["fiducials"][1]["design"]["rods"][3].pop("start"),
     r"set.json: fiducials\[1\]\.design\.rods\[3\]: missing key 'start'"),
    (lambda s: s["fiducials"][1]["design"].update(body={"size": [30, 0, 40]}),
     r"set.json: fiducials\[1\]\.design\.body\.size: must be 3 positive numbers \[x, y, z\] in mm, got \[30.0, 0.0, 40.0\]"),
    (lambda s: s["fiducials"][1]["design"]["rods"].append(dict(rods4()[1], id="z")),
     r"set.json: fiducials\[1\]\.design\.rods\[4\]: rods 'b' and 'z' are duplicates"),
    (lambda s: s["fiducials"][0].update(base_T_fid=np.diag([1, 1, 1, 2]).tolist()),
     r"set.json: fiducials\[0\]\.base_T_fid: must be a rigid transform: the last row must be \[0, 0, 0, 1\]"),
    (lambda s: s["fiducials"][0].update(design=["ctbot-cube"]),
     r"set.json: fiducials\[0\]\.design: must be a built-in name, a path or a design object, got \['ctbot-cube'\]"),
    (lambda s: s["fiducials"].append("ctbot-cube"), r"set.json: fiducials\[2\]: must be an object, got a string"),
])
def test_nested_errors_of_a_fiducial_set_name_the_path(tmp_path, mutate, message):
    data = {"name": "s", "fiducials": [{"design": "ctbot-cube"},
                                       {"design": {"name": "four", "rods": rods4()},
                                        "base_T_fid": [[1, 0, 0, 60], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}]}
    assert len(load_fiducial(_set(tmp_path, data)).union.rods) == 10
    mutate(data)
    with pytest.raises(DesignError, match=message) as e:
        load_fiducial(_set(tmp_path, data))
    _one_plain_line(str(e.value))


def test_a_design_named_in_a_set_is_named_with_its_own_file(tmp_path):
    bad = tmp_path / "mine.json"
    bad.write_text(json.dumps({"rods": rods4()[:3] + [dict(rods4()[3], start=[0, 0, float("inf")])]}))
    p = _set(tmp_path, {"fiducials": [{"design": "ctbot-cube"}, {"design": "mine.json"}]})
    with pytest.raises(DesignError, match=r"set.json: fiducials\[1\]\.design: .*mine.json: rods\[3\]\.start: "
                                          r"contains NaN or infinite values"):
        fiducial_set_from_dict(json.loads(p.read_text()), str(p), root=tmp_path)


@pytest.mark.parametrize("mutate, message", [
    (lambda g: g["stages"][1].update(joint_min_deg=[60, "x"]),
     r"g.json: stages\[1\]\.joint_min_deg: must be 2 finite numbers \(deg\), got \[60, 'x'\]"),
    (lambda g: g["stages"][0].update(joint_max_deg=[60, 120]),
     r"g.json: stages\[0\]: joint limits must satisfy min < max <= min \+ 360 deg, got min \[60.0, -20.0\] max \[60.0, 120.0\]"),
    (lambda g: g["stages"][0].update(proximal_mm=0), r"g.json: stages\[0\]\.proximal_mm: must be > 0, got 0.0"),
    (lambda g: g["needle_driver"].update(spin_deg=[720, -720]),
     r"g.json: needle_driver\.spin_deg: must be \[min, max\] with min < max, got \[720.0, -720.0\]"),
    (lambda g: g["needle_driver"].pop("depth_velocity_mm_s"),
     r"g.json: needle_driver: missing key 'depth_velocity_mm_s'"),
    (lambda g: g["home"].update(direction=[0, 0, 2]), r"g.json: home\.direction: must be a unit vector, got norm 2.000000"),
    (lambda g: g.update(target_tolerance={"position_mm": 0.5, "angle_deg": float("nan")}),
     r"g.json: target_tolerance\.angle_deg: must be finite, got nan"),
    (lambda g: g.update(joint_velocity_limits=[40, 40, 40, 40]),
     r"g.json: joint_velocity_limits: must be 5 numbers .*, got \[40, 40, 40, 40\]"),
    (lambda g: g.update(stages=g["stages"][:1]), r"g.json: stages: must be a list of 2 five-bar stages"),
])
def test_nested_errors_of_a_geometry_name_the_path(mutate, message):
    g = geometry()
    mutate(g)
    with pytest.raises(InputError, match=message) as e:
        geometry_from_dict(g, "g.json")
    _one_plain_line(str(e.value))


@pytest.mark.parametrize("mutate, message", [
    (lambda s: s["spots"][2].update(sigma_px=[0.1, 0]),
     r"s.json: spots\[2\]\.sigma_px: must be a positive number of pixels or \[col, row\], got \[0.1, 0\]"),
    (lambda s: s["spots"][1].update(row=float("nan")), r"s.json: spots\[1\]\.row: must be finite, got nan"),
    (lambda s: s["spots"].__setitem__(1, [3, 4]), r"s.json: spots\[1\]: must be an object, got a list"),
    (lambda s: s.update(image_position=[0, 0, 1e7]), r"s.json: image_position: ImagePositionPatient .* lies more than"),
    (lambda s: s.update(image_orientation=[1, 0, 0]), r"s.json: image_orientation: must be 6 direction cosines"),
])
def test_nested_errors_of_a_spots_file_name_the_path(tmp_path, mutate, message):
    s = spots()
    mutate(s)
    p = tmp_path / "s.json"
    p.write_text(json.dumps(s))
    with pytest.raises(InputError, match=message) as e:
        load_spots_json(p)
    _one_plain_line(str(e.value))


def test_several_problems_name_the_first_and_count_the_others():
    rods = rods4()
    rods[1]["start"], rods[3]["end"] = [0, 0], "x"
    with pytest.raises(DesignError, match=r"^d.json: rods\[1\]\.start: must be 3 numbers .* \(and 1 other problem\)$"):
        design_from_dict({"rods": rods}, "d.json")


def test_what_was_valid_stays_valid(tmp_path):
    # the loaders read numbers with numpy / float(): numeric strings and nested lists passed
    rods = rods4()
    rods[0].update(start=["1", "0", "0"], diameter=2, note="extra keys are ignored")
    rods[1]["id"] = 7
    del rods[2]["id"]  # named by its index
    d = design_from_dict({"rods": rods, "description": "x"}, "path/to/four.json")
    assert d.name == "four" and d.ids == ["a", "7", "2", "d"] and d.diameters.tolist() == [2.0, 1.0, 1.0, 1.0]
    assert d.starts[0].tolist() == [1.0, 0.0, 0.0] and d.body_size is None
    p = tmp_path / "s.json"
    p.write_text(json.dumps({"pixel_spacing": [[0.5, 0.6]], "spots": [{"col": "1.5", "row": 2, "sigma_px": None}]}))
    s = load_spots_json(p)
    assert s["pixel_spacing"] == (0.5, 0.6) and s["rc_img"].tolist() == [[2.0, 1.5]] and s["sigma_px"] is None
    g = geometry()
    g["stages"][0]["name"] = None  # any name, as text
    g["max_tilt_deg"] = "40"
    assert geometry_from_dict(g).lower.name == "None"
    assert geometry_from_dict(geometry()).fingerprint == geometry_from_dict(geometry()).fingerprint


@pytest.mark.parametrize("load, data, message", [
    (design_from_dict, {"rods": rods4(), "name": None}, "name: must be a non-empty string, got None"),
    (design_from_dict, {"rods": rods4(), "body": None}, "body: must be an object, got null"),
    (design_from_dict, {"rods": rods4(), "base_T_fid": None}, "base_T_fid: must be a 4 x 4 matrix, got None"),
    (design_from_dict, {"rods": [dict(r, id=True) for r in rods4()]}, r"rods\[0\]\.id: must be a string, got True"),
    (design_from_dict, {"rods": [dict(r, diameter=True) for r in rods4()]}, r"rods\[0\]\.diameter: must be a positive"),
    (fiducial_set_from_dict, {"fiducials": [{"design": "ctbot-cube", "base_T_fid": None}]},
     r"fiducials\[0\]\.base_T_fid: must be a 4 x 4 matrix"),
    (fiducial_set_from_dict, {"fiducials": [{"design": ""}]}, r"fiducials\[0\]\.design: must be a built-in name"),
    (geometry_from_dict, dict(geometry(), target_tolerance=None), "target_tolerance: must be an object, got null"),
])
def test_what_was_refused_stays_refused(load, data, message):
    with pytest.raises((DesignError, InputError), match=message):
        load(data)


def test_cli_a_bad_design_file_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.json"
    rods = rods4()
    rods[2]["end"] = [0, 3, "forty"]
    bad.write_text(json.dumps({"name": "bad", "rods": rods}))
    s = tmp_path / "s.json"
    s.write_text(json.dumps(spots()))
    for prog, args in (("ctbot register", ["register", "--spots", str(s), "--fiducial", str(bad)]),
                       ("ctbot design check", ["design", "check", str(bad)])):
        out = subprocess.run([sys.executable, "-m", "ctbot", *args], capture_output=True, text=True, timeout=120)
        assert out.returncode == 2, out.stderr
        assert out.stderr.count("\n") == 1 and out.stderr.startswith(f"{prog}: error: ")
        assert f"bad.json: rods[2].end: must be 3 numbers [x, y, z] in mm, got [0, 3, 'forty']" in out.stderr
        _one_plain_line(out.stderr.strip())


def test_builtin_designs_pass_their_own_format():
    for name in ("ctbot-cube", "ctbot-facecube", "zframe", "fcal-2.0"):
        d = builtin_design(name)
        assert load_design(d).ids == design_from_dict(d.to_dict()).ids
