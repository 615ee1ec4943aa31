"""N-wire benchmark: ctbot's registration on simulated ultrasound spot sets of the fCal 2.0 phantom.

    .venv/bin/python benchmarks/bench_nwire.py                # 2000 frames (about 2 min)
    .venv/bin/python benchmarks/bench_nwire.py --frames 200   # quick

Each frame: the fCal 2.0 phantom (PLUS toolkit, 9 wires in three N layers), an image
plane across its wires (normal within ``--tilt`` degrees of the phantom's y axis, at
8-32 mm along the wires, any in-plane rotation), the nine crossings with Gaussian
noise of 0.05-0.1 mm (drawn per frame), 0-2 of them missing and 0-3 extra spots
anywhere in a 60 x 60 mm image, shuffled, in pixels of 0.074 x 0.080 mm (a real
frame's). Every frame goes through ``register_spots`` as a SPOTS.json would, with the
noise it was made with as ``sigma_px``.

Reported, in one run:

- **labels**: frames whose every spot got its own wire (and the extras none), of the
  frames registered; frames refused (failed / ambiguous) and why; **wrong**: an ``ok``
  frame with any spot on the wrong wire (must be 0);
- **pose error against truth**: at six points 80 mm from the phantom's centre, the RMS
  error over the RMS predicted (``predicted_tre_mm``'s meaning; 1.0 = calibrated) and
  how often the 95 % radial bound holds;
- **time per frame** (best of ``--repeat`` runs), median / 95 % / max, and by the number of
  wires visible, beside the same frames' time through the N-wire
  ratio method alone (PLUS's computation, ``benchmarks/peers/plus_nwire.py``, given
  the true labels: no matching);
- **PLUS's method on the same frames** (true labels, frames with all nine spots): its
  error at 80 mm beside ctbot's. PLUS uses one point per N (the diagonal's, from the
  ratio); ctbot fits all nine wires.

With ``--baseline-rev REV`` (e.g. ``35d9187``) the same frames also go through ctbot as it
was at that git revision (its ``src/`` extracted to a temporary directory, run in a child
process), in alternating chunks of frames so both see the same machine load; its figures are
printed beside these and the ratio of the times is the speed-up.

The gate is an ultrasound one (``US_GATE``: no pixel RMS limit, 99 % bound 80 mm away under
10 mm) and spots may be missing (``check_unseen=False``, the CLI's ``--missing-ok``); how
many frames would pass the default CT gate is printed too.
"""

from __future__ import annotations

import argparse
import os
import pickle
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent / "peers"))
import plus_nwire  # noqa: E402

from ctbot.fiducial import builtin_design  # noqa: E402
from ctbot.fiducial.analysis import natural_normal  # noqa: E402
from ctbot.registration import register_spots  # noqa: E402
from ctbot.registration.design_check import tilted_plane  # noqa: E402
from ctbot.registration.nwire import n_patterns  # noqa: E402
from ctbot.registration.refine import point_covariance  # noqa: E402
from ctbot.registration.result import QualityGate  # noqa: E402
try:
    from ctbot.stats import radial_quantiles  # noqa: E402
except ImportError:  # a --baseline-rev older than it (the child process runs this file on that ctbot)
    from ctbot.stats import radial_quantile  # noqa: E402

    def radial_quantiles(covs, prob):
        return np.array([radial_quantile(c, prob) for c in covs])
from ctbot.transforms import invert  # noqa: E402

SPACING = (0.080, 0.074)  # row mm, col mm
IMAGE_MM = 60.0
#: an ultrasound gate: pixels are 0.07-0.08 mm, so the CT gate's 1.5 px RMS limit is meaningless
#: (the 0.5 mm limit stays); the pose must be good to 10 mm (99 %) 80 mm away
US_GATE = QualityGate(max_rms_px=1000.0, max_tre_mm=5.0, max_tre99_mm=10.0)


