"""Planning benchmark: control-scan tip detection accuracy and end-to-end placement error.

Runs seeded end-to-end cases (ctbot.planning.simulated_placement.run_case): simulated registration
slice → real registration → plan → kinematic robot + drawn robot error → simulated control
scan → needle detection → error report. Prints, per control-scan mode, the tip detection
error (vs simulator truth), the true and reported placement errors, and how often they fall
within the predicted 95 % bound; the baseline in the same run is the naive "tip = last
bright voxel" reading (the far end of the thresholded needle). The estimator beats it at the
median in both modes; in series mode not at the 95th percentile: its partial-volume reading
of the last slab falls short of the tip (``bench_planning_tip.py`` measures why).

    .venv/bin/python benchmarks/bench_planning.py [N]
"""

import sys
import time

import numpy as np

from ctbot.planning.simulated_placement import run_case


def main(n: int = 40) -> None:
    for mode in ("series", "line"):
        t0 = time.perf_counter()
        cases = [run_case(s, mode=mode) for s in range(n)]
        dt = time.perf_counter() - t0
        done = [c for c in cases if c.get("reported_total_mm") is not None]
        tip = np.array([c["tip_detection_error_mm"] for c in done])
        base = np.array([c["baseline_tip_error_mm"] for c in done])
        true = np.array([c["true_error_mm"] for c in done])
        rep = np.array([c["reported_total_mm"] for c in done])
        pred = np.array([c["predicted_rms_mm"] for c in done])
        print(f"mode={mode}: {len(done)}/{n} cases completed, needle not found in {sum(c.get('found') is False for c in cases)} ({dt / n * 1e3:.0f} ms per case)")
        print(f"  tip detection error  median {np.median(tip):.3f} mm, 95th pct {np.percentile(tip, 95):.3f} mm, max {tip.max():.3f} mm")
        print(f"  baseline (farthest metal pixel) median {np.median(base):.3f} mm, 95th pct {np.percentile(base, 95):.3f} mm")
        print(f"  true placement error median {np.median(true):.3f} mm, RMS {np.sqrt(np.mean(true**2)):.3f} mm "
              f"(predicted RMS {np.sqrt(np.mean(pred**2)):.3f} mm)")
        print(f"  reported error       median {np.median(rep):.3f} mm, RMS {np.sqrt(np.mean(rep**2)):.3f} mm")
        print(f"  true within predicted 95% bound: {np.mean([c['true_within_bound'] for c in done]):.1%}; "
              f"reported within bound (+ measurement): {np.mean([c['reported_within_bound'] for c in done]):.1%}")


if __name__ == "__main__":
    # bench_planning.py [N] [--quick]: N seeded cases per mode (default 40; 8 with --quick)
    args = [a for a in sys.argv[1:] if a != "--quick"]
    main(int(args[0]) if args else (8 if "--quick" in sys.argv[1:] else 40))
