"""``ctbot plan``: register, then plan a needle trajectory; files for 3D Slicer.

::

    ctbot plan IMAGE [IMAGE ...] --entry X Y Z --target X Y Z [--fiducial DESIGN] [--json]
               [--out-dir DIR] [--igtl HOST:PORT] [--robot-accuracy JSON]
    ctbot plan --registration REG.json --entry ... --target ...
    ctbot plan --registration REG.json --tip-rc ROW COL --target-rc ROW COL IMAGE [--from-plan PLAN.json]

The last form is the CT-Bot paper's point-and-click move: the needle's tip and the target
(pixels of IMAGE, a scan showing the needle, or ``--tip X Y Z``) give a displacement in the
robot's frame with its predicted error; with ``--from-plan`` (the ``ctbot plan --json`` of
the trajectory the robot executed: where the needle is) it is planned as a move the robot
can execute (reach, joints, insertion depth, skin limit), like a trajectory.

Entry and target are patient (LPS) mm, or pixels of the first image with
``--entry-rc ROW COL`` / ``--target-rc ROW COL``. The first IMAGE that registers ``ok``
is used (``--registration`` takes one line of ``ctbot register --json`` instead).
``--json`` prints one JSON object on stdout: ``input``, ``status`` (``ok`` |
``unreachable`` | ``failed``), ``reason``, ``registration`` (``patient_T_fid``,
``pose_covariance``, ``predicted_tre_mm``), ``plan`` (see docs/planning.md) and
``files``. ``--out-dir`` writes ``registration.tfm``, ``plan.mrk.json``,
``spots.mrk.json`` and ``plan.json``. Exit status: 0 ok, 1 unreachable or failed
registration, 2 usage error.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from ctbot.errors import CtbotError, InputError

log = logging.getLogger(__name__)

_HELP = "plan a needle trajectory (entry + target) on a registered slice; files for 3D Slicer"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("plan", help=_HELP, description=_HELP,
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("images", nargs="*", metavar="IMAGE", help="DICOM file(s) to register")
    p.add_argument("--registration", metavar="REG.json", help="a `ctbot register --json` result instead of images")
    p.add_argument("--fiducial", metavar="DESIGN", default=None, help="design JSON or built-in name")
    p.add_argument("--geometry", metavar="ROBOT.json", default=None, help="robot geometry (default built-in)")
    p.add_argument("--entry", type=float, nargs=3, metavar=("X", "Y", "Z"), help="skin entry point, patient mm")
    p.add_argument("--target", type=float, nargs=3, metavar=("X", "Y", "Z"), help="target, patient mm")
    p.add_argument("--entry-rc", type=float, nargs=2, metavar=("ROW", "COL"), help="entry as a pixel of the first image")
    p.add_argument("--target-rc", type=float, nargs=2, metavar=("ROW", "COL"), help="target as a pixel of the first image")
    p.add_argument("--tip", type=float, nargs=3, metavar=("X", "Y", "Z"),
                   help="point-and-click: the needle's tip, patient mm (instead of --entry)")
    p.add_argument("--tip-rc", type=float, nargs=2, metavar=("ROW", "COL"),
                   help="point-and-click: the needle's tip as a pixel of the first image")
    p.add_argument("--from-plan", metavar="PLAN.json", default=None,
                   help="point-and-click: the executed plan (`ctbot plan --json`): where the robot holds the needle")
    p.add_argument("--click-sigma-px", type=float, default=0.5, help="point-and-click: 1 sigma of a click, px")
    p.add_argument("--robot-accuracy", metavar="JSON", default=None,
                   help='robot error terms, e.g. \'{"position_sigma_mm": 0.3, "angle_sigma_deg": 0.2}\'')
    p.add_argument("--out-dir", metavar="DIR", default=None, help="write .tfm, .mrk.json and plan.json here")
    p.add_argument("--igtl", metavar="HOST:PORT", default=None, help="also send TRANSFORM/POINT messages here")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run)


def _registration_from_json(path):
    import numpy as np

    try:
        text = Path(path).read_text(encoding="utf-8").strip().splitlines()[0]
        d = json.loads(text)
    except (OSError, IndexError, json.JSONDecodeError) as e:
        raise InputError(f"{path}: not a `ctbot register --json` result: {e}") from None
    if d.get("status") != "ok" or d.get("patient_T_fid") is None or d.get("pose_covariance") is None:
        raise InputError(f"{path}: the registration is not ok or has no pose_covariance (status {d.get('status')!r})")
    C = np.asarray(d["pose_covariance"], float)
    if C.shape == (6, 6) and np.all(np.isfinite(C)):
        # the JSON rounds to 4 significant digits: project back onto the PSD cone
        w, V = np.linalg.eigh((C + C.T) / 2)
        C = (V * np.maximum(w, 0.0)) @ V.T
    return np.asarray(d["patient_T_fid"], float), C, d, None


def run(args) -> int:
    import numpy as np

    from ctbot.fiducial import load_design
    from ctbot.net import slicer_igtl
    from ctbot.planning import slicer
    from ctbot.planning.trajectory import plan_trajectory
    from ctbot.planning.uncertainty import RobotAccuracy
    from ctbot.robot import load_geometry

    design = load_design(args.fiducial)
    geometry = load_geometry(args.geometry)
    acc = RobotAccuracy.from_dict(json.loads(args.robot_accuracy)) if args.robot_accuracy else RobotAccuracy()
    displacement = args.tip is not None or args.tip_rc is not None
    if displacement and (args.entry is not None or args.entry_rc is not None):
        raise InputError("give --entry (a trajectory) or --tip (a point-and-click move), not both")
    if not displacement or not (args.images or args.registration):
        if bool(args.images) == bool(args.registration):
            raise InputError("give IMAGE(s) or --registration REG.json (one of them)")
    first = None
    if displacement and args.registration and args.images:  # the images are the ones clicked on
        from ctbot.imaging.dicom import read_slices

        first = read_slices(args.images[0])[0]
        args = argparse.Namespace(**{**vars(args), "images": []})
    out = {"input": args.registration or None, "status": "failed", "reason": None}
    if args.registration:
        P_F, cov, reg_d, res = _registration_from_json(args.registration)
    else:
        from ctbot.imaging.dicom import read_slices
        from ctbot.registration.api import register_slice

        res = None
        for path in args.images:
            for s in read_slices(path):
                first = first or s
                r = register_slice(s, design)
                if r.ok:
                    res, out["input"] = r, path
                    break
                log.warning("%s: registration %s: %s", path, r.status, r.reason)
            if res is not None:
                break
        if res is None:
            out.update(input=args.images[0], reason="no image registered ok")
            return _emit(args, out, 1)
        P_F, cov, reg_d = res.patient_T_fid, res.pose_cov_patient, res.to_dict()
    out["registration"] = {k: reg_d.get(k) for k in ("patient_T_fid", "pose_covariance", "predicted_tre_mm",
                                                     "rms_residual_mm", "n_rods")}

    def point(xyz, rc, name):
        if (xyz is None) == (rc is None):
            raise InputError(f"give --{name} X Y Z or --{name}-rc ROW COL (one of them)")
        if rc is not None:
            if first is None:
                raise InputError(f"--{name}-rc needs an IMAGE (pixels of the first image)")
            return first.rc_to_patient(np.asarray(rc, float)[None])[0]
        return np.asarray(xyz, float)

    if displacement:
        return _displacement(args, out, first, point, P_F, cov, design, geometry, acc)
    E = point(args.entry, args.entry_rc, "entry")
    X = point(args.target, args.target_rc, "target")
    plan = plan_trajectory(E, X, P_F, cov, base_T_fid=design.base_T_fid, geometry=geometry, accuracy=acc)
    out.update(status="ok" if plan else "unreachable", reason=plan.reason, plan=plan.to_dict(),
               robot_accuracy=acc.to_dict(), files={})
    if args.out_dir:
        d = Path(args.out_dir)
        d.mkdir(parents=True, exist_ok=True)
        slicer.write_itk_transform(d / "registration.tfm", P_F)
        slicer.write_markups(d / "plan.mrk.json", slicer.plan_markups(plan))
        files = {"transform": str(d / "registration.tfm"), "plan_markups": str(d / "plan.mrk.json")}
        if res is not None and res.matches and first is not None:
            rc = np.array([[m["row"], m["col"]] for m in res.matches], float)
            slicer.write_markups(d / "spots.mrk.json", slicer.spots_markups(first.rc_to_patient(rc),
                                                                            [str(m["rod"]) for m in res.matches]))
            files["spots_markups"] = str(d / "spots.mrk.json")
        files["plan"] = str(d / "plan.json")
        out["files"] = files
        (d / "plan.json").write_text(json.dumps(out, indent=2), encoding="utf-8")
    if args.igtl:
        host, _, port = args.igtl.rpartition(":")
        if not host or not port.isdigit():
            raise InputError(f"--igtl must be HOST:PORT, got {args.igtl!r}")
        try:
            slicer_igtl.send_igtl(host, int(port), slicer_igtl.igtl_messages_for_plan(P_F, plan))
        except CtbotError as e:
            log.error("%s", e)
            out["igtl_error"] = str(e)
    return _emit(args, out, 0 if plan else 1)


def _displacement(args, out, first, point, P_F, cov, design, geometry, acc) -> int:
    """``ctbot plan --tip ... --target ...``: the point-and-click move."""
    import numpy as np

    from ctbot.planning.displacement import plan_displacement, relative_displacement

    a = point(args.tip, args.tip_rc, "tip")
    b = point(args.target, args.target_rc, "target")
    if not (np.isfinite(args.click_sigma_px) and args.click_sigma_px >= 0):
        raise InputError(f"--click-sigma-px must be a number >= 0, got {args.click_sigma_px}")
    cov_click = None
    if first is not None:
        px = float(min(first.pixel_spacing))
        cov_click = (args.click_sigma_px * px) ** 2 * np.eye(3)
    if args.from_plan:
        try:
            prev = json.loads(Path(args.from_plan).read_text(encoding="utf-8"))
            prev = prev.get("plan", prev)
            G, depth = np.asarray(prev["patient_T_guide"], float), float(prev["insertion_depth_mm"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise InputError(f"{args.from_plan}: not a `ctbot plan --json` result with a plan: {e}") from None
        plan = plan_displacement(a, b, P_F, cov, base_T_fid=design.base_T_fid, patient_T_guide_now=G,
                                 depth_now_mm=depth, geometry=geometry, cov_tip_patient=cov_click,
                                 cov_target_patient=cov_click, accuracy=acc)
        out.update(status=plan["status"], reason=plan["reason"], plan=plan, robot_accuracy=acc.to_dict())
        return _emit(args, out, 0 if plan["status"] == "ok" else 1)
    d = relative_displacement(a, b, P_F, cov, base_T_fid=design.base_T_fid, cov_tip_patient=cov_click,
                              cov_target_patient=cov_click, accuracy=acc)
    out.update(status="ok", reason="the robot's current pose was not given (--from-plan): the move's reach is not "
               "checked", plan={"kind": "displacement", "status": "ok", "displacement": d.to_dict(),
                                "predicted_error": {"kind": "relative", "rms_mm": round(d.rms_mm, 4),
                                                    "bound_mm": round(d.bound_mm, 4), "bound_probability": d.prob}},
               robot_accuracy=acc.to_dict())
    return _emit(args, out, 0)


def _emit(args, out, code) -> int:
    if args.json:
        print(json.dumps(out))
    else:
        p = out.get("plan") or {}
        err = (p.get("predicted_error") or {})
        if p.get("kind") == "displacement":
            dd = p["displacement"]
            print(f"{out['input']}: {out['status']}" + (f" ({out['reason']})" if out.get("reason") else "")
                  + f"; move {dd['distance_mm']:.1f} mm, robot frame {dd['delta_base_mm']} mm, predicted error "
                    f"{err.get('rms_mm')} mm RMS, {err.get('bound_mm')} mm at 95 %")
            return code
        print(f"{out['input']}: {out['status']}" + (f" ({out['reason']})" if out.get("reason") else "")
              + (f"; depth {p['insertion_depth_mm']:.1f} mm, predicted error {err.get('rms_mm')} mm RMS, "
                 f"{err.get('bound_mm')} mm at 95 %" if p and out["status"] == "ok" else ""))
    return code
