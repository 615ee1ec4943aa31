"""``ctbot design check|study|optimize``: is a fiducial design fit, how does it fare, which is best.

::

    ctbot design check DESIGN.json [--json] [--sigma-px 0.05] [--pixel-mm 0.5] [--target-mm 80]
                                   [--max-tre-mm 1.5] [--heights 9] [--tilts 0 10 20 30]
                                   [--normal X Y Z]
    ctbot design study DESIGN --cases N --out DIR [--workers W | --scheduler tcp://HOST:PORT]
                                   [--seed S] [--chain fast|physics|both] [--chunk 8] [--json]
    ctbot design optimize --rods N --block X Y Z --out design.json [--budget 6000] [--restarts 4]
                                   [--seed S] [--start DESIGN] [--study-cases N] [--workers W] [--compare]

``check``: exit status 0 when the design passes, 1 when it fails (the reasons are printed).
``study``: 0 when the study ran (whatever its success rate). ``optimize``: 0 when the
winner passes ``design check``, 1 when no layout found does. All: 2 for a usage error, an
unreadable design file or a study directory of another study.
"""

from __future__ import annotations

import argparse
import json
import math
import sys

from ctbot.errors import CtbotError

_HELP = "check a fiducial design for single-slice registration"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("design", help="fiducial designs: check, study, optimize", description="Fiducial design tools.")
    sub = p.add_subparsers(dest="design_command", metavar="ACTION")
    c = sub.add_parser("check", help=_HELP, description=_HELP + ": degeneracy, symmetry, ambiguity margin, "
                       "and the Cramér-Rao bound on a target's error over slice heights and tilts.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    c.add_argument("design", metavar="DESIGN", help="design JSON file or built-in name")
    c.add_argument("--json", action="store_true", help="print the report as one JSON object")
    c.add_argument("--sigma-px", type=float, default=0.05, help="stated centroid noise, px")
    c.add_argument("--pixel-mm", type=float, default=0.5, help="pixel size, mm")
    c.add_argument("--target-mm", type=float, default=80.0, help="distance of the reference target, mm")
    c.add_argument("--max-tre-mm", type=float, default=1.5, help="largest acceptable predicted target error, mm")
    c.add_argument("--min-margin-sigma", type=float, default=5.0, help="smallest acceptable ambiguity margin, sigmas")
    c.add_argument("--heights", type=int, default=9, help="number of slice heights sampled (15-85 %% of the body)")
    c.add_argument("--tilts", type=float, nargs="+", default=[0, 10, 20, 30], help="slice tilts sampled, degrees")
    c.add_argument("--normal", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                   help="slicing direction in the design's frame (default: the direction most rods cross)")
    c.set_defaults(func=run)
    _add_study(sub)
    _add_optimize(sub)
    p.set_defaults(func=lambda args: (p.print_help(sys.stderr), 2)[1])


def _fmt(x, nd=2):
    return ">" if x is None or not math.isfinite(x) else f"{x:.{nd}f}"


def run(args) -> int:
    from ctbot.fiducial import load_design
    from ctbot.registration.design_check import check_design

    try:
        design = load_design(args.design)
        rep = check_design(design, sigma_px=args.sigma_px, pixel_mm=args.pixel_mm, target_mm=args.target_mm,
                           max_tre_mm=args.max_tre_mm, min_margin_sigma=args.min_margin_sigma,
                           n_heights=args.heights, tilts_deg=tuple(args.tilts), normal=args.normal)
    except CtbotError as e:
        print(f"ctbot design check: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(rep.to_dict()))
        return 0 if rep.passed else 1
    print(f"design {rep.design}: {rep.n_rods} rods; {'PASS' if rep.passed else 'FAIL'}")
    for r in rep.reasons:
        print(f"  - {r}")
    nx, ny, nz = rep.normal
    fam = ""
    if rep.family_normal is not None:
        fx, fy, fz = rep.family_normal
        fam = f" (all rods perpendicular to ({fx:.3g}, {fy:.3g}, {fz:.3g}): the planar-family solver)"
    print(f"  slicing normal: ({nx:.3g}, {ny:.3g}, {nz:.3g}) in the design's frame; minimal set: {rep.seed_size} rods{fam}")
    print(f"  parallel pairs: {len(rep.parallel)}; coplanar triples: {len(rep.coplanar)}; symmetries: {rep.symmetries}; "
          f"well-conditioned rod {rep.seed_size}-sets: {rep.well_conditioned_quads}/{rep.quads}")
    print(f"  ambiguity margin: {_fmt(rep.margin_mm, 3)} mm RMS = {_fmt(rep.margin_mm / rep.sigma_mm, 1)} sigma "
          f"(nearest rival interpretation; centroid noise {rep.sigma_mm:.3f} mm)")
    print(f"  predicted error (Cramér-Rao, RMS) of a target {rep.target_mm:.0f} mm away, worst direction, mm:")
    tilts = sorted({r["tilt_deg"] for r in rep.rows})
    heights = sorted({r["height_mm"] for r in rep.rows})
    print("    height \\ tilt " + "".join(f"{t:>9.0f}" for t in tilts))
    for h in heights:
        cells = []
        for t in tilts:
            v = [r["crb_tre_mm"] for r in rep.rows if r["height_mm"] == h and r["tilt_deg"] == t]
            cells.append(f"{_fmt(max(v)):>9}" if v else " " * 9)
        print(f"    {h:>10.1f} mm " + "".join(cells))
    print("    (worst over the tilt directions; '>' where the slice does not determine a pose: too few rods cut)")
    return 0 if rep.passed else 1


def _add_study(sub) -> None:
    h = "Monte-Carlo study of a design: simulated slices registered and scored, on a Dask cluster"
    c = sub.add_parser("study", help=h, description=h + ". Results stream to DIR/results.parquet; a re-run with "
                       "the same DIR and seed resumes; DIR/report.html and DIR/study.png at the end.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    c.add_argument("design", metavar="DESIGN", help="design JSON file or built-in name")
    c.add_argument("--cases", type=int, required=True, help="number of cases")
    c.add_argument("--out", required=True, metavar="DIR", help="study directory (created; resumed if it holds this study)")
    g = c.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, default=None, help="worker processes of the local Dask cluster (default 2)")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT", help="address of a running Dask scheduler instead")
    c.add_argument("--seed", type=int, default=0, help="seed of the study: case i depends on it and i only")
    c.add_argument("--chain", choices=["fast", "physics", "both"], default="fast", help="image chain")
    c.add_argument("--chunk", type=int, default=8, help="cases per Dask task")
    c.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    c.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    c.set_defaults(func=run_study_cmd)


def run_study_cmd(args) -> int:
    from ctbot.study.report import write_report
    from ctbot.study.run import as_dict, run_study

    try:
        r = run_study(args.design, args.cases, args.out, workers=args.workers, scheduler=args.scheduler,
                      seed=args.seed, chain=args.chain, chunk=args.chunk, progress=not args.no_progress)
        summ = write_report(args.out)
    except CtbotError as e:
        print(f"ctbot design study: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"run": as_dict(r), "by_chain": summ}))
        return 0
    print(f"study {args.out}: {r.ran} cases run now, {r.skipped} already done, {r.seconds:.1f} s "
          f"({_fmt(r.cases_per_s)} cases/s on {r.workers or '-'} workers)")
    for chain, s in summ.items():
        print(f"  {chain}: {s['cases']} cases, ok {100 * s['ok_share']:.1f} %, failed {100 * s['failed_share']:.1f} %, "
              f"ambiguous {100 * s['ambiguous_share']:.1f} %, error {100 * s['error_share']:.1f} %; TRE80 median "
              f"{_fmt(s['tre80_median_mm'], 3)} mm, p95 {_fmt(s['tre80_p95_mm'], 3)} mm; inside 95 % bound "
              f"{_fmt(None if s['in_bound95_share'] is None else 100 * s['in_bound95_share'], 1)} %; "
              f"silent wrong {s['silent_wrong']}; {_fmt(s['slice_ms_median'], 0)} ms per slice")
    print(f"  report: {args.out}/report.html")
    return 0


def _add_optimize(sub) -> None:
    h = "search rod layouts (CMA-ES) for the best worst-case accuracy and ambiguity margin"
    c = sub.add_parser("optimize", help=h, description=h + ", under manufacturing constraints; writes the winner "
                       "as a design file and, with --study-cases, its study report beside it.",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    c.add_argument("--rods", type=int, required=True, help="number of rods (4-12)")
    c.add_argument("--block", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"), help="block size, mm")
    c.add_argument("--out", required=True, metavar="design.json", help="the design file to write")
    c.add_argument("--budget", type=int, default=6000, help="objective evaluations of the CMA-ES search, in all")
    c.add_argument("--restarts", type=int, default=4, help="independent CMA-ES runs the budget is split over")
    c.add_argument("--start", metavar="DESIGN", default=None, help="start from this design (same rods, rods from "
                   "the bottom to the top face) instead of seeded rough hyperboloids: polish a layout")
    c.add_argument("--seed", type=int, default=1, help="seed of the search")
    c.add_argument("--name", default=None, help="the design's name (default: the file's stem)")
    c.add_argument("--rod-diameter", type=float, default=1.0, help="rod diameter, mm")
    c.add_argument("--study-cases", type=int, default=100, help="then run a fast-chain study of the winner (0: none) "
                   "(DIR: the design file's name without .json, + '-study')")
    c.add_argument("--workers", type=int, default=None, help="worker processes for the study")
    c.add_argument("--compare", action="store_true", help="also judge every built-in design by the same criterion")
    c.add_argument("--json", action="store_true", help="print the result as one JSON object")
    c.set_defaults(func=run_optimize_cmd)


def run_optimize_cmd(args) -> int:
    from pathlib import Path

    from ctbot.study.optimize import judge, judge_table, optimize_design

    try:
        res = optimize_design(args.rods, args.block, budget=args.budget, seed=args.seed, restarts=args.restarts,
                              name=args.name or Path(args.out).stem, rod_diameter=args.rod_diameter,
                              start=args.start)
        res.write(args.out)
        summ = None
        if args.study_cases:
            from ctbot.study.report import write_report
            from ctbot.study.run import run_study

            sdir = Path(args.out).with_suffix("").as_posix() + "-study"
            run_study(args.out, args.study_cases, sdir, workers=args.workers, seed=args.seed, progress=True)
            summ = write_report(sdir)
        table = judge([res.design] + [n for n in _builtins()]) if args.compare else None
    except CtbotError as e:
        print(f"ctbot design optimize: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({**res.to_dict(), "study": summ, "compare": table}))
    else:
        print(res.text())
        if summ:
            print(f"  study: {sdir}/report.html")
        if table:
            print(judge_table(table))
    return 0 if res.check_passed else 1


def _builtins():
    from ctbot.fiducial import builtin_names

    return builtin_names()