def make_frames(design, n, seed=0, *, sigma_mm=(0.05, 0.1), max_missing=2, max_extra=3, tilt_deg=20.0):
    """Simulated ultrasound frames: list of dicts (rc px, sigma_px, truth fid_T_slice, label per spot)."""
    rng = np.random.default_rng(seed)
    nrm = natural_normal(design)
    c = design.centre()
    out = []
    while len(out) < n:
        h = rng.uniform(8.0, 32.0)
        T = tilted_plane(c + (h - c @ nrm) * nrm, rng.uniform(0, tilt_deg), rng.uniform(0, 360), normal=nrm)
        psi = rng.uniform(0, 2 * np.pi)  # any in-plane rotation of the probe
        cz, sz = np.cos(psi), np.sin(psi)
        T[:3, :2] = T[:3, :2] @ np.array([[cz, -sz], [sz, cz]])
        xy, inside, _ = design.intersect_plane(T)
        if not inside.all():
            continue
        shift = IMAGE_MM / 2 - xy.mean(axis=0)  # the phantom in the middle of the image
        T[:3, 3] -= shift[0] * T[:3, 0] + shift[1] * T[:3, 1]
        xy = xy + shift
        s = rng.uniform(*sigma_mm)
        pts = xy + rng.normal(0, s, xy.shape)
        lab = np.arange(len(xy))
        keep = np.ones(len(xy), bool)
        keep[rng.choice(len(xy), rng.integers(0, max_missing + 1), replace=False)] = False
        pts, lab = pts[keep], lab[keep]
        k = rng.integers(0, max_extra + 1)
        pts = np.vstack([pts, rng.uniform(0, IMAGE_MM, (k, 2))])
        lab = np.concatenate([lab, np.full(k, -1)])
        perm = rng.permutation(len(pts))
        pts, lab = pts[perm], lab[perm]
        rc = pts[:, ::-1] / np.array(SPACING)
        sig = np.column_stack([np.full(len(pts), s / SPACING[1]), np.full(len(pts), s / SPACING[0])])
        out.append({"rc": rc, "sigma_px": sig, "fid_T_slice": T, "labels": lab, "sigma_mm": s,
                    "xy_true": xy, "xy": pts})
    return out


def _targets(design, dist=80.0):
    return design.centre() + dist * np.vstack([np.eye(3), -np.eye(3)])


def evaluate(design, frames, gate=US_GATE, repeat=1):
    """Register every frame; per-frame outcome dicts (time: the best of ``repeat`` runs)."""
    pts = _targets(design)
    ph = np.column_stack([pts, np.ones(len(pts))])
    rows = []
    for f in frames:
        dt = np.inf
        for _ in range(max(1, repeat)):
            t0 = time.perf_counter()
            r = register_spots(f["rc"], SPACING, design, sigma_px=f["sigma_px"], gate=gate, check_unseen=False)
            dt = min(dt, time.perf_counter() - t0)
        row = {"status": r.status, "reason": r.reason, "ms": dt * 1e3, "default_gate": False,
               "visible": int((f["labels"] >= 0).sum()), "extra": int((f["labels"] < 0).sum())}
        if r.status == "ok" or r.n_rods:
            # labels: the rod of each matched spot against the truth
            spot_rod = {}
            for m in r.matches:
                k = int(np.argmin(np.linalg.norm(f["rc"] - [m["row"], m["col"]], axis=1)))
                spot_rod[k] = design.ids.index(m["rod"])
            truth = f["labels"]
            right = all(spot_rod.get(k, -1) == truth[k] for k in range(len(truth)))
            row["labels_right"] = right
            row["any_wrong_label"] = any(truth[k] != rod for k, rod in spot_rod.items())
        if r.status == "ok":
            S_true = invert(f["fid_T_slice"])
            S_est = invert(r.fid_T_slice)
            err = np.linalg.norm((S_est @ ph.T - S_true @ ph.T)[:3], axis=0)
            C = point_covariance(r.pose_cov_patient, S_est, pts)  # patient = slice frame here
            pred = np.sqrt(np.trace(C, axis1=1, axis2=2))
            b95 = radial_quantiles(C, 0.95)
            row.update(err=err, pred=pred, inside95=err <= b95,
                       default_gate=r.predicted_tre99_mm <= QualityGate().max_tre99_mm,
                       cross_check=r.cross_check.get("difference_mm"))
        rows.append(row)
    return rows


