"""Point-and-click benchmark: the CT-Bot paper's experiment (§4.3) repeated over seeded cases.

    .venv/bin/python benchmarks/bench_point_and_click.py            # 60 cases (about 20 s)
    .venv/bin/python benchmarks/bench_point_and_click.py --cases 20

Each case, with ctbot's real pipeline and the simulated robot's error model
(:class:`~ctbot.planning.uncertainty.RobotAccuracy`: 0.3 mm and 0.2° absolute, 0.3 mm
depth, 0.1 mm relative repeatability):

1. the demo's world (``ctbot.cli.demo.scene``): a registration slice simulated and
   registered (``register_slice``);
2. the robot places a needle on a planned trajectory — absolute positioning: its guide
   lands with the calibration error (constant for the case) and the needle at the
   planned depth give or take the driver's error;
3. a control slice along the needle; ctbot's needle detector finds the tip; the tip is
   "clicked" at that pixel, rounded as a mouse click is;
4. a target is clicked in the same image, 10-30 mm beside the tip and up to 10 mm along
   the needle (the paper's common move was [25, 3, -7] mm);
5. ``plan_displacement`` turns the clicks into a base-frame move with its predicted error
   (clicks, the tip's measurement, registration rotation, repeatability), as the server does;
6. the robot moves by it: the same constant calibration error, plus repeatability; the
   needle driver inserts to the new depth;
7. a second control slice; the tip detected; the error to the clicked target, measured,
   and against the simulator's truth.

Printed, in one run: the distribution of the final errors (true and measured) beside the
predicted 95 % bound and the paper's "< 1 mm", and the baseline — the same needle's first,
absolute placement error on its planned target.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ctbot.cli.demo import SCAN, needle_control_slice, scene  # noqa: E402
from ctbot.errors import CtbotError  # noqa: E402
from ctbot.imaging.simulate import simulate_slice  # noqa: E402
from ctbot.planning.needle import NeedleNotFound, detect_needle  # noqa: E402
from ctbot.planning.displacement import plan_displacement  # noqa: E402
from ctbot.planning.trajectory import plan_trajectory  # noqa: E402
from ctbot.planning.uncertainty import RobotAccuracy  # noqa: E402
from ctbot.registration.api import register_slice  # noqa: E402
from ctbot.robot import builtin_geometry  # noqa: E402
from ctbot.transforms import invert  # noqa: E402
from ctbot.workflow.navigator import CLICK_SIGMA_MM  # noqa: E402


def _rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def run_case(seed: int, acc: RobotAccuracy) -> dict:
    rng = np.random.default_rng(1000 + seed)
    geom = builtin_geometry()
    sc = scene(seed)
    design, P_F = sc["design"], sc["patient_T_fid"]
    # 1. registration
    ct, _ = simulate_slice(design, P_F, patient_T_slice=sc["patient_T_slice"], seed=seed, supersample=3, **SCAN)
    reg = register_slice(ct, design)
    if not reg.ok:
        return {"seed": seed, "outcome": "registration failed", "reason": reg.reason}
    P_F_est, cov = reg.patient_T_fid, reg.pose_cov_patient
    B_F = design.base_T_fid
    P_B_true, P_B_est = P_F @ invert(B_F), P_F_est @ invert(B_F)
    # 2. the first, absolute placement; the robot's calibration error is constant for the case
    plan = plan_trajectory(sc["entry"], sc["target"], P_F_est, cov, base_T_fid=B_F, geometry=geom, accuracy=acc)
    if not plan:
        return {"seed": seed, "outcome": "first plan unreachable", "reason": plan.reason}
    E = np.eye(4)
    E[:3, :3] = _rot(rng.normal(size=3), math.radians(acc.angle_sigma_deg) * abs(rng.normal()) * math.sqrt(2))
    E[:3, 3] = rng.normal(scale=acc.position_sigma_mm, size=3)

    def true_needle(base_T_guide, depth):  # the guide as it truly lands, the needle at ``depth``
        G = P_B_true @ E @ base_T_guide
        return G[:3, 3], G[:3, 3] + depth * G[:3, 2]

    depth0 = plan.depth_mm + rng.normal(scale=acc.depth_sigma_mm)
    exit0, tip0 = true_needle(plan.base_T_guide, depth0)
    first_err = float(np.linalg.norm(tip0 - sc["target"]))
    # 3. control slice along the needle; the tip detected and clicked at its (rounded) pixel
    ct1, _ = needle_control_slice(design, P_F, exit0, tip0, seed + 500)
    try:
        obs = detect_needle([ct1], plan.entry_patient, plan.target_patient)
    except NeedleNotFound as e:
        return {"seed": seed, "outcome": "needle not found", "reason": str(e)}
    if obs.tip_patient is None:
        return {"seed": seed, "outcome": "tip not in the slice"}
    rc_tip = np.round(ct1.slice_to_rc(ct1.patient_to_slice(obs.tip_patient[None])[:, :2])[0])
    tip_click = ct1.rc_to_patient(rc_tip[None])[0]
    # 4. the target clicked beside it, in the same image
    T = ct1.patient_T_slice
    axis = obs.axis_patient / np.linalg.norm(obs.axis_patient)
    lat = np.cross(T[:3, 2], axis)
    lat /= np.linalg.norm(lat)
    move = rng.choice([-1, 1]) * rng.uniform(10, 30) * lat + rng.uniform(-10, 10) * axis
    drc = np.array([move @ T[:3, 1] / ct1.pixel_spacing[0], move @ T[:3, 0] / ct1.pixel_spacing[1]])
    rc_target = np.round(rc_tip + drc)
    if not (np.all(rc_target >= 0) and np.all(rc_target < np.array(ct1.shape))):
        return {"seed": seed, "outcome": "target outside the image"}
    target_click = ct1.rc_to_patient(rc_target[None])[0]
    # 5. the displacement, as the server plans it (the robot reports its commanded pose)
    G_rep = P_B_est @ plan.base_T_guide
    tip_sigma = math.sqrt(float(np.trace(obs.tip_cov_patient))) if np.all(np.isfinite(obs.tip_cov_patient)) else 0.0
    cov_t = CLICK_SIGMA_MM**2 * np.eye(3)
    d = plan_displacement(tip_click, target_click, P_F_est, cov, base_T_fid=B_F, patient_T_guide_now=G_rep,
                          depth_now_mm=plan.depth_mm, geometry=geom, accuracy=acc,
                          cov_tip_patient=cov_t + tip_sigma**2 / 3 * np.eye(3), cov_target_patient=cov_t)
    if d["status"] != "ok":
        return {"seed": seed, "outcome": "displacement unreachable", "reason": d["reason"]}
    # 6. the robot moves: the same calibration error, plus repeatability; the driver inserts the new depth
    B_G1 = np.asarray(d["base_T_guide"], float).copy()
    B_G1[:3, 3] += rng.normal(scale=acc.relative_sigma_mm, size=3)
    depth1 = d["insertion_depth_mm"] + (depth0 - plan.depth_mm) + rng.normal(scale=acc.relative_sigma_mm)
    exit1, tip1 = true_needle(B_G1, depth1)
    # 7. the second control slice
    ct2, _ = needle_control_slice(design, P_F, exit1, tip1, seed + 1500)
    try:
        obs2 = detect_needle([ct2], d["control_entry_patient"] if "control_entry_patient" in d else
                             target_click - 50 * axis, target_click)
    except NeedleNotFound as e:
        return {"seed": seed, "outcome": "needle not found after the move", "reason": str(e)}
    true_err = float(np.linalg.norm(tip1 - target_click))
    meas_err = None if obs2.tip_patient is None else float(np.linalg.norm(obs2.tip_patient - target_click))
    return {"seed": seed, "outcome": "ok", "distance_mm": d["displacement"]["distance_mm"],
            "predicted_rms_mm": d["predicted_error"]["rms_mm"], "predicted_bound_mm": d["predicted_error"]["bound_mm"],
            "true_error_mm": true_err, "measured_error_mm": meas_err, "first_placement_error_mm": first_err,
            "tip_click_error_mm": float(np.linalg.norm(tip_click - tip0))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=60)
    args = ap.parse_args(argv)
    acc = RobotAccuracy()
    rows, t0 = [], time.perf_counter()
    for seed in range(args.cases):
        try:
            rows.append(run_case(seed, acc))
        except (CtbotError, RuntimeError) as e:
            rows.append({"seed": seed, "outcome": "error", "reason": str(e)})
    ok = [r for r in rows if r["outcome"] == "ok"]
    print(f"point-and-click, {args.cases} seeded cases ({time.perf_counter() - t0:.0f} s); robot error model: "
          f"{acc.position_sigma_mm} mm / {acc.angle_sigma_deg} deg absolute, {acc.depth_sigma_mm} mm depth, "
          f"{acc.relative_sigma_mm} mm relative")
    other = {}
    for r in rows:
        if r["outcome"] != "ok":
            other[r["outcome"]] = other.get(r["outcome"], 0) + 1
    print(f"  completed: {len(ok)}" + "".join(f"; {k}: {v}" for k, v in sorted(other.items())))
    if not ok:
        return 1
    t = np.array([r["true_error_mm"] for r in ok])
    m = np.array([r["measured_error_mm"] for r in ok if r["measured_error_mm"] is not None])
    b = np.array([r["predicted_bound_mm"] for r in ok])
    f = np.array([r["first_placement_error_mm"] for r in ok])
    c = np.array([r["tip_click_error_mm"] for r in ok])
    dist = np.array([r["distance_mm"] for r in ok])
    q = lambda a: f"median {np.median(a):.2f}, 95 % {np.percentile(a, 95):.2f}, max {a.max():.2f} mm"  # noqa: E731
    print(f"  displacement: {q(dist)}")
    print(f"  final tip error to the clicked target, truth:        {q(t)}")
    print(f"  final tip error to the clicked target, control scan: {q(m)}")
    print(f"  predicted 95 % bound:                                 {q(b)}; truth inside it: "
          f"{100 * np.mean(t <= b):.0f} %")
    print(f"  under the paper's 1 mm: truth {100 * np.mean(t < 1.0):.0f} %, measured {100 * np.mean(m < 1.0):.0f} %")
    print(f"  where the error comes from: the tip click is {q(c)} from the true tip")
    print(f"  baseline, the first (absolute) placement on its planned target: {q(f)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
