"""Registration benchmark: ctbot against the paper's plain method, on the same slices, in one run.

    .venv/bin/python benchmarks/bench_registration.py            # full (a few minutes)
    .venv/bin/python benchmarks/bench_registration.py --quick    # CI-sized

Sections (the goals of issue 3):

A. the paper's setting (512 x 512, 0.5 mm pixels, 1 mm slab, six 1 mm rods, 2
   outliers), DICOM files on disk: end-to-end time per slice (decode + detect + match +
   refine) of ctbot and of the plain paper method (paper_baseline.py), and accuracy:
   error of a target 80 mm from the fiducial, rotation error, RMS against the
   Cramér-Rao bound at the detector's measured centroid noise;
B. 35 clutter objects (30 blobs, 3 needle-like, 2 large regions): time and correctness;
C. scaling: 0-60 outliers x 4-12 rods, spots only (no image), time and correctness;
D. safety: many slices with 0-40 outliers and 0-3 missing rods: no `ok` result may
   have a target error above 2 mm;
E. the real Z-frame MR: agreement of the poses from slices 5-11 (with the MR gate of the
   tests, ``max_tre99_mm=6``: 0.7 mm pixels put the 99 % bound over the default 2 mm).

Section C loosens the quality gate to ``min_rods=4, max_tre_mm=10`` so that designs of 4-5
rods can pass at all; its 6-rod row is the default design, the others seeded hyperboloid
rulings like ``ctbot-cube``.

"Correct" means status ok and the target 80 mm away within 1 mm of the truth.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import paper_baseline as pb  # noqa: E402

from ctbot.fiducial import builtin_design, design_from_dict  # noqa: E402
from ctbot.transforms import invert  # noqa: E402
from ctbot.registration import register_spots  # noqa: E402
from ctbot.registration.refine import crb, predicted_tre  # noqa: E402

TARGET_MM = 80.0


def targets_fid(design, patient_T_fid, patient_T_slice):
    """Two targets 80 mm from the fiducial's centre (fid frame): into the body (patient +y,
    posterior, in the slice plane) and along the slice normal (the worst direction)."""
    c = design.centre()
    R = patient_T_fid[:3, :3]
    post = R.T @ np.array([0.0, 1.0, 0.0])
    normal = R.T @ patient_T_slice[:3, 2]
    return np.array([c + TARGET_MM * post / np.linalg.norm(post), c + TARGET_MM * normal])


def target_errors(design, T_est, T_true, patient_T_slice):
    pts = targets_fid(design, T_true, patient_T_slice)
    P = np.column_stack([pts, np.ones(len(pts))])
    return np.linalg.norm(((T_est - T_true) @ P.T)[:3], axis=0)


def rot_err_deg(T_est, T_true):
    dR = T_est[:3, :3].T @ T_true[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))


def fmt(x, nd=2):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


# ---------------------------------------------------------------------------- A + B


def ours_file(path, design, **kw):
    from ctbot.imaging.detect import detect_spots
    from ctbot.imaging.dicom import read_slice

    t0 = time.perf_counter()
    s = read_slice(path)
    t1 = time.perf_counter()
    sp = detect_spots(s, design)
    t2 = time.perf_counter()
    r = register_spots(sp.rc_img, s.pixel_spacing, design, patient_T_slice=s.patient_T_slice, sigma_px=sp.sigma_px, **kw)
    t3 = time.perf_counter()
    return r, {"read": (t1 - t0) * 1e3, "detect": (t2 - t1) * 1e3, "match": r.timing_ms["match"],
               "refine": r.timing_ms["refine"], "total": (t3 - t0) * 1e3}, s, sp


def baseline_file(path, design, seed, method=None):
    """The paper's method on one file (``method``: ``pb.ransac_register``, the plain one, or
    ``pb.adaptive_ransac_register``); returns (patient_T_fid or None, ms, hypotheses/samples)."""
    from ctbot.imaging.dicom import read_slice

    method = pb.ransac_register if method is None else method
    t0 = time.perf_counter()
    s = read_slice(path)
    rc = pb.detect_binary(s.pixels)
    T, matches, nh = method(s.rc_to_slice(rc), design, rng=np.random.default_rng(seed))
    dt = (time.perf_counter() - t0) * 1e3
    P = None if T is None else s.patient_T_slice @ invert(T)
    return P, dt, nh


def make_files(design, n, root, seed0, **sim):
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.imaging.simulate import simulate_slice

    out = []
    for k in range(n):
        ct, truth = simulate_slice(design, seed=seed0 + k, **sim)
        p = write_dicom(ct, Path(root) / f"s{seed0 + k}.dcm", truth=truth, sidecar=False)
        out.append((Path(p), truth))
    return out


def section_a(design, n, root, n_base):
    print(f"\n## A. The paper's setting: 512x512, 0.5 mm pixels, 1 mm slab, 6 rods + 2 outliers ({n} DICOM slices)")
    files = make_files(design, n, root, 1000, n_blobs=2)
    for p, _ in files[:2]:  # warm caches (design tables, imports)
        ours_file(p, design)
    rows, errs, rots, crbs, base_t, base_err, det_err = [], [], [], [], [], [], []
    ok = 0
    for p, truth in files:
        r, t, s, sp = ours_file(p, design)
        rows.append(t)
        # detector's centroid error against the truth spots (for the CRB at measured noise)
        trc = truth.spots_rc
        if len(sp.rc_img) and len(trc):
            D = np.linalg.norm(trc[:, None] - sp.rc_img[None], axis=2)
            j = D.argmin(1)
            det_err.append((sp.rc_img[j] - trc)[D.min(1) < 1.0])
        if r.ok:
            e = target_errors(design, r.patient_T_fid, truth.patient_T_fid, truth.patient_T_slice)
            ok += e[0] < 1.0
            errs.append(e)
            rots.append(rot_err_deg(r.patient_T_fid, truth.patient_T_fid))
    de = np.vstack(det_err)
    sig_rc = np.sqrt(np.mean(de**2, axis=0))  # (row, col) px
    sig_xy = np.array([sig_rc[1] * 0.5, sig_rc[0] * 0.5])
    for p, truth in files:
        S = invert(truth.patient_T_slice) @ truth.patient_T_fid
        C = crb(design, S, sig_xy)
        crbs.append(predicted_tre(C, S, targets_fid(design, truth.patient_T_fid, truth.patient_T_slice)))
    seed_medians = []  # the plain baseline's time depends on its RANSAC draws: 3 seeds per slice
    for rep in range(3):
        ts = []
        for k, (p, truth) in enumerate(files[:n_base]):
            P, dt, nh = baseline_file(p, design, 100 * rep + k)
            ts.append(dt)
            if rep == 0:
                base_t.append(dt)
                base_err.append(target_errors(design, P, truth.patient_T_fid, truth.patient_T_slice)[0]
                                if P is not None else np.inf)
        seed_medians.append(float(np.median(ts)))
    ad_t, ad_err = [], []  # the harder baseline: vectorised, adaptive RANSAC, on every slice
    for k, (p, truth) in enumerate(files):
        P, dt, nh = baseline_file(p, design, k, method=pb.adaptive_ransac_register)
        ad_t.append(dt)
        ad_err.append(target_errors(design, P, truth.patient_T_fid, truth.patient_T_slice)[0] if P is not None else np.inf)
    med = {k: float(np.median([r[k] for r in rows])) for k in rows[0]}
    bt = float(np.median(base_t))
    at = float(np.median(ad_t))
    errs = np.array(errs)
    crbs = np.array(crbs)
    print("\n| method | read | detect | match | refine | total (median ms) | correct |")
    print("|---|---|---|---|---|---|---|")
    print(f"| ctbot | {fmt(med['read'])} | {fmt(med['detect'])} | {fmt(med['match'])} | {fmt(med['refine'])} | "
          f"**{fmt(med['total'])}** | {ok}/{n} |")
    base_ok = sum(e < 1.0 for e in base_err)
    print(f"| paper (plain, RANSAC) | | | | | **{fmt(bt, 1)}** (medians of 3 RANSAC seeds: "
          f"{', '.join(fmt(x, 0) for x in seed_medians)}; p10-p90 over slices {np.percentile(base_t, 10):.0f}-"
          f"{np.percentile(base_t, 90):.0f}) | {base_ok}/{len(base_err)} |")
    print(f"| paper's method, vectorised + adaptive RANSAC | | | | | **{fmt(at, 1)}** (p90 {np.percentile(ad_t, 90):.1f}) | "
          f"{sum(e < 1.0 for e in ad_err)}/{len(ad_err)} |")
    print(f"\nspeed-up against the vectorised adaptive baseline: **{at / med['total']:.1f}x**")
    print(f"\nspeed-up end to end (median): **{bt / med['total']:.0f}x** (goal >= 100x); "
          f"ctbot p90 total {np.percentile([r['total'] for r in rows], 90):.2f} ms; "
          f"registration alone (match + refine) {med['match'] + med['refine']:.2f} ms")
    print(f"\naccuracy over {len(errs)} ok slices (goal: median target error <= 0.25 mm, rotation <= 0.15 deg, "
          f"RMS <= 1.3x CRB):")
    print(f"- detector's measured centroid noise: {sig_rc[0]:.4f} px (row), {sig_rc[1]:.4f} px (col)")
    print(f"- target 80 mm into the body (in plane): median {np.median(errs[:, 0]):.3f} mm, "
          f"RMS {np.sqrt(np.mean(errs[:, 0] ** 2)):.3f} mm, CRB RMS {np.sqrt(np.mean(crbs[:, 0] ** 2)):.3f} mm, "
          f"ratio **{np.sqrt(np.mean(errs[:, 0] ** 2)) / np.sqrt(np.mean(crbs[:, 0] ** 2)):.2f}**")
    print(f"- target 80 mm along the slice normal (worst direction): median {np.median(errs[:, 1]):.3f} mm, "
          f"RMS {np.sqrt(np.mean(errs[:, 1] ** 2)):.3f} mm, CRB RMS {np.sqrt(np.mean(crbs[:, 1] ** 2)):.3f} mm, "
          f"ratio **{np.sqrt(np.mean(errs[:, 1] ** 2)) / np.sqrt(np.mean(crbs[:, 1] ** 2)):.2f}**")
    print(f"- rotation error: median {np.median(rots):.3f} deg, p90 {np.percentile(rots, 90):.3f} deg")
    fin = [e for e in base_err if np.isfinite(e)]
    if fin:
        print(f"- paper method, same slices: median in-plane target error {np.median(fin):.3f} mm")


def section_b(design, n, root, n_base):
    print(f"\n## B. Clutter: 30 blobs (half rod-sized), 3 needle-like, 2 large regions ({n} DICOM slices)")
    files = make_files(design, n, root, 2000, n_blobs=30, n_needles=3, n_regions=2)
    # warm up on a slice of its own, not counted (imports, the design's match tables: ~0.5 s
    # once per process, as the server's registration worker does at start), so that the
    # figures do not depend on whether section A ran before
    (warm, _), = make_files(design, 1, root, 2999, n_blobs=30, n_needles=3, n_regions=2)
    cold = ours_file(warm, design)[1]["total"]
    tt, ok, nspots, status = [], 0, [], {}
    for p, truth in files:
        r, t, s, sp = ours_file(p, design)
        tt.append(t["total"])
        nspots.append(len(sp.rc_img))
        status[r.status] = status.get(r.status, 0) + 1
        if r.ok and target_errors(design, r.patient_T_fid, truth.patient_T_fid, truth.patient_T_slice)[0] < 1.0:
            ok += 1
    print(f"\nspots per slice after detection: median {np.median(nspots):.0f}, max {max(nspots)}; statuses {status}; "
          f"the warm-up slice (not counted) took {cold:.0f} ms")
    print(f"ctbot: median {np.median(tt):.2f} ms, p90 {np.percentile(tt, 90):.2f} ms, max {max(tt):.2f} ms (goal <= 20 ms); "
          f"correct **{100 * ok / n:.1f} %** (goal >= 99 %)")
    if n_base:
        # the plain method needs ~C(n,4)-scale samples here: time a budget of 20 samples and
        # extrapolate to the count RANSAC prescribes (stated as such)
        from ctbot.imaging.dicom import read_slice

        est = []
        for k, (p, truth) in enumerate(files[:n_base]):
            s = read_slice(p)
            xy = s.rc_to_slice(pb.detect_binary(s.pixels))
            t0 = time.perf_counter()
            pb.ransac_register(xy, design, rng=np.random.default_rng(k), max_samples=20)
            per_sample = (time.perf_counter() - t0) / 20
            est.append(per_sample * pb.ransac_samples(len(xy), len(design.rods)) * 1e3)
        print(f"paper method on the first {n_base}: {np.median(est) / 1e3:.0f} s per slice (timed on 20 RANSAC samples, "
              f"extrapolated to the {pb.ransac_samples(len(xy), len(design.rods))} samples its 99 % rule needs)")


# ---------------------------------------------------------------------------- C


def ruled_design(m, seed):
    """m rods as rulings of a hyperboloid in a 30 x 30 x 40 block (like ctbot-cube), seeded."""
    rng = np.random.default_rng(seed)
    for _ in range(100):
        a = 2 * np.pi * np.arange(m) / m + rng.uniform(-0.25, 0.25, m) * 2 * np.pi / m
        tw = np.radians(rng.uniform(90, 130, m))
        r = 11.0
        rods = [{"id": f"r{i}", "start": [15 + r * np.cos(a[i]), 15 + r * np.sin(a[i]), 0.0],
                 "end": [15 + r * np.cos(a[i] + tw[i]), 15 + r * np.sin(a[i] + tw[i]), 40.0]} for i in range(m)]
        d = design_from_dict({"name": f"ruled-{m}", "rods": rods, "body": {"origin": [0, 0, 0], "size": [30, 30, 40]}})
        from ctbot.fiducial.analysis import symmetries

        if not symmetries(d):
            return d
    return d


def synthetic_case(design, rng, n_out, sigma_px=0.02, spacing=0.5, fov=256.0):
    from scipy.spatial.transform import Rotation

    lo, size = design.body_box()
    for _ in range(100):
        tilt = np.radians(rng.uniform(0, 30))
        R = Rotation.from_euler("zyz", [rng.uniform(0, 2 * np.pi), tilt, rng.uniform(0, 2 * np.pi)]).as_matrix()
        c = design.centre().copy()
        c[2] = lo[2] + size[2] * rng.uniform(0.15, 0.85)
        X0, Y0 = rng.uniform(60, fov - 60, 2)
        F = np.eye(4)
        F[:3, :3] = R
        F[:3, 3] = c - X0 * R[:, 0] - Y0 * R[:, 1]
        xy, inside, _ = design.intersect_plane(F)
        if inside.sum() >= min(len(design.rods), 5):
            break
    pts = xy[inside] + rng.normal(0, sigma_px * spacing, (inside.sum(), 2))
    # outliers anywhere in the field of view, at least 3 mm from a rod spot (as the simulator does)
    out = []
    while len(out) < n_out:
        q = rng.uniform(5, fov - 5, 2)
        if np.min(np.linalg.norm(xy[inside] - q, axis=1)) > 3.0:
            out.append(q)
    allp = np.vstack([pts, np.reshape(out, (-1, 2))])
    perm = rng.permutation(len(allp))
    return allp[perm][:, ::-1] / spacing, invert(F)  # (row, col) px


def section_c(trials, design):
    print(f"\n## C. Scaling: spots only, outliers anywhere in a 256 mm field of view ({trials} poses per cell)")
    outs = [0, 10, 20, 40, 60]
    print("\nmedian / max time (ms), correct % — and the paper's hypothesis count C(n,4)·P(m,4) for scale")
    print("\n| rods \\ outliers | " + " | ".join(str(o) for o in outs) + " |")
    print("|---|" + "---|" * len(outs))
    for m in (4, 6, 8, 12):
        d = design if m == 6 else ruled_design(m, m)
        from ctbot.registration.match import design_tables

        design_tables(d)  # built once per design (cached): not part of the per-slice time
        cells = []
        for n_out in outs:
            rng = np.random.default_rng(100 * m + n_out)
            ts, ok = [], 0
            for _ in range(trials):
                rc, S = synthetic_case(d, rng, n_out)
                t0 = time.perf_counter()
                from ctbot.registration.result import QualityGate

                r = register_spots(rc, (0.5, 0.5), d, sigma_px=0.02, gate=QualityGate(min_rods=4, max_tre_mm=10))
                ts.append((time.perf_counter() - t0) * 1e3)
                if r.ok:
                    c = np.append(d.centre() + [0, 0, TARGET_MM], 1)
                    ok += np.linalg.norm((r.patient_T_fid - S) @ c) < 1.0
            n = len(rc)
            paper = math.comb(n, 4) * math.perm(m, 4)
            cells.append(f"{np.median(ts):.1f} / {max(ts):.0f}, {100 * ok / trials:.0f} % ({paper:.0e})")
        print(f"| {m} | " + " | ".join(cells) + " |")


# ---------------------------------------------------------------------------- D


def _safety_one(seed, design_name=None):
    from ctbot.imaging.simulate import simulate_slice

    d = builtin_design(design_name)
    rng = np.random.default_rng(seed)
    n_out = int(rng.integers(0, 41))
    nb = int(rng.integers(0, n_out + 1))
    nn = int(rng.integers(0, min(3, n_out - nb) + 1))
    nr = n_out - nb - nn
    miss = tuple(rng.choice(d.ids, int(rng.integers(0, 4)), replace=False))
    ct, truth = simulate_slice(d, seed=seed, n_blobs=nb, n_needles=nn, n_regions=min(nr, 4), missing_rods=miss)
    from ctbot.registration import register_slice

    r = register_slice(ct, d)
    err = None
    if r.ok:
        err = float(target_errors(d, r.patient_T_fid, truth.patient_T_fid, truth.patient_T_slice).max())
    return r.status, err, len(miss), r.timing_ms["total"]


def section_d(n, design_name=None):
    print(f"\n## D. Safety: {n} simulated slices, 0-40 clutter objects, 0-3 missing rods")
    with ProcessPoolExecutor(max_workers=min(2, os.cpu_count() or 1)) as ex:
        res = list(ex.map(partial(_safety_one, design_name=design_name), range(50000, 50000 + n), chunksize=8))
    st = {}
    for s, _, _, _ in res:
        st[s] = st.get(s, 0) + 1
    errs = [e for s, e, _, _ in res if s == "ok"]
    bad = sum(e > 2.0 for e in errs)
    by_miss = {}
    for s, e, k, _ in res:
        a = by_miss.setdefault(k, [0, 0])
        a[0] += 1
        a[1] += s == "ok"
    print(f"\nstatuses: {st}; ok by missing rods: " + ", ".join(f"{k} missing: {v[1]}/{v[0]}" for k, v in sorted(by_miss.items())))
    print(f"ok results with target error > 2 mm: **{bad}** (goal 0); largest error among ok: {max(errs):.3f} mm; "
          f"median {np.median(errs):.3f} mm; median time {np.median([t for *_, t in res]):.1f} ms")


# ---------------------------------------------------------------------------- E


def section_e():
    path = Path("/work/shared/data/zframe-mr/CoverTemplateMasked.nrrd")
    if not path.exists():
        path = Path(__file__).resolve().parents[2] / "shared/data/zframe-mr/CoverTemplateMasked.nrrd"
    if not path.exists():
        print("\n## E. Z-frame MR: data not found, skipped")
        return
    from ctbot.imaging.nrrd import read_nrrd_slices
    from ctbot.registration import register_slice

    from ctbot.registration.result import QualityGate

    d = builtin_design("zframe")
    sl = read_nrrd_slices(path)
    # 0.7 mm MR pixels: the default gate (99 % bound <= 2 mm at 80 mm) refuses every slice
    # (bounds 2.3-6.2 mm); the MR gate of tests/registration/test_zframe_mr.py, as a user
    # would set it with --max-tre99-mm, and the default gate's verdict beside it
    mr_gate = QualityGate(max_tre99_mm=6.0, max_tre_mm=2.5)
    print("\n## E. Real Z-frame MR (7 rods, 0.70 mm pixels, slices 2.4 mm apart), threshold 300, prior +z along the slice "
          "normal, gate loosened to max_tre99_mm=6, max_tre_mm=2.5")
    print("\n| slice | status | default gate | rods | RMS residual mm | predicted error at 80 mm (99 %) | frame centre (patient, mm) |")
    print("|---|---|---|---|---|---|---|")
    Ts = []
    for k in range(5, 12):
        plain = register_slice(sl[k], d, threshold=300, gate=mr_gate)
        r = register_slice(sl[k], d, threshold=300, prior_z="normal", gate=mr_gate)
        strict = register_slice(sl[k], d, threshold=300, prior_z="normal")
        c = (r.patient_T_fid @ np.append(d.centre(), 1))[:3] if r.ok else None
        if r.ok:
            Ts.append(r.patient_T_fid)
        print(f"| {k} | {r.status} (without prior: {plain.status}) | {strict.status} | {r.n_rods} | {fmt(r.rms_mm, 3)} | "
              f"{fmt(r.predicted_tre_mm)} ({fmt(r.predicted_tre99_mm)}) | {'-' if c is None else np.round(c, 2).tolist()} |")
    if not Ts:
        print("\nno slice ok: no agreement to measure")
        return
    T = np.array(Ts)
    c = (T @ np.append(d.centre(), 1))[:, :3]
    z = T[:, :3, 2]
    zm = z.mean(0) / np.linalg.norm(z.mean(0))
    print(f"\nagreement over {len(Ts)} ok slices: frame centre within **{np.linalg.norm(c - c.mean(0), axis=1).max():.2f} mm** "
          f"of the mean (std {np.sqrt(np.mean(np.sum((c - c.mean(0)) ** 2, 1))):.2f} mm), z axis within "
          f"**{np.degrees(np.arccos(np.clip(z @ zm, -1, 1))).max():.2f} deg**")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sample sizes (about a minute)")
    ap.add_argument("--sections", default="ABCDE")
    ap.add_argument("--design", default=None, help="built-in design of sections A, B, D and C's 6-rod row "
                    "(default: the default design, ctbot-facecube)")
    a = ap.parse_args(argv)
    q = a.quick
    design = builtin_design(a.design)
    print(f"# ctbot registration benchmark ({'quick' if q else 'full'}), design {design.name}, numpy {np.__version__}, "
          f"{os.cpu_count()} CPU(s), load average {os.getloadavg()[0]:.1f}")
    with tempfile.TemporaryDirectory() as root:
        if "A" in a.sections:
            section_a(design, 12 if q else 60, root, 3 if q else 10)
        if "B" in a.sections:
            section_b(design, 12 if q else 100, root, 1 if q else 3)
    if "C" in a.sections:
        section_c(4 if q else 20, design)
    if "D" in a.sections:
        section_d(120 if q else 1000, a.design)
    if "E" in a.sections:
        section_e()


if __name__ == "__main__":
    main()
