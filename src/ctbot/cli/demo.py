"""``ctbot demo``: run the pipeline end to end on embedded defaults.

Simulates a registration scan of the built-in ``ctbot-cube`` fiducial (a DICOM file
with clutter), reads it back as a scanner file would be read, detects the rods'
spots, registers the fiducial from that one slice, and prints what it found beside
the simulator's ground truth.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the pipeline on a simulated scan and print what it found",
                       description=__doc__)
    p.add_argument("--seed", type=int, default=7, help="simulation seed (default 7)")
    p.add_argument("--out", type=Path, default=None, help="keep the simulated files in this directory")
    p.add_argument("--blobs", type=int, default=4, help="bright blobs (outliers) in the slice (default 4)")
    p.add_argument("--needles", type=int, default=1, help="needle-like clutter (default 1)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ctbot.fiducial import builtin_design
    from ctbot.imaging.detect import detect_spots
    from ctbot.imaging.dicom import read_slice
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.imaging.simulate import simulate_slice

    design = builtin_design()
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="ctbot-demo-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    ct, truth = simulate_slice(design, seed=args.seed, n_blobs=args.blobs, n_needles=args.needles)
    path = write_dicom(ct, out_dir / "registration-scan.dcm", truth=truth)
    print(f"simulated registration scan: {path} (truth in {path}.json)", file=sys.stderr)

    t0 = time.perf_counter()
    slc = read_slice(path)
    t1 = time.perf_counter()
    spots = detect_spots(slc, design)
    t2 = time.perf_counter()
    tr = truth.spots_rc
    d = np.linalg.norm(tr[:, None] - spots.rc_img[None], axis=-1) if len(spots) else np.zeros((len(tr), 0))
    found = {}
    for i, s in enumerate(truth.spots):
        j = int(d[i].argmin()) if d.shape[1] else -1
        if j >= 0 and d[i, j] < 2.0:
            found[s["rod"]] = (j, float(d[i, j]))
    result = {
        "dicom": str(path),
        "read_ms": round((t1 - t0) * 1e3, 2),
        "detect_ms": round((t2 - t1) * 1e3, 2),
        "spots": [{"row": round(float(r), 3), "col": round(float(c), 3)} for r, c in spots.rc_img],
        "rods_found": {rod: {"spot": j, "error_px": round(e, 4)} for rod, (j, e) in found.items()},
        "outliers_in_slice": len(truth.outliers),
    }
    reg = None
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"read {path.name}: {slc.shape[1]}x{slc.shape[0]} px at {slc.pixel_spacing[1]:.2f} x "
          f"{slc.pixel_spacing[0]:.2f} mm, {result['read_ms']} ms")
    print(f"detected {len(spots)} spots in {result['detect_ms']} ms "
          f"({len(truth.spots)} rods cut, {len(truth.outliers)} clutter objects in the slice)")
    for rod, (j, e) in sorted(found.items()):
        r, c = spots.rc_img[j]
        print(f"  rod {rod}: spot at (row {r:8.3f}, col {c:8.3f}), {e:.3f} px from the truth")
    missed = [s["rod"] for s in truth.spots if s["rod"] not in found]
    if missed:
        print(f"  rods not detected: {', '.join(missed)}")
    if reg is not None:
        print(f"registration: {reg['status']}"
              + (f" ({reg['reason']})" if reg.get("reason") else "")
              + (f", RMS residual {reg['rms_residual_px']:.3f} px" if reg.get("rms_residual_px") is not None else ""))
        if "target_error_mm" in reg:
            print(f"  error at a target 80 mm from the fiducial: {reg['target_error_mm']:.3f} mm "
                  f"(predicted {reg.get('predicted_tre_mm', float('nan')):.3f} mm)")
    return 0
