import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ctbot.cli import main
from ctbot.fiducial import builtin_design


@pytest.fixture(scope="module")
def dicoms(tmp_path_factory):
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.imaging.simulate import simulate_slice

    d = builtin_design()
    root = tmp_path_factory.mktemp("reg")
    good, truth = simulate_slice(d, seed=11, n_blobs=3, shape=(256, 256))
    p_good = write_dicom(good, root / "good.dcm", truth=truth)
    empty, _ = simulate_slice(d, seed=12, shape=(256, 256), missing_rods=("a", "b", "c", "d"))
    p_empty = write_dicom(empty, root / "few.dcm")
    return root, Path(p_good), Path(p_empty), truth


def _lines(out):
    return [json.loads(line) for line in out.strip().splitlines()]


def test_register_json_lines_and_exit_codes(dicoms, capsys):
    root, good, few, truth = dicoms
    assert main(["register", str(good), "--json"]) == 0
    (r,) = _lines(capsys.readouterr().out)
    assert r["status"] == "ok" and r["input"] == str(good)
    T = np.array(r["patient_T_fid"])
    c = np.append(builtin_design().centre(), 1)
    assert np.linalg.norm((T - truth.patient_T_fid) @ c) < 0.3
    assert r["timing_ms"]["read"] > 0 and r["timing_ms"]["detect"] > 0
    assert r["timing_ms"]["total"] >= r["timing_ms"]["match"]
    # two inputs, one failing: one line each, in order, exit 1
    assert main(["register", str(good), str(few), "--json"]) == 1
    a, b = _lines(capsys.readouterr().out)
    assert (a["input"], a["status"]) == (str(good), "ok")
    assert b["input"] == str(few) and b["status"] == "failed" and b["patient_T_fid"] is None and b["reason"]


def test_register_human_summary(dicoms, capsys):
    _, good, few, _ = dicoms
    assert main(["register", str(good), str(few)]) == 1
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 2 and ": ok - 6 rods matched" in out[0] and ": FAILED - " in out[1]


def test_register_unreadable_image_is_a_failed_input(tmp_path, dicoms, capsys):
    _, good, _, _ = dicoms
    bad = tmp_path / "junk.dcm"
    bad.write_bytes(b"not dicom at all")
    assert main(["register", str(bad), str(good), "--json"]) == 1
    a, b = _lines(capsys.readouterr().out)
    assert a["status"] == "failed" and "cannot read the image" in a["reason"] and b["status"] == "ok"


def test_register_usage_errors_exit_2(tmp_path, dicoms, capsys):
    _, good, _, _ = dicoms
    assert main(["register", str(good), "--fiducial", str(tmp_path / "none.json")]) == 2
    assert "design file not found" in capsys.readouterr().err
    bad = tmp_path / "d.json"
    bad.write_text("{")
    assert main(["register", str(good), "--fiducial", str(bad)]) == 2
    assert main(["register"]) == 2
    assert main(["register", str(good), "--prior-z", "1", "2"]) == 2
    assert "--prior-z takes 3 numbers" in capsys.readouterr().err
    assert main(["register", str(good), "--min-rods", "3"]) == 2


def test_register_spots_file(tmp_path, capsys):
    d = builtin_design()
    T = np.eye(4)
    T[:3, 3] = [-90.0, -80.0, 20.0]
    xy, _, _ = d.intersect_plane(T)
    rc = xy[:, ::-1] / 0.5
    p = tmp_path / "spots.json"
    p.write_text(json.dumps({"pixel_spacing": [0.5, 0.5], "spots": [{"col": c, "row": r} for r, c in rc]}))
    assert main(["register", "--spots", str(p), "--json", "--sigma-px", "0.05"]) == 0
    (r,) = _lines(capsys.readouterr().out)
    assert r["status"] == "ok" and r["rms_residual_px"] < 1e-3
    assert np.allclose(np.array(r["patient_T_fid"]), np.linalg.inv(T), atol=1e-4)
    q = tmp_path / "bad.json"
    q.write_text('{"spots": []}')
    assert main(["register", "--spots", str(q), "--json"]) == 1
    (r,) = _lines(capsys.readouterr().out)
    assert r["status"] == "failed" and "missing key 'pixel_spacing'" in r["reason"]


def test_register_nrrd_zframe_with_prior(capsys):
    path = Path("/work/shared/data/zframe-mr/CoverTemplateMasked.nrrd")
    if not path.exists():
        pytest.skip("Z-frame data not available")
    args = ["register", str(path), "--fiducial", "zframe", "--threshold", "300", "--slice-index", "8", "--json",
            "--max-tre99-mm", "6", "--max-tre-mm", "2.5"]  # an MR frame: see test_zframe_mr.py
    assert main(args) == 1
    (r,) = _lines(capsys.readouterr().out)
    assert r["status"] == "ambiguous" and len(r["candidates"]) == 2
    assert main(args + ["--prior-z", "normal"]) == 0
    (r,) = _lines(capsys.readouterr().out)
    assert r["status"] == "ok" and r["input"].endswith("#8") and r["n_rods"] == 7


def test_cli_subprocess_stdout_is_only_json(dicoms):
    _, good, _, _ = dicoms
    exe = Path(sys.executable).parent / "ctbot"
    p = subprocess.run([str(exe), "-v", "register", str(good), "--json"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["status"] == "ok"
