"""``ctbot register``: the fiducial's pose from single slices (CONVENTIONS.md).

::

    ctbot register IMAGE [IMAGE ...] [--fiducial DESIGN_OR_SET.json] [--json] [options]
    ctbot register --spots SPOTS.json [SPOTS.json ...] [--fiducial DESIGN.json] [--json]
    ctbot register --joint IMAGE... [--spots SPOTS.json...] [--fiducial DESIGN_OR_SET] [--json]

Each input (a DICOM file — every frame of a multi-frame file —, an NRRD volume —
every slice along its third axis, or those of ``--slice-index`` —, or a SPOTS.json)
is registered on its own, in order. ``--json`` prints one JSON object per input on
stdout (JSON Lines); without it a one-line summary per input. Logs go to stderr.

Exit status: 0 when every input is ``ok``; 1 when any is ``failed`` or ``ambiguous``
(an unreadable image is a ``failed`` input); 2 for a usage error or an unreadable
design file.

``--joint`` registers every input together (:mod:`ctbot.registration.joint`) and
prints one result; a fiducial set file as ``--fiducial`` gives ``patient_T_base``,
with or without ``--joint``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import time

from ctbot.errors import CtbotError, InputError
from ctbot.transforms import read_pose_json

log = logging.getLogger(__name__)

_HELP = "compute the fiducial's pose from single CT slices (or spot files)"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "register", help=_HELP, description=_HELP + ". Prints one result per input (JSON Lines with --json).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("images", nargs="*", metavar="IMAGE", help="DICOM file(s) (or .nrrd volumes)")
    p.add_argument("--spots", nargs="+", default=[], metavar="SPOTS.json", help="spot file(s) instead of images")
    p.add_argument("--allow-lossy", action="store_true",
                   help="register lossy-compressed images too (their grey values are not exact: rod centres "
                        "cannot be trusted to sub-pixel accuracy; refused by default)")
    p.add_argument("--missing-ok", action="store_true",
                   help="spots files: a rod may have no spot (ultrasound dropout, another detector's misses); "
                        "by default a pose that puts a rod across the spots' area with no spot there is refused")
    p.add_argument("--fiducial", metavar="DESIGN", default=None,
                   help="design JSON file, built-in name, or fiducial set file (several fiducials on one base: "
                        "the pose is patient_T_base) (default: built-in ctbot-facecube)")
    p.add_argument("--joint", action="store_true",
                   help="register all inputs together: one pose from every spot of every slice (and of every "
                        "fiducial of a set), one JSON line; slices that disagree are left out and listed")
    p.add_argument("--json", action="store_true", help="one JSON object per input on stdout (JSON Lines)")
    g = p.add_argument_group("detection")
    g.add_argument("--threshold", type=float, default=None,
                   help="spot threshold (pixel value); default +2000 HU for CT, required for MR/non-HU images")
    g.add_argument("--percentile", type=float, default=None, help="threshold at this image percentile instead")
    g.add_argument("--slice-index", type=int, nargs="+", default=None, metavar="K",
                   help="for NRRD volumes: register only these slices (0-based, third axis)")
    g = p.add_argument_group("quality gate")
    g.add_argument("--min-rods", type=int, default=None,
                   help="rods that must be matched (default 5 for designs with >= 6 rods, else 4)")
    g.add_argument("--max-rms-mm", type=float, default=0.5, help="largest RMS residual, mm")
    g.add_argument("--max-rms-px", type=float, default=1.5, help="largest RMS residual, px")
    g.add_argument("--max-tre-mm", type=float, default=1.5,
                   help="largest predicted RMS error of a target --tre-distance-mm from the fiducial")
    g.add_argument("--max-tre99-mm", type=float, default=2.0,
                   help="largest 99 %% bound of the error of a target --tre-distance-mm from the fiducial")
    g.add_argument("--tre-distance-mm", type=float, default=80.0, help="distance of the reference target, mm")
    g.add_argument("--sigma-px", type=float, default=None,
                   help="centroid noise, px (default: the detector's estimate; for a spots file, spots without their own \"sigma_px\" get this, else 0.15)")
    g.add_argument("--gate-sigma", type=float, default=4.0, help="match gate, in standard deviations")
    g = p.add_argument_group("prior (to resolve symmetric designs)")
    g.add_argument("--prior-z", nargs="+", default=None, metavar="V",
                   help="expected direction of the fiducial's +z axis in the patient frame: X Y Z, or 'normal' "
                        "(the slice normal)")
    g.add_argument("--prior-z-angle", type=float, default=90.0, help="largest angle from --prior-z, degrees")
    g.add_argument("--prior-pose", metavar="POSE.json", default=None,
                   help="approximate patient_T_fid (a 4x4 list, or an object with key 'patient_T_fid')")
    g.add_argument("--prior-tol-mm", type=float, default=20.0, help="tolerance on the --prior-pose position, mm")
    g.add_argument("--prior-tol-deg", type=float, default=20.0, help="tolerance on the --prior-pose rotation, deg")
    p.set_defaults(func=run)


def _prior_z(values):
    if values is None:
        return None
    if len(values) == 1 and values[0].lower() == "normal":
        return "normal"
    try:
        v = [float(x) for x in values]
    except ValueError:
        v = []
    if len(v) != 3:
        raise InputError(f"--prior-z takes 3 numbers X Y Z or the word 'normal', got {' '.join(values)}")
    return v


def _failed(name: str, reason: str, read_ms: float = 0.0):
    from ctbot.registration.result import FAILED, RegistrationResult

    r = RegistrationResult(FAILED, reason=reason, input=name)
    r.timing_ms = {"read": read_ms, "detect": 0.0, "match": 0.0, "refine": 0.0, "total": read_ms}
    return r


def _summary(r) -> str:
    t = r.timing_ms.get("total", float("nan"))
    if r.status == "ok":
        return (f"{r.input}: ok - {r.n_rods} rods matched, RMS residual {r.rms_mm:.3f} mm ({r.rms_px:.2f} px), "
                f"predicted error {r.predicted_tre_mm:.2f} mm at {r.gate.tre_distance_mm:.0f} mm, "
                f"{len(r.unmatched_rc)} other spot(s), {t:.1f} ms")
    return f"{r.input}: {r.status.upper()} - {r.reason} ({t:.1f} ms)"


def _iter_inputs(args, design, kw):
    """Yield one RegistrationResult per input (frame), in order."""
    from ctbot.registration.api import load_spots_json, merge_spot_sigma, register_slice, register_spots

    for path in args.spots:
        t0 = time.perf_counter()
        try:
            s = load_spots_json(path)
        except InputError as e:
            yield _failed(path, f"cannot read the spots file: {e}", (time.perf_counter() - t0) * 1e3)
            continue
        read_ms = (time.perf_counter() - t0) * 1e3
        sig = merge_spot_sigma(s["sigma_px"], kw["sigma_px"])  # a spot's own sigma wins over --sigma-px
        k2 = {k: v for k, v in kw.items() if k not in ("sigma_px", "threshold", "percentile")}
        k2["check_unseen"] = not args.missing_ok
        yield register_spots(s["rc_img"], s["pixel_spacing"], design, patient_T_slice=s["patient_T_slice"],
                             sigma_px=sig, input_name=path, timing_ms={"read": read_ms}, **k2)
    for path in args.images:
        t0 = time.perf_counter()
        try:
            if path.lower().endswith((".nrrd", ".nhdr")):
                from ctbot.imaging.nrrd import read_nrrd_slices

                slices = read_nrrd_slices(path)
                idx = args.slice_index if args.slice_index is not None else range(len(slices))
                bad = [k for k in idx if not 0 <= k < len(slices)]
                if bad:
                    raise InputError(f"--slice-index {bad} out of range: the volume has {len(slices)} slices")
                named = [(f"{path}#{k}", slices[k]) for k in idx]
            else:
                from ctbot.imaging.dicom import read_slices

                slices = read_slices(path, allow_lossy=args.allow_lossy)
                named = [(path if len(slices) == 1 else f"{path}#{k}", s) for k, s in enumerate(slices)]
        except CtbotError as e:
            yield _failed(path, f"cannot read the image: {e}", (time.perf_counter() - t0) * 1e3)
            continue
        read_ms = (time.perf_counter() - t0) * 1e3 / max(len(named), 1)
        for name, s in named:
            try:
                yield register_slice(s, design, input_name=name, timing_ms={"read": read_ms}, **kw)
            except InputError as e:  # e.g. a non-HU image without --threshold
                yield _failed(name, str(e), read_ms)


def _joint_kw(kw: dict) -> dict:
    return {k: v for k, v in kw.items() if k not in ("sigma_px", "threshold", "percentile")}


def _run_joint(args, fiducial, kw):
    """All inputs as one joint registration (``--joint``)."""
    from ctbot.registration.joint import JointResult, register_joint, views_from_files
    from ctbot.registration.result import FAILED

    views, unreadable, timing = views_from_files(args.images, fiducial, spots=args.spots, threshold=kw["threshold"],
                                                 percentile=kw["percentile"], sigma_px=kw["sigma_px"],
                                                 allow_lossy=args.allow_lossy, missing_ok=args.missing_ok)
    names = [v.name for v in views]
    if not views:
        r = JointResult(FAILED, reason="No input could be read: " + "; ".join(f"{b['input']}: {b['reason']}"
                                                                             for b in unreadable),
                        inputs=[b["input"] for b in unreadable], slices_rejected=unreadable, gate=kw["gate"])
        r.timing_ms = {"read": timing["read"], "detect": 0.0, "match": 0.0, "refine": 0.0, "total": timing["read"]}
        return r
    r = register_joint(views, fiducial, timing_ms=timing, **_joint_kw(kw))
    if unreadable:
        r.inputs = names + [b["input"] for b in unreadable]
        r.slices_rejected = r.slices_rejected + unreadable
    return r


def _joint_summary(r) -> str:
    t = r.timing_ms.get("total", float("nan"))
    used = f"{len(r.slices_used)} of {len(r.inputs)} slices used"
    if r.status == "ok":
        pose = "patient_T_base" if r.is_set else "patient_T_fid"
        return (f"joint ({used}): ok - {pose} from {r.n_rods} rod spots, RMS residual {r.rms_mm:.3f} mm, predicted "
                f"error {r.predicted_tre_mm:.2f} mm at {r.gate.tre_distance_mm:.0f} mm, {t:.1f} ms"
                + "".join(f"\n  left out {x['input']}: {x['reason']}" for x in r.slices_rejected))
    return f"joint ({used}): {r.status.upper()} - {r.reason} ({t:.1f} ms)"


def _iter_set_inputs(args, fset, kw):
    """Each input (frame) registered on its own against a fiducial set: ``patient_T_base``."""
    from ctbot.registration.joint import register_joint, views_from_files

    for path in list(args.spots) + list(args.images):
        is_spots = path in args.spots
        views, unreadable, timing = views_from_files([] if is_spots else [path], fset, spots=[path] if is_spots else [],
                                                     threshold=kw["threshold"], percentile=kw["percentile"],
                                                     sigma_px=kw["sigma_px"], allow_lossy=args.allow_lossy,
                                                     missing_ok=args.missing_ok)
        for b in unreadable:
            yield _failed(b["input"], b["reason"], timing["read"])
        n = max(len(views), 1)
        for v in views:
            yield register_joint([v], fset, joint=False, timing_ms={"read": timing["read"] / n,
                                                                    "detect": timing["detect"] / n},
                                 **_joint_kw(kw))


def run(args) -> int:
    # one-shot: refinements on the numpy loop unless CTBOT_JIT asks otherwise (loading the
    # compiled code costs about 0.8 s, more than it saves on a few slices)
    from ctbot import _compiled

    prev = _compiled.use_compiled(None if os.environ.get("CTBOT_JIT") else False)
    try:
        return _run(args)
    finally:
        _compiled.use_compiled(prev)


def _run(args) -> int:
    from ctbot.fiducial.fiducial_set import FiducialSet, load_fiducial
    from ctbot.registration.result import QualityGate

    if not args.images and not args.spots:
        print("ctbot register: error: give IMAGE file(s) or --spots SPOTS.json", file=sys.stderr)
        return 2
    try:
        design = load_fiducial(args.fiducial)
        gate = QualityGate(min_rods=args.min_rods, max_rms_mm=args.max_rms_mm, max_rms_px=args.max_rms_px,
                           max_tre_mm=args.max_tre_mm, tre_distance_mm=args.tre_distance_mm,
                           max_tre99_mm=args.max_tre99_mm)
        prior_pose = read_pose_json(args.prior_pose) if args.prior_pose else None
        kw = dict(gate=gate, sigma_px=args.sigma_px, gate_sigma=args.gate_sigma, prior_z=_prior_z(args.prior_z),
                  prior_z_angle_deg=args.prior_z_angle, approx_patient_T_fid=prior_pose,
                  prior_tol_mm=args.prior_tol_mm, prior_tol_deg=args.prior_tol_deg,
                  threshold=args.threshold, percentile=args.percentile)
        if args.sigma_px is not None and not args.sigma_px > 0:
            raise InputError(f"--sigma-px must be positive, got {args.sigma_px}")
        if not args.gate_sigma > 0:
            raise InputError(f"--gate-sigma must be positive, got {args.gate_sigma}")
    except CtbotError as e:
        print(f"ctbot register: error: {e}", file=sys.stderr)
        return 2
    if args.joint:
        r = _run_joint(args, design, kw)
        print(json.dumps(r.to_dict()) if args.json else _joint_summary(r), flush=True)
        return 0 if r.status == "ok" else 1
    status = 0
    results = _iter_set_inputs(args, design, kw) if isinstance(design, FiducialSet) else _iter_inputs(args, design, kw)
    for r in results:
        if r.status != "ok":
            status = 1
        if args.json:
            print(json.dumps(r.to_dict()), flush=True)
        else:
            print(_summary(r), flush=True)
    return status
