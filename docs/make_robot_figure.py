"""Draw docs/img/robot.png: the 5-DOF positioner from its geometry file.

    .venv/bin/python docs/make_robot_figure.py [--geometry FILE] [--out docs/img/robot.png]

(a) top view of both five-bar stages at a tilted pose; (b) side view (base x-z plane):
stages, guide line, extension, exit plane, needle to a target; (c) reachable needle
directions at the central entry point (max tilt per azimuth); (d) inverse condition
number over entry points for a vertical needle (white: unreachable).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ctbot.robot import direction_cone, fk, ik, ik_batch, load_geometry, singularity_measure  # noqa: E402
from ctbot.robot.kinematics import _fivebar_fk, _to_base  # noqa: E402


def stage_points(geom, q):
    out = []
    for s, st in enumerate(geom.stages):
        th = q[None, 2 * s : 2 * s + 2]
        P, E = _fivebar_fk(st, th)
        A = st.pivots
        out.append((_to_base(st, A), _to_base(st, E[0]), _to_base(st, P)[0], st))
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--geometry", default=None)
    ap.add_argument("--out", default=str(Path(__file__).parent / "img" / "robot.png"))
    a = ap.parse_args()
    g = load_geometry(a.geometry)
    d = np.array([0.35, 0.15, 1.0])
    d /= np.linalg.norm(d)
    entry = np.array([6.0, -4.0, g.guide_exit_z])
    q = ik(g, entry, d)
    e, dd = fk(g, q)
    depth = 70.0
    colors = ["tab:blue", "tab:orange"]

    fig, ax = plt.subplots(2, 2, figsize=(12, 11))
    # (a) top view
    A0 = ax[0, 0]
    for (A, E, P, st), c in zip(stage_points(g, q), colors):
        for i in range(2):
            A0.plot([A[i, 0], E[i, 0], P[0]], [A[i, 1], E[i, 1], P[1]], "-o", color=c, lw=3 if st is g.lower else 2,
                    ms=5, label=f"{st.name} stage (z = {st.z:.0f} mm)" if i == 0 else None)
        A0.plot(*A.T, "ks", ms=8)
    A0.plot([entry[0]], [entry[1]], "r*", ms=14, label="guide exit point")
    A0.set_title("(a) top view (base x-y), tilted guide; squares = actuated pivots")
    A0.set_aspect("equal")
    A0.legend(loc="upper right", fontsize=8)
    A0.set_xlabel("x base (mm)")
    A0.set_ylabel("y base (mm)")
    A0.grid(alpha=0.3)
    # (b) side view x-z (z into the patient, drawn downwards)
    A1 = ax[0, 1]
    pts = stage_points(g, q)
    Pl = np.r_[pts[0][2], g.lower.z]
    Pu = np.r_[pts[1][2], g.upper.z]
    for st, c in zip(g.stages, colors):
        A1.axhline(st.z, color=c, ls="--", lw=1)
        A1.text(-95, st.z - 2, f"{st.name} stage plane", color=c, fontsize=8)
    A1.axhline(0, color="peru", lw=2)
    A1.text(-95, 3, "skin / base plane (z = 0)", color="peru", fontsize=8)
    A1.axhline(g.guide_exit_z, color="gray", ls=":", lw=1)
    A1.plot([Pu[0] - 15 * dd[0], e[0]], [Pu[2] - 15 * dd[2], e[2]], color="k", lw=6, alpha=0.35, label="needle guide")
    A1.plot([Pl[0], e[0]], [Pl[2], e[2]], color="tab:green", lw=4, label=f"extension e = {q[4]:.1f} mm")
    A1.plot([e[0], e[0] + depth * dd[0]], [e[2], e[2] + depth * dd[2]], color="tab:red", lw=1.5,
            label=f"needle, depth {depth:.0f} mm")
    A1.plot([Pl[0], Pu[0]], [Pl[2], Pu[2]], "o", color="k")
    A1.annotate("spherical joint (guide fixed)", Pl[[0, 2]], xytext=(20, -52), fontsize=8, arrowprops={"arrowstyle": "->"})
    A1.annotate("spherical + sliding joint", Pu[[0, 2]], xytext=(25, -92), fontsize=8, arrowprops={"arrowstyle": "->"})
    A1.set_ylim(90, -110)
    A1.set_xlim(-100, 100)
    A1.set_aspect("equal")
    A1.set_xlabel("x base (mm)")
    A1.set_ylabel("z base (mm), into the patient")
    A1.set_title("(b) side view: the guide line through the two stage joints")
    A1.legend(loc="lower left", fontsize=8)
    # (c) direction cone
    A2 = fig.add_subplot(2, 2, 3, projection="polar")
    ax[1, 0].remove()
    cone = direction_cone(g, [0.0, 0.0, g.guide_exit_z], n_azimuth=72, resolution_deg=0.25)
    az = np.r_[cone.azimuth, cone.azimuth[:1]]
    mt = np.degrees(np.r_[cone.max_tilt, cone.max_tilt[:1]])
    A2.fill(az, mt, alpha=0.3)
    A2.plot(az, mt)
    A2.set_rmax(np.degrees(g.max_tilt) + 5)
    A2.set_title(f"(c) reachable tilt (deg) per azimuth at the central entry\n"
                 f"half angle {cone.half_angle_deg:.1f} deg (joint cone limit {np.degrees(g.max_tilt):.0f} deg)",
                 fontsize=10)
    # (d) conditioning map, vertical needle
    A3 = ax[1, 1]
    xs = np.linspace(-70, 70, 141)
    X, Y = np.meshgrid(xs, xs)
    P = np.c_[X.ravel(), Y.ravel(), np.full(X.size, g.guide_exit_z)]
    res = ik_batch(g, P, np.broadcast_to([0.0, 0.0, 1.0], P.shape))
    K = np.full(X.size, np.nan)
    K[res.ok] = singularity_measure(g, res.q[res.ok])
    im = A3.pcolormesh(X, Y, K.reshape(X.shape), shading="auto", cmap="viridis", vmin=0, vmax=1)
    fig.colorbar(im, ax=A3, label="inverse condition number (min of both stages)")
    A3.set_aspect("equal")
    A3.set_title("(d) reachable exit points for a vertical needle")
    A3.set_xlabel("x base (mm)")
    A3.set_ylabel("y base (mm)")
    fig.suptitle(f"ctbot robot '{g.name}': two stacked five-bar stages + telescopic guide (5 DOF)")
    fig.tight_layout()
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(a.out, dpi=90)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