def plus_errors(design, frames):
    """PLUS's ratio method (rigid and affine) on the frames with all nine wires, true labels."""
    pats = [tuple(design.ids[i] for i in p) for p in n_patterns(design)]
    geom = plus_nwire.geometry_from_design(design, pats)
    index = {rid: i for i, rid in enumerate(design.ids)}
    pts = _targets(design)
    ph = np.column_stack([pts, np.ones(len(pts))])
    out = {"rigid": [], "plus_affine": [], "ms": []}
    for f in frames:
        lab = f["labels"]
        if not all((lab == i).any() for i in range(len(design.rods))):
            continue
        xy_of_rod = {int(l): f["xy"][k] for k, l in enumerate(lab) if l >= 0}
        spots = np.array([[xy_of_rod[index[r]] for r in trio] for trio in pats])
        S_true = invert(f["fid_T_slice"])
        for method in ("rigid", "plus_affine"):
            t0 = time.perf_counter()
            F = plus_nwire.nwire_pose(spots, geom, method=method)
            if method == "rigid":
                out["ms"].append((time.perf_counter() - t0) * 1e3)
            S = np.linalg.inv(F)
            out[method].append(np.linalg.norm((S @ ph.T - S_true @ ph.T)[:3], axis=0))
    return out


def summarise(rows) -> dict:
    n = len(rows)
    ok = [r for r in rows if r["status"] == "ok"]
    right = sum(1 for r in ok if r.get("labels_right"))
    right_any = sum(1 for r in rows if r.get("labels_right"))
    wrong = sum(1 for r in ok if r.get("any_wrong_label"))
    E = np.array([r["err"] for r in ok]) if ok else np.zeros((0, 6))
    P = np.array([r["pred"] for r in ok]) if ok else np.zeros((0, 6))
    ratio = float(np.sqrt(np.mean(E**2)) / np.sqrt(np.mean(P**2))) if ok else float("nan")
    cover = float(np.mean([r["inside95"] for r in ok])) if ok else float("nan")
    ms = np.array([r["ms"] for r in rows])
    refused = {}
    for r in rows:
        if r["status"] != "ok":
            key = (r["reason"] or "").split(":")[0].split("(")[0][:70]
            refused[key] = refused.get(key, 0) + 1
    return {"frames": n, "ok": len(ok), "labels_right": right, "labels_right_any": right_any, "wrong": wrong,
            "refused": refused,
            "rms_over_predicted": ratio, "coverage95": cover, "ms": ms,
            "default_gate": sum(r["default_gate"] for r in ok),
            "cross_check_mm": [r["cross_check"] for r in ok if r.get("cross_check") is not None]}


def _extract_rev(rev: str, into: str) -> str:
    """``src/`` of git revision ``rev`` of this repository, extracted under ``into``."""
    root = Path(__file__).resolve().parent.parent
    tar = os.path.join(into, "src.tar")
    with open(tar, "wb") as fh:
        subprocess.run(["git", "-C", str(root), "archive", "--format=tar", rev, "src"], stdout=fh, check=True)
    with tarfile.open(tar) as tf:
        tf.extractall(into, filter="data")
    return os.path.join(into, "src")


