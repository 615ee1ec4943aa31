"""``ctbot simulate``: render simulated CT slices of a fiducial as DICOM + truth sidecar.

::

    ctbot simulate OUT.dcm [--fiducial DESIGN.json] [--seed N] [--pose POSE.json]
                   [--spacing ROW COL] [--thickness T] [--tilt DEG] [--noise HU]
                   [--blobs N] [--needles N] [--regions N] [--size ROWS COLS]
                   [--series N --slice-spacing MM]        (OUT is then a directory)

Prints the path(s) written on stdout, one per line, and a one-line summary on stderr.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ctbot.errors import InputError
from ctbot.transforms import read_pose_json

_HELP = "render a simulated CT slice (or series) of a fiducial as DICOM with a JSON truth sidecar"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help=_HELP, description=_HELP + ". Truth goes to <file>.json beside each DICOM file.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("out", metavar="OUT", help="output DICOM file (with --series: output directory)")
    p.add_argument("--fiducial", metavar="DESIGN", default=None,
                   help="design JSON file or built-in name (default: built-in ctbot-facecube)")
    p.add_argument("--seed", type=int, default=0, help="random seed (pose, clutter, noise, UIDs)")
    p.add_argument("--pose", metavar="POSE.json", default=None,
                   help="JSON file with patient_T_fid (a 4x4 list, or an object with key 'patient_T_fid'); "
                        "default: a random pose that cuts every rod")
    p.add_argument("--spacing", nargs=2, type=float, metavar=("ROW", "COL"), default=(0.5, 0.5),
                   help="pixel spacing, mm (DICOM order: row spacing, column spacing)")
    p.add_argument("--size", nargs=2, type=int, metavar=("ROWS", "COLS"), default=(512, 512), help="image size, pixels")
    p.add_argument("--thickness", type=float, default=1.0, help="slice thickness, mm")
    p.add_argument("--tilt", type=float, default=0.0, help="gantry tilt, degrees")
    p.add_argument("--slice-z", type=float, default=0.0, help="table position (patient z) of the (central) slice, mm")
    p.add_argument("--noise", type=float, default=15.0, help="noise standard deviation, HU")
    p.add_argument("--blur", type=float, default=0.7, help="PSF FWHM, mm")
    p.add_argument("--blobs", type=int, default=0, help="small bright blobs (half rod-sized)")
    p.add_argument("--needles", type=int, default=0, help="needle-like metal objects")
    p.add_argument("--regions", type=int, default=0, help="large bright regions (bone, contrast)")
    p.add_argument("--missing", nargs="+", default=(), metavar="ROD", help="rod ids to leave out")
    p.add_argument("--no-body", action="store_true", help="no patient body (air around the fiducial)")
    p.add_argument("--no-streaks", action="store_true", help="no metal streak artefacts")
    p.add_argument("--series", type=int, default=None, metavar="N", help="write N consecutive slices to directory OUT")
    p.add_argument("--slice-spacing", type=float, default=None, metavar="MM",
                   help="table increment between slices of --series, mm (default: the thickness)")
    p.add_argument("--no-sidecar", action="store_true", help="do not write the <file>.json truth sidecars")
    p.set_defaults(func=run)


def run(args) -> int:
    import numpy as np

    from ctbot.fiducial import load_design
    from ctbot.imaging.dicom_write import write_dicom, write_series
    from ctbot.imaging.simulate import simulate_series, simulate_slice

    design = load_design(args.fiducial)
    pose = None if args.pose is None else read_pose_json(args.pose)
    if args.seed < 0:
        raise InputError(f"--seed must be >= 0, got {args.seed}")
    if args.series is None and args.slice_spacing is not None:
        raise InputError("--slice-spacing needs --series N")
    common = dict(seed=args.seed, shape=tuple(args.size), pixel_spacing=tuple(args.spacing),
                  slice_thickness=args.thickness, slice_z=args.slice_z, gantry_tilt_deg=args.tilt,
                  noise_hu=args.noise, blur_mm=args.blur, n_blobs=args.blobs, n_needles=args.needles,
                  n_regions=args.regions, missing_rods=tuple(args.missing), body=not args.no_body,
                  streaks=not args.no_streaks)
    if pose is not None:
        pose = np.asarray(pose, dtype=object)
        try:
            pose = pose.astype(float)
        except (TypeError, ValueError):
            raise InputError(f"{args.pose}: patient_T_fid must be a 4x4 matrix of numbers") from None
    out = Path(args.out)
    if args.series is None:
        if out.is_dir():
            raise InputError(f"{out} is a directory; give a file name (or use --series N for a directory)")
        if not out.parent.exists():
            raise InputError(f"directory {out.parent} does not exist")
        ct, truth = simulate_slice(design, pose, **common)
        paths = [write_dicom(ct, out, truth=truth, sidecar=not args.no_sidecar)]
        n_spots = str(len(truth.spots))
        n_out = str(len(truth.outliers))
    else:
        if args.series < 1:
            raise InputError(f"--series must be >= 1, got {args.series}")
        if out.exists() and not out.is_dir():
            raise InputError(f"{out} exists and is not a directory (--series writes a directory)")
        spacing = args.thickness if args.slice_spacing is None else args.slice_spacing
        vol = simulate_series(design, pose, n_slices=args.series, spacing_mm=spacing, **common)
        paths = write_series(vol, out, sidecar=not args.no_sidecar)
        n_spots = "/".join(str(len(t.spots)) for _, t in vol) if len(vol) <= 12 else f"{sum(len(t.spots) for _, t in vol)} total"
        n_out = "/".join(str(len(t.outliers)) for _, t in vol) if len(vol) <= 12 else f"{sum(len(t.outliers) for _, t in vol)} total"
    for p in paths:
        print(p)
    print(f"ctbot simulate: wrote {len(paths)} slice(s) of {design.name} (seed {args.seed}, "
          f"{args.size[0]}x{args.size[1]} px of {args.spacing[0]}x{args.spacing[1]} mm, {args.thickness} mm thick, "
          f"tilt {args.tilt} deg): rod spots {n_spots}, outliers {n_out}", file=sys.stderr)
    return 0
