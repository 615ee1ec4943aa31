"""`ctbot register` → `ctbot plan` → `ctbot control`, as a user runs them (real processes, real files)."""

import json
import subprocess
import sys

import numpy as np
import pytest

from ctbot.fiducial import load_design
from ctbot.imaging.dicom_write import write_dicom, write_series
from ctbot.imaging.simulate import simulate_series, simulate_slice, slice_geometry


def ctbot(*args, cwd):
    return subprocess.run([sys.executable, "-m", "ctbot", *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=120)


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    """A robot on the patient (base z into the patient = patient +y), the fiducial on its base."""
    tmp = tmp_path_factory.mktemp("cli")
    design = load_design(None)
    patient_T_base = np.eye(4)
    patient_T_base[:3, :3] = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    patient_T_base[:3, 3] = [0.0, -60.0, 0.0]
    patient_T_fid = patient_T_base @ design.base_T_fid
    mid = (patient_T_fid @ np.r_[15.0, 15.0, 20.0, 1])[:3]
    ct, truth = simulate_slice(design, patient_T_fid, seed=5, slice_z=float(mid[2]), n_blobs=3)
    write_dicom(ct, tmp / "reg.dcm", truth=truth)
    to_patient = lambda p: patient_T_base[:3, :3] @ p + patient_T_base[:3, 3]  # noqa: E731
    entry = to_patient(np.array([0.0, 0.0, 0.0]))  # skin entry below the guide
    target = to_patient(np.array([5.0, 3.0, 80.0]))
    return dict(tmp=tmp, design=design, patient_T_fid=patient_T_fid, entry=entry, target=target)


def test_register_plan_control(case):
    tmp = case["tmp"]
    reg = ctbot("register", "reg.dcm", "--json", cwd=tmp)
    assert reg.returncode == 0, reg.stderr
    (tmp / "reg.json").write_text(reg.stdout)
    line = json.loads(reg.stdout)
    assert line["status"] == "ok"

    plan = ctbot("plan", "--registration", "reg.json", "--entry", *case["entry"], "--target", *case["target"],
                 "--out-dir", "out", "--json", cwd=tmp)
    assert plan.returncode == 0, plan.stderr
    out = json.loads(plan.stdout)
    assert out["status"] == "ok" and out["plan"]["status"] == "ok"
    p = out["plan"]
    assert len(p["joints"]["theta_deg"]) == 4
    assert p["skin_to_target_mm"] == pytest.approx(np.linalg.norm(case["target"] - case["entry"]), abs=1e-3)
    (tmp / "plan.json").write_text(plan.stdout)
    for f in ("registration.tfm", "plan.mrk.json", "plan.json"):
        assert (tmp / "out" / f).stat().st_size > 0

    # the needle placed exactly along the plan; a control series around the target
    target, entry = case["target"], case["entry"]
    needle = {"tip": target, "entry": entry, "diameter_mm": 1.2, "shaft_mm": 20.0}
    P0 = slice_geometry((160, 160), (0.5, 0.5), slice_z=float(target[2] - 3.0), centre_patient=(target[0], target[1]))
    vol = simulate_series(case["design"], case["patient_T_fid"], n_slices=9, spacing_mm=1.0, seed=9,
                          patient_T_slice=P0, needle=needle, shape=(160, 160))
    files = write_series(vol, tmp / "control")
    ctl = ctbot("control", *files, "--plan", "plan.json", "--json", cwd=tmp)
    assert ctl.returncode == 0, ctl.stderr
    rep = json.loads(ctl.stdout)
    assert rep["status"] == "ok"
    # the needle is exactly on the plan: what is reported is the measurement error alone
    assert rep["total_mm"] < 1.0 and rep["angle_deg"] < 2.0, rep
    assert rep["total_mm"] <= rep["predicted"]["bound_mm"]


def test_unreachable_plan_is_refused_with_reason(case):
    tmp = case["tmp"]
    if not (tmp / "reg.json").exists():
        reg = ctbot("register", "reg.dcm", "--json", cwd=tmp)
        (tmp / "reg.json").write_text(reg.stdout)
    far = case["entry"] + np.array([200.0, 0.0, 0.0])
    plan = ctbot("plan", "--registration", "reg.json", "--entry", *far, "--target", *case["target"], "--json", cwd=tmp)
    assert plan.returncode == 1
    out = json.loads(plan.stdout)
    assert out["plan"]["status"] != "ok" and out["plan"]["reason"]


def test_plan_bad_input(case):
    tmp = case["tmp"]
    (tmp / "bad.json").write_text("{not json")
    r = ctbot("plan", "--registration", "bad.json", "--entry", 0, 0, 0, "--target", 0, 0, 50, cwd=tmp)
    assert r.returncode == 2 and "error" in r.stderr and "Traceback" not in r.stderr