class _Child:
    """``evaluate`` in a child process whose ``ctbot`` is the one under ``src`` (frames sent once)."""

    def __init__(self, src: str, frames, repeat: int):
        env = dict(os.environ, PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))
        self.p = subprocess.Popen([sys.executable, __file__, "--_worker"], stdin=subprocess.PIPE,
                                  stdout=subprocess.PIPE, env=env)
        self.call(("frames", frames, repeat))
        self.where = self.call(("where",))

    def call(self, msg):
        pickle.dump(msg, self.p.stdin)
        self.p.stdin.flush()
        return pickle.load(self.p.stdout)

    def close(self):
        self.p.stdin.close()
        self.p.wait()


def _worker() -> int:
    """The child's loop: ("frames", frames, repeat), then ("run", lo, hi) -> rows of those frames."""
    import ctbot

    out = sys.stdout.buffer
    sys.stdout = sys.stderr  # nothing but pickles on the pipe
    d = builtin_design("fcal-2.0")
    frames, repeat = [], 1
    while True:
        try:
            msg = pickle.load(sys.stdin.buffer)
        except EOFError:
            return 0
        if msg[0] == "frames":
            frames, repeat = msg[1], msg[2]
            register_spots(frames[0]["rc"], SPACING, d, sigma_px=frames[0]["sigma_px"])  # warm-up
            reply = True
        elif msg[0] == "where":
            reply = str(Path(ctbot.__file__).resolve().parent)
        else:
            reply = evaluate(d, frames[msg[1]:msg[2]], repeat=repeat)
        pickle.dump(reply, out)
        out.flush()


def evaluate_beside(design, frames, rev: str, repeat: int, chunk: int = 10):
    """Rows of this ctbot and of ctbot at ``rev`` on the same frames, in alternating chunks."""
    with tempfile.TemporaryDirectory(prefix="bench_nwire_") as tmp:
        child = _Child(_extract_rev(rev, tmp), frames, repeat)
        print(f"  (baseline {rev}: ctbot from {child.where})", file=sys.stderr)
        mine, base = [], []
        try:
            for i, lo in enumerate(range(0, len(frames), chunk)):
                hi = min(lo + chunk, len(frames))
                first, second = (mine, base) if i % 2 == 0 else (base, mine)
                for rows in (first, second):
                    if rows is mine:
                        rows += evaluate(design, frames[lo:hi], repeat=repeat)
                    else:
                        rows += child.call(("run", lo, hi))
        finally:
            child.close()
    return mine, base


