"""``ctbot control``: find the needle in a control scan and report its error to the plan.

::

    ctbot control IMAGE [IMAGE ...] --plan PLAN.json [--json] [--threshold HU] [--roi-mm MM]

PLAN.json is the output of ``ctbot plan --json`` (or its ``plan.json``). The images are
one slice or a series. ``--json`` prints one JSON object: ``status`` (``ok`` |
``not_found``), ``kind`` (``line`` | ``series`` | ``spot``), ``total_mm``,
``lateral_mm``, ``depth_mm`` (signed, + = beyond the target), ``angle_deg``,
``needle`` (tip, axis) and ``predicted`` (the plan's predicted error). Exit status: 0
when the needle was found, 1 when not, 2 usage error.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from ctbot.errors import InputError

log = logging.getLogger(__name__)

_HELP = "find the needle in a control scan and report its error to the planned trajectory"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("control", help=_HELP, description=_HELP,
                              formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("images", nargs="+", metavar="IMAGE", help="control-scan DICOM file(s)")
    p.add_argument("--plan", required=True, metavar="PLAN.json", help="output of `ctbot plan --json`")
    p.add_argument("--threshold", type=float, default=1500.0, help="metal threshold, HU")
    p.add_argument("--roi-mm", type=float, default=10.0, help="search radius around the planned line, mm")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=run)


def run(args) -> int:
    from ctbot.imaging.dicom import read_slices
    from ctbot.planning.needle import NeedleNotFound, control_report, detect_needle

    try:
        d = json.loads(Path(args.plan).read_text(encoding="utf-8"))
        plan = d.get("plan", d)
        entry, target = plan["entry_patient"], plan["target_patient"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, AttributeError) as e:
        raise InputError(f"{args.plan}: not a `ctbot plan --json` result: {e}") from None
    slices = [s for path in args.images for s in read_slices(path, require_hu=True)]
    try:
        obs = detect_needle(slices, entry, target, roi_mm=args.roi_mm, threshold_hu=args.threshold)
    except NeedleNotFound as e:
        out = {"status": "not_found", "reason": str(e)}
        code = 1
    else:
        out = control_report(obs, entry, target).to_dict()
        out["predicted"] = plan.get("predicted_error")
        code = 0
    out["inputs"] = list(args.images)
    if args.json:
        print(json.dumps(out))
    elif code == 0:
        r = lambda x: "n/a" if x is None else f"{x:.2f}"  # noqa: E731
        print(f"needle ({out['kind']}): total {r(out['total_mm'])} mm, lateral {r(out['lateral_mm'])} mm, "
              f"depth {r(out['depth_mm'])} mm, angle {r(out['angle_deg'])} deg")
    else:
        print(f"needle not found: {out['reason']}")
    return code
