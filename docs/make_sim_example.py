"""Render docs/img/sim-example.png: a simulated slice with clutter, and a zoom on the fiducial.

Run: .venv/bin/python docs/make_sim_example.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ctbot.fiducial import builtin_design  # noqa: E402
from ctbot.imaging.simulate import simulate_slice  # noqa: E402


def main() -> None:
    ct, truth = simulate_slice(builtin_design(), seed=5, n_blobs=6, n_needles=3, n_regions=2,
                               pose_kwargs=dict(tilt_deg_max=30.0))
    fig, ax = plt.subplots(1, 2, figsize=(9, 4.6))
    ax[0].imshow(ct.pixels, cmap="gray", vmin=-250, vmax=450)
    rc = truth.spots_rc
    ax[0].plot(rc[:, 1], rc[:, 0], "r+", ms=5, label="rod spots (truth)")
    for o in truth.outliers:
        ax[0].plot(o["col"], o["row"], "cx", ms=5)
    ax[0].plot([], [], "cx", label="outliers (truth)")
    ax[0].legend(loc="lower right", fontsize=7)
    ax[0].set_title("512 x 512, 0.5 mm px, 1 mm slab, window 100/700 HU", fontsize=8)
    r0, c0 = rc.mean(axis=0)
    w = 40
    ax[1].imshow(ct.pixels, cmap="gray", vmin=-200, vmax=3071, interpolation="nearest")
    ax[1].set_xlim(c0 - w, c0 + w)
    ax[1].set_ylim(r0 + w, r0 - w)
    ax[1].plot(rc[:, 1], rc[:, 0], "r+", ms=9)
    for s in truth.spots:
        ax[1].annotate(s["rod"], (s["col"] + 2.5, s["row"] - 2.5), color="yellow", fontsize=8)
    ax[1].set_title("fiducial: six 1 mm rods in the plastic block, window to 3071 HU", fontsize=8)
    for a in ax:
        a.tick_params(labelsize=6)
    fig.tight_layout()
    out = Path(__file__).parent / "img" / "sim-example.png"
    out.parent.mkdir(exist_ok=True)
    fig.savefig(out, dpi=80)
    print(out)


if __name__ == "__main__":
    main()