def _time_lines(rows_all) -> list:
    ms = np.array([r["ms"] for r in rows_all])
    out = [("all", ms)]
    for vis in (9, 8, 7):
        t = np.array([r["ms"] for r in rows_all if r["visible"] == vis])
        if len(t):
            out.append((f"{vis} wires", t))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tilt", type=float, default=20.0, help="largest tilt of the image plane from the y axis, deg")
    ap.add_argument("--repeat", type=int, default=3, help="time each frame this many times and keep the best "
                                                            "(a shared machine's noise; the result is the same)")
    ap.add_argument("--baseline-rev", metavar="REV", help="also run ctbot as of this git revision on the same "
                    "frames (alternating chunks, same machine load) and print its figures and the time ratios")
    ap.add_argument("--_worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args._worker:
        return _worker()
    d = builtin_design("fcal-2.0")
    frames = make_frames(d, args.frames, args.seed, tilt_deg=args.tilt)
    register_spots(frames[0]["rc"], SPACING, d, sigma_px=frames[0]["sigma_px"])  # warm-up: design tables, imports
    if args.baseline_rev:
        rows_all, rows_base = evaluate_beside(d, frames, args.baseline_rev, args.repeat)
    else:
        rows_all, rows_base = evaluate(d, frames, repeat=args.repeat), None
    s = summarise(rows_all)
    print(f"fCal 2.0, {s['frames']} simulated ultrasound frames (noise 0.05-0.1 mm, 0-2 missing, 0-3 extra "
          f"spots, tilt <= {args.tilt:g} deg)")
    print(f"  every spot on its own wire (and the extras on none): {s['labels_right_any']} of {s['frames']} frames "
          f"({100 * s['labels_right_any'] / s['frames']:.2f} %), whatever the gate then said (an ambiguous frame's "
          f"rival poses share its labels)")
    print(f"  registered ok: {s['ok']} ({100 * s['ok'] / s['frames']:.1f} %), of which labelled right: "
          f"{s['labels_right']}; ok with a wrong label: {s['wrong']}")
    for why, k in sorted(s["refused"].items(), key=lambda t: -t[1]):
        print(f"  refused ({k}): {why}")
    print(f"  error at 80 mm: RMS / predicted RMS = {s['rms_over_predicted']:.2f}; inside the 95 % bound: "
          f"{100 * s['coverage95']:.1f} %; would pass the default CT gate: {s['default_gate']}")
    cc = np.array(s["cross_check_mm"])
    if len(cc):
        print(f"  N-wire ratio method vs the answer (ok frames with 3 complete Ns): median {np.median(cc):.2f} mm, "
              f"95 % {np.percentile(cc, 95):.2f} mm at the rods' end points")
    ms = s["ms"]
    pe = plus_errors(d, frames)
    pm = np.array(pe["ms"])
    print(f"  time per frame, ctbot (matching + fit + checks): median {np.median(ms):.2f} ms, 95 % "
          f"{np.percentile(ms, 95):.2f} ms, max {ms.max():.2f} ms")
    for vis in (9, 8, 7):
        t = np.array([r["ms"] for r in rows_all if r["visible"] == vis])
        if len(t):
            print(f"    {vis} wires visible ({len(t)} frames): median {np.median(t):.2f} ms, 95 % {np.percentile(t, 95):.2f} ms")
    print(f"  baseline, PLUS ratio method with the labels given (no matching): median {np.median(pm):.3f} ms")
    E_ct = np.array([r["err"] for r in rows_all if r["visible"] == len(d.rods) and r["status"] == "ok"])
    for method, label in (("rigid", "PLUS ratio, rigid fit"), ("plus_affine", "PLUS ratio, affine LSQ (as PLUS)")):
        E = np.array(pe[method])
        print(f"  {label:34s} error at 80 mm: RMS {np.sqrt(np.mean(E**2)):.2f} mm, 95 % {np.percentile(E, 95):.2f} mm "
              f"({len(E)} frames with all nine wires)")
    print(f"  {'ctbot, all nine wires (ML fit)':34s} error at 80 mm: RMS {np.sqrt(np.mean(E_ct**2)):.2f} mm, 95 % "
          f"{np.percentile(E_ct, 95):.2f} mm ({len(E_ct)} of those frames ok)")
    if rows_base is not None:
        b = summarise(rows_base)
        print(f"baseline: ctbot at {args.baseline_rev}, the same frames, timed in alternating chunks of 10 frames")
        print(f"  every spot on its own wire: {b['labels_right_any']} of {b['frames']}; ok: {b['ok']}, of which "
              f"labelled right {b['labels_right']}, wrong {b['wrong']}; RMS / predicted {b['rms_over_predicted']:.2f}; "
              f"inside the 95 % bound {100 * b['coverage95']:.1f} %")
        same = sum(r["status"] == q["status"] for r, q in zip(rows_all, rows_base))
        print(f"  same status as now: {same} of {len(rows_all)} frames")
        print(f"  {'time per frame':16s} {'now median / 95 %':>22s} {'baseline median / 95 %':>26s} {'ratio (median)':>15s}")
        for (what, t), (_, tb) in zip(_time_lines(rows_all), _time_lines(rows_base)):
            print(f"  {what:16s} {np.median(t):10.2f} / {np.percentile(t, 95):6.2f} ms {np.median(tb):13.2f} / "
                  f"{np.percentile(tb, 95):6.2f} ms {np.median(tb) / np.median(t):14.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
