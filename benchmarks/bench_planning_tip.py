"""Why the series-mode tip estimator's 95th percentile is worse than the baseline's.

    .venv/bin/python benchmarks/bench_planning_tip.py [N]      # N seeded cases (default 50)

Runs the series cases of ``bench_planning.py`` (``run_case(seed, mode="series")``, the
same seeds) and, for each, splits the tip estimate's error along the fitted needle axis
and across it. In series mode the tip is placed in the last slab that shows the needle at
``cross + h (2 rho - 1) axis``: ``cross`` the axis' crossing of that slice's centre plane,
``h`` half the slab's length along the needle, ``rho`` the slab's metal "excess" over the
median of the full slabs' (``needle.detect_needle``). The script recovers ``rho`` from the
estimate and the ``rho`` the true tip would need, and fits how the one follows the other.
"""

import sys

import numpy as np

import ctbot.imaging.simulate as sim
import ctbot.planning.simulated_placement as sp


def main(n: int = 50) -> None:
    cap = {}
    series, detect = sim.simulate_series, sp.detect_needle

    def series_spy(*a, **k):  # the true needle (tip) of the case
        cap["needle"] = k.get("needle")
        return series(*a, **k)

    def detect_spy(*a, **k):  # the observation and the control slices
        cap["obs"], cap["slices"] = detect(*a, **k), a[0]
        return cap["obs"]

    sim.simulate_series, sp.detect_needle = series_spy, detect_spy
    rows = []
    try:
        for s in range(n):
            cap.clear()
            c = sp.run_case(s, mode="series")
            obs = cap.get("obs")
            if c.get("reported_total_mm") is None or obs is None or obs.kind != "series":
                continue
            tip, ax, sl = cap["needle"]["tip"], obs.axis_patient, cap["slices"]
            nrm = sl[0].patient_T_slice[:3, 2]
            e = obs.tip_patient - tip
            k = int(np.argmin([abs((obs.tip_patient - x.patient_T_slice[:3, 3]) @ nrm) for x in sl]))
            an = float(ax @ nrm)
            h = sl[k].slice_thickness / (2 * max(abs(an), 0.2))
            cross = obs.tip_patient - ((obs.tip_patient - sl[k].patient_T_slice[:3, 3]) @ nrm) / an * ax
            rho_est = float(((obs.tip_patient - cross) @ ax + h) / (2 * h))
            rho_true = float(((tip - cross) @ ax + h) / (2 * h))
            rows.append((s, c["tip_detection_error_mm"], c["baseline_tip_error_mm"], float(e @ ax),
                         float(np.linalg.norm(e - (e @ ax) * ax)), rho_est, rho_true, h))
    finally:
        sim.simulate_series, sp.detect_needle = series, detect
    r = np.array([x[1:] for x in rows])
    tip_e, base_e, along, lateral, rho_e, rho_t, h = r.T
    print(f"series cases with a series tip: {len(rows)} of {n}")
    print(f"tip error        median {np.median(tip_e):.3f} mm, p95 {np.percentile(tip_e, 95):.3f} mm")
    print(f"baseline error   median {np.median(base_e):.3f} mm, p95 {np.percentile(base_e, 95):.3f} mm "
          f"(tip worse than baseline in {int((tip_e > base_e).sum())})")
    print(f"along the axis   mean {along.mean():+.3f} mm (- : short of the tip), |.| p95 {np.percentile(abs(along), 95):.3f} mm")
    print(f"across the axis  median {np.median(lateral):.3f} mm, p95 {np.percentile(lateral, 95):.3f} mm")
    # the along-axis error is 2 h (rho_est - rho_true) exactly; the question is how rho_est
    # follows rho_true. An excess summed above the threshold over pixels above it reads
    # (f - beta) / (1 - beta) for a fill fraction f (beta: the threshold's share of the
    # full slab's contrast): slope > 1, intercept < 0. An excess linear in f: slope 1, 0.
    inside = (rho_t > 0) & (rho_t < 1)
    slope, icpt = np.polyfit(rho_t[inside], rho_e[inside], 1)
    print(f"rho_est - rho_true: mean {np.mean(rho_e - rho_t):+.3f}; rho_est = {slope:.2f} rho_true {icpt:+.2f} "
          f"(least squares over the {int(inside.sum())} tips inside the slab called last; "
          f"beta = {1 - 1 / slope:.2f} from the slope, {-icpt / slope:.2f} from the intercept)")
    print("\nworst five (seed, tip error, baseline error, along, across, rho_est, rho_true, h mm):")
    for x in sorted(rows, key=lambda x: -x[1])[:5]:
        print("  " + ", ".join(f"{v:.2f}" if isinstance(v, float) else str(v) for v in x))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 50)
