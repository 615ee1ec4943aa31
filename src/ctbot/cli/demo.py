"""``ctbot demo``: a whole simulated intervention on embedded defaults.

Starts ``ctbot robot-sim`` and ``ctbot serve`` (free ports, a temporary case store),
then a simulated scanner pushes a registration scan of the default fiducial (``ctbot-facecube``)
fiducial over DICOM C-STORE; the server registers it on arrival. The GUI URL is
printed. With ``--headless`` a script then does what the radiologist would: plans a
target, confirms the move, waits for the simulated robot to get there, declares the
needle inserted, pushes a simulated control scan with the needle where the robot put it
(the robot's own reported guide pose, needle at the planned depth), and prints the
error the server measured in the control scan beside the simulator's ground truth.
Without ``--headless`` the servers keep running until Ctrl+C (or SIGTERM), for the GUI.
However the demo ends (a signal, an error), it stops its children first: SIGTERM, then
SIGKILL after 5 s. Exit status 0 when stopped by a signal while serving, 128 + the
signal's number when a ``--headless`` run is cut short, 1 on an error.

``ctbot demo --offline`` is the former pipeline demo: simulate → DICOM → read → detect,
no servers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from ctbot.cli.procs import ChildGroup, ChildProcess, Interrupted, stop_on_signals


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="a simulated intervention: robot-sim + serve + scanner (--headless: scripted)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--headless", action="store_true", help="run the scripted run-through, print the error, exit")
    p.add_argument("--offline", action="store_true", help="the offline pipeline demo (no servers)")
    p.add_argument("--seed", type=int, default=7, help="simulation seed (default 7)")
    p.add_argument("--store", type=Path, default=None, help="case store (default: a new temporary directory)")
    p.add_argument("--port", type=int, default=8000, help="web GUI port (default 8000; 0 = any free)")
    p.add_argument("--slices", type=int, default=5, help="slices in the registration scan (default 5)")
    p.add_argument("--out", type=Path, default=None, help="keep the simulated files in this directory")
    p.add_argument("--json", action="store_true", help="print the result as JSON (headless/offline)")
    p.add_argument("--blobs", type=int, default=4, help="bright blobs (outliers) in the slices (default 4)")
    p.add_argument("--point-and-click", action="store_true",
                   help="headless: then the paper's experiment: click the needle tip and a target in the control "
                        "scan, the robot moves the needle by that displacement, a new control scan, the error")
    p.set_defaults(func=run)


# ---------------------------------------------------------------------------- scene


#: the simulated scanner's images: 320 x 320 pixels of 0.5 mm (a 160 mm field of view)
SCAN = {"shape": (320, 320), "pixel_spacing": (0.5, 0.5)}


def scene(seed: int) -> dict:
    """The demo's world: ``design``, ``patient_T_fid``, ``entry``, ``target`` (patient mm) and
    ``patient_T_slice`` (the scanner's central axial plane, z = 0, centred on the scene).

    The target is drawn in the robot's base frame (45-85 mm along the needle axis) until
    the plan is reachable and the fiducial, the entry and the target all lie inside the
    scanner's field of view.
    """
    import numpy as np

    from ctbot.fiducial import builtin_design
    from ctbot.planning.trajectory import plan_trajectory

    design = builtin_design()
    rng = np.random.default_rng(seed)
    # the robot lies on the anterior skin, needle axis (base z) pointing posterior (patient +y);
    # base y along patient -z (feet), so the fiducial's rods cross axial slices; tilted a little
    R0 = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])
    a, b = np.radians(rng.uniform(-8, 8, 2))
    Rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Rz = np.array([[np.cos(b), -np.sin(b), 0], [np.sin(b), np.cos(b), 0], [0, 0, 1]])
    patient_T_base = np.eye(4)
    patient_T_base[:3, :3] = Rz @ Rx @ R0
    patient_T_base[:3, 3] = [-40 + rng.uniform(-5, 5), -60 + rng.uniform(-5, 5), 0.0]
    patient_T_fid = patient_T_base @ design.base_T_fid
    # centre the fiducial's rods on the table position z = 0
    mid = 0.5 * (design.starts + design.ends).mean(0)
    patient_T_fid[2, 3] -= (patient_T_fid[:3, :3] @ mid + patient_T_fid[:3, 3])[2]
    patient_T_base = patient_T_fid @ np.linalg.inv(design.base_T_fid)
    to_p = lambda p: patient_T_base[:3, :3] @ p + patient_T_base[:3, 3]  # noqa: E731
    from ctbot.imaging.simulate import slice_geometry

    half = 0.5 * SCAN["shape"][0] * SCAN["pixel_spacing"][0] - 15.0
    fid_c = patient_T_fid[:3, :3] @ mid + patient_T_fid[:3, 3]
    cov = np.diag([1e-8] * 3 + [1e-4] * 3)
    for _ in range(500):
        target_base = np.array([rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(45, 85)])
        entry_base = np.array([0.3 * target_base[0], 0.3 * target_base[1], 2.0])
        e, t = to_p(entry_base), to_p(target_base)
        pts = np.array([fid_c, e, t])[:, :2]
        centre = 0.5 * (pts.min(0) + pts.max(0))
        if np.any(np.abs(pts - centre) > half):
            continue
        if plan_trajectory(e, t, patient_T_fid, cov, base_T_fid=design.base_T_fid, search_alternative=False):
            P = slice_geometry(SCAN["shape"], SCAN["pixel_spacing"], slice_z=0.0, centre_patient=tuple(centre))
            return {"design": design, "patient_T_fid": patient_T_fid, "entry": e, "target": t, "patient_T_slice": P}
    raise RuntimeError(f"seed {seed}: no reachable target inside the field of view; try another seed")


def control_slice_geometry(tip, direction, shape=SCAN["shape"], spacing=SCAN["pixel_spacing"]):
    """``patient_T_slice`` of a plane containing the needle axis, the tip in the image's right half."""
    import numpy as np

    d = np.asarray(direction, float) / np.linalg.norm(direction)
    ref = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    y = ref - ref.dot(d) * d
    y /= np.linalg.norm(y)
    z = np.cross(d, y)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = d, y, z
    T[:3, 3] = np.asarray(tip, float) - 0.7 * shape[1] * spacing[1] * d - 0.5 * shape[0] * spacing[0] * y
    return T


# ---------------------------------------------------------------------------- processes


def start_servers(store: Path, *, port: int = 0, token: str | None = None, group: ChildGroup | None = None,
                  serve_args: tuple = ()):
    """Start ``ctbot robot-sim`` and ``ctbot serve``; returns (sim, serve, info dict).

    Both are :class:`~ctbot.cli.procs.ChildProcess` es (of ``group`` if given): ``stop()`` them.
    ``serve_args``: more ``ctbot serve`` options.
    """
    import secrets

    token = token or secrets.token_urlsafe(24)
    start = group.start if group is not None else ChildProcess
    sim = start(["robot-sim", "--port", "0"], r"listening on ([\d.]+):(\d+)")
    robot = f"{sim.match.group(1)}:{sim.match.group(2)}"
    env = {**os.environ, "CTBOT_TOKEN": token}
    try:
        srv = start(["serve", "--store", str(store), "--port", str(port), "--dicom-port", "0", "--robot", robot,
                     *serve_args],
                    r"ready web=([\d.]+:\d+) dicom=([\d.]+):(\d+)", env=env)
    except BaseException:
        sim.stop()
        raise
    info = {"web": f"http://{srv.match.group(1)}", "dicom_host": srv.match.group(2),
            "dicom_port": int(srv.match.group(3)), "token": token, "robot": robot,
            "gui": f"http://{srv.match.group(1)}/#token={token}"}
    return sim, srv, info


class ApiError(RuntimeError):
    """An HTTP error answer: ``status`` and the server's JSON ``body`` (or its text)."""

    def __init__(self, method: str, path: str, status: int, text: str):
        try:
            self.body = json.loads(text)
        except ValueError:
            self.body = text
        self.status = status
        super().__init__(f"{method} {path}: HTTP {status}: {text[:300]}")


class Api:
    """Tiny JSON client of the server (stdlib only); HTTP errors raise :class:`ApiError`."""

    def __init__(self, base: str, token: str):
        self.base, self.token = base, token

    def __call__(self, method: str, path: str, body=None):
        import urllib.error
        import urllib.request

        req = urllib.request.Request(self.base + path, method=method,
                                     data=None if body is None else json.dumps(body).encode(),
                                     headers={"Authorization": f"Bearer {self.token}",
                                              "Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=30) as r:
                return json.loads(r.read())
        except urllib.error.HTTPError as e:
            raise ApiError(method, path, e.code, e.read().decode()) from None

    def wait(self, pred, what: str, timeout: float = 60.0, every: float = 0.1):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            out = pred()
            if out:
                return out
            time.sleep(every)
        raise RuntimeError(f"timed out waiting for {what}")


# ---------------------------------------------------------------------------- run-through


def push_registration_scan(info: dict, out_dir: Path, seed: int, n_slices: int, blobs: int = 4):
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series
    from ctbot.net.dicom_scp import send_files

    sc = scene(seed)
    vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=n_slices, spacing_mm=1.0, seed=seed,
                          n_blobs=blobs, supersample=3, patient_T_slice=sc["patient_T_slice"], **SCAN)
    paths = write_series(vol, out_dir / "registration-scan")
    st = send_files(paths, info["dicom_host"], info["dicom_port"])
    return {"paths": paths, "statuses": st, "patient_T_fid": sc["patient_T_fid"], "entry": sc["entry"],
            "target": sc["target"]}


def run_through(info: dict, out_dir: Path, seed: int = 7, n_slices: int = 5, blobs: int = 4, log=print,
                accept: bool = True) -> dict:
    """The scripted intervention against running servers; returns the result dict.

    ``accept=False`` leaves the case in ``control_scan`` (for :func:`run_point_and_click`)
    and adds the context it needs under ``"_world"``.
    """
    import numpy as np

    api = Api(info["web"], info["token"])
    t0 = time.perf_counter()
    reg = push_registration_scan(info, out_dir, seed, n_slices, blobs)
    if any(s != 0 for s in reg["statuses"]):
        raise RuntimeError(f"the scanner's C-STORE statuses: {reg['statuses']}")
    log(f"scanner: {len(reg['paths'])} slices sent over C-STORE, all acknowledged")
    case_id = api.wait(lambda: api("GET", "/api/status")["active_case"], "a case")
    view = api.wait(lambda: (lambda v: v if v["case"]["phase"] == "planning" and v["n_registered"] == v["n_instances"]
                             else None)(api("GET", f"/api/cases/{case_id}")), "the registration")

    def series_done():  # the series registered jointly (or tried: a joint_registration event)
        v = api("GET", f"/api/cases/{case_id}")
        if (v["case"]["data"].get("registration") or {}).get("joint"):
            return v
        return v if any(e["kind"] == "joint_registration" for e in api("GET", f"/api/cases/{case_id}/events")) else None

    try:
        view = api.wait(series_done, "the joint registration of the series", timeout=30.0)
    except RuntimeError:
        log("the series was not registered jointly in time: planning on its best slice")
    r = view["case"]["data"]["registration"]
    if r.get("joint"):
        log(f"registration: joint, {r['joint']['n_slices']} of {r['joint']['n_inputs']} slices of the series")
    E = np.asarray(r["patient_T_fid"]) @ np.linalg.inv(reg["patient_T_fid"])
    reg_err_target = float(np.linalg.norm(E[:3, :3] @ reg["target"] + E[:3, 3] - reg["target"]))
    log(f"registration: {r['n_rods']} rods, residual {r['rms_residual_px']:.3f} px, predicted error at 80 mm "
        f"{r['predicted_tre_mm']:.3f} mm (registration error at the target vs. the simulator's truth: "
        f"{reg_err_target:.3f} mm)")
    log(f"GUI: {info['gui']}")
    plan = api("POST", f"/api/cases/{case_id}/plan",
               {"entry": {"patient": list(map(float, reg["entry"]))}, "target": {"patient": list(map(float, reg["target"]))}})
    if plan["status"] != "ok":
        raise RuntimeError(f"the demo plan is not reachable: {plan['reason']}")
    log(f"plan {plan['plan_id']}: insertion depth {plan['insertion_depth_mm']:.1f} mm, predicted error at the target "
        f"{plan['predicted_error']['rms_mm']:.2f} mm RMS")
    view = _confirm_and_move(api, case_id, plan, "move", "the robot to reach the target", log)
    T_guide = np.asarray(view["case"]["data"]["position"]["patient_T_guide"], float)
    log(f"robot at the target: guide exit at {np.round(T_guide[:3, 3], 2).tolist()} mm (patient)")
    api("POST", f"/api/cases/{case_id}/event/begin_control")
    # the needle where the robot really put it: the robot reports its guide pose through the
    # *estimated* registration; in the simulated world the guide is at true_T_est @ reported
    true_T_est = np.asarray(reg["patient_T_fid"]) @ np.linalg.inv(np.asarray(r["patient_T_fid"], float))
    T_guide = true_T_est @ T_guide
    exit_p, d = T_guide[:3, 3], T_guide[:3, 2]
    tip_true = exit_p + plan["insertion_depth_mm"] * d
    cpath, ctl = _control_scan(info, api, case_id, reg, exit_p, tip_true, seed + 1, out_dir / "control-scan.dcm",
                               _study_of(reg["paths"][0]))
    true_err = float(np.linalg.norm(tip_true - np.asarray(reg["target"])))
    if accept:
        api("POST", f"/api/cases/{case_id}/event/accept")
    result = {"case_id": case_id, "gui": info["gui"],
              "registration": {**{k: r[k] for k in ("n_rods", "rms_residual_px", "predicted_tre_mm")},
                               "joint_slices": (r.get("joint") or {}).get("n_slices")},
              "registration_error_at_target_mm": round(reg_err_target, 4), "plan_id": plan["plan_id"], "insertion_depth_mm": plan["insertion_depth_mm"],
              "predicted_error_rms_mm": plan["predicted_error"]["rms_mm"],
              "measured_tip_error_mm": ctl["tip_error_mm"], "measured_lateral_error_mm": ctl["lateral_error_mm"],
              "measured_depth_error_mm": ctl["depth_error_mm"], "true_tip_error_mm": round(true_err, 4),
              "tip_measurement_error_mm": round(float(np.linalg.norm(np.asarray(ctl["tip_patient"]) - tip_true)), 4),
              "elapsed_s": round(time.perf_counter() - t0, 2)}
    log(f"control scan: needle tip {ctl['tip_error_mm']:.2f} mm from the target (lateral {ctl['lateral_error_mm']:.2f} mm, "
        f"depth {ctl['depth_error_mm']:+.2f} mm); simulator truth {true_err:.2f} mm")
    log(f"FINAL ERROR TO TARGET: {ctl['tip_error_mm']:.2f} mm (measured in the control scan)")
    if not accept:
        result["_world"] = {"api": api, "reg": reg, "true_T_est": true_T_est, "tip_true": tip_true,
                            "control_uid": ctl.get("sop_instance_uid") or _uid_of(cpath), "control": ctl, "study_uid": _study_of(reg["paths"][0])}
    return result


def _confirm_and_move(api, case_id: str, plan: dict, what: str, waiting_for: str, log) -> dict:
    """The operator confirms ``plan`` exactly as shown (its digest and the view's confirmation
    epoch); wait until the robot has made the move (phase ``insertion``); the case view."""
    motion = api("GET", f"/api/cases/{case_id}")["motion"]
    if not motion["confirmable"]:
        raise RuntimeError(f"the move cannot be confirmed: {'; '.join(motion['blocked'])}")
    api("POST", f"/api/cases/{case_id}/confirm", {"digest": plan["digest"], "epoch": motion["epoch"]})
    log(f"operator confirmed the {what}; robot moving...")
    view = api.wait(lambda: (lambda v: v if v["case"]["phase"] in ("insertion", "planning", "emergency_stop") else None)(
        api("GET", f"/api/cases/{case_id}")), waiting_for, timeout=60)
    if view["case"]["phase"] != "insertion":
        raise RuntimeError(f"the move did not complete: phase {view['case']['phase']}")
    return view


def needle_control_slice(design, patient_T_fid, exit_p, tip, seed: int):
    """A simulated control slice along a needle from the guide exit ``exit_p`` to ``tip``
    (true patient mm), the fiducial at ``patient_T_fid``: ``(CTSlice, truth)``."""
    import numpy as np

    from ctbot.imaging.simulate import simulate_slice

    exit_p, tip = np.asarray(exit_p, float), np.asarray(tip, float)
    d = (tip - exit_p) / np.linalg.norm(tip - exit_p)
    return simulate_slice(design, patient_T_fid, patient_T_slice=control_slice_geometry(tip, d), seed=seed,
                          supersample=3, **SCAN, needle={"tip": tip.tolist(), "entry": exit_p.tolist(), "shaft_mm": 10.0},
                          pose_kwargs=None)


def _control_scan(info: dict, api, case_id: str, reg: dict, exit_p, tip, seed: int, path: Path, study_uid: str):
    """A control slice along the needle (guide exit ``exit_p`` to ``tip``, true patient mm),
    written to ``path``, sent over C-STORE; waits for the server's measurement: ``(path, control)``."""
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.net.dicom_scp import send_files

    ct, truth = needle_control_slice(reg_design(), reg["patient_T_fid"], exit_p, tip, seed)
    cpath = write_dicom(ct, path, truth=truth, study_uid=study_uid)
    st = send_files([cpath], info["dicom_host"], info["dicom_port"])
    if st != [0]:
        raise RuntimeError(f"control scan C-STORE status {st}")
    view = api.wait(lambda: (lambda v: v if v["case"]["data"].get("control") else None)(
        api("GET", f"/api/cases/{case_id}")), "the control-scan measurement")
    ctl = view["case"]["data"]["control"]
    if ctl["status"] != "ok":
        raise RuntimeError(f"needle not measured: {ctl['reason']}")
    return cpath, ctl


#: the demo's point-and-click move, in the control slice's plane: sideways and a little back
#: (the paper's was [25, 3, -7] mm in the robot's frame)
CLICK_MOVE_MM = {"lateral": 20.0, "along": -5.0}


def run_point_and_click(info: dict, out_dir: Path, seed: int = 7, n_slices: int = 5, blobs: int = 4,
                        log=print) -> dict:
    """The CT-Bot paper's experiment (§4.3) against running servers.

    A needle placed by the robot (:func:`run_through`, case left in ``control_scan``); the
    scan that shows it; a click on its tip (the detected tip's pixel, rounded as a mouse
    click is) and on a target in the same image; the displacement planned, confirmed as
    shown, executed by the robot; a control scan of the needle where it went; the error
    to the clicked target, measured and true.
    """
    import numpy as np

    first = run_through(info, out_dir, seed=seed, n_slices=n_slices, blobs=blobs, log=log, accept=False)
    w = first.pop("_world")
    api, reg, ctl = w["api"], w["reg"], w["control"]
    case_id = first["case_id"]
    api("POST", f"/api/cases/{case_id}/event/replan")
    # the clicks, on the control image: the tip where the needle ends, the target beside it
    uid, frame = w["control_uid"], int(ctl.get("frame", 0))
    geo = api("GET", f"/api/instances/{uid}?frame={frame}")
    rc_tip = np.round(np.asarray(ctl["tip_rc"], float))
    T = np.asarray(geo["patient_T_slice"], float)
    sp = np.asarray(geo["pixel_spacing"], float)
    axis = np.asarray(ctl["axis_patient"], float)
    lat = np.cross(T[:3, 2], axis)
    lat /= np.linalg.norm(lat)
    move = CLICK_MOVE_MM["lateral"] * lat + CLICK_MOVE_MM["along"] * axis
    drc = np.array([move @ T[:3, 1] / sp[0], move @ T[:3, 0] / sp[1]])
    rc_target = np.round(rc_tip + drc)
    click = lambda rc: {"sop_instance_uid": uid, "frame": frame, "row": float(rc[0]), "col": float(rc[1])}  # noqa: E731
    log(f"clicks on the control image: needle tip at pixel {rc_tip.tolist()}, target at {rc_target.tolist()}")
    plan = api("POST", f"/api/cases/{case_id}/displacement", {"tip": click(rc_tip), "target": click(rc_target)})
    if plan["status"] != "ok":
        raise RuntimeError(f"the displacement cannot be executed: {plan['reason']}")
    dd = plan["displacement"]
    log(f"displacement {plan['plan_id']}: {dd['distance_mm']:.1f} mm, in the robot's frame "
        f"{np.round(dd['delta_base_mm'], 2).tolist()} mm; predicted error {plan['predicted_error']['rms_mm']:.2f} mm "
        f"RMS ({plan['predicted_error']['bound_mm']:.2f} mm at 95 %)")
    view = _confirm_and_move(api, case_id, plan, "displacement", "the robot to make the move", log)
    api("POST", f"/api/cases/{case_id}/event/begin_control")
    G = w["true_T_est"] @ np.asarray(view["case"]["data"]["position"]["patient_T_guide"], float)
    exit_p, d = G[:3, 3], G[:3, 2]
    tip_true = exit_p + plan["insertion_depth_mm"] * d  # the needle driver inserts to the new depth
    target_clicked = np.asarray(dd["target_patient"], float)  # the image's patient frame is the truth
    _, ctl2 = _control_scan(info, api, case_id, reg, exit_p, tip_true, seed + 1001, out_dir / "control-scan-2.dcm",
                            w["study_uid"])
    true_err = float(np.linalg.norm(tip_true - target_clicked))
    api("POST", f"/api/cases/{case_id}/event/accept")
    log(f"control scan: needle tip {ctl2['tip_error_mm']:.2f} mm from the clicked target (simulator truth "
        f"{true_err:.2f} mm; predicted {plan['predicted_error']['bound_mm']:.2f} mm at 95 %)")
    log(f"POINT-AND-CLICK ERROR: {ctl2['tip_error_mm']:.2f} mm (measured in the control scan; the paper: < 1 mm)")
    return {**first, "displacement": {"plan_id": plan["plan_id"], "delta_base_mm": dd["delta_base_mm"],
                                      "distance_mm": dd["distance_mm"],
                                      "predicted_rms_mm": plan["predicted_error"]["rms_mm"],
                                      "predicted_bound_mm": plan["predicted_error"]["bound_mm"],
                                      "measured_tip_error_mm": ctl2["tip_error_mm"],
                                      "true_tip_error_mm": round(true_err, 4)}}


def _uid_of(path) -> str:
    import pydicom

    return str(pydicom.dcmread(path, stop_before_pixels=True).SOPInstanceUID)


def reg_design():
    from ctbot.fiducial import builtin_design

    return builtin_design()


def _study_of(path) -> str:
    from pydicom import dcmread

    return str(dcmread(path, stop_before_pixels=True).StudyInstanceUID)


def run(args: argparse.Namespace) -> int:
    if args.offline:
        return _offline(args)
    tmp = None
    store = args.store
    if store is None:
        tmp = tempfile.mkdtemp(prefix="ctbot-demo-")
        store = Path(tmp) / "store"
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="ctbot-demo-files-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    log = (lambda *a: print(*a, file=sys.stderr)) if args.json else print
    # SIGTERM, SIGINT (Ctrl+C) and SIGHUP raise Interrupted: the children are stopped
    # (SIGTERM, then SIGKILL after a grace period) whichever way this block is left
    with stop_on_signals():
        try:
            with ChildGroup() as kids:
                sim, srv, info = start_servers(store, port=0 if args.headless or args.point_and_click else args.port,
                                               group=kids)
                if args.headless or args.point_and_click:
                    run = run_point_and_click if args.point_and_click else run_through
                    res = run(info, out_dir, seed=args.seed, n_slices=args.slices, blobs=args.blobs, log=log)
                    if args.json:
                        print(json.dumps(res))
                    return 0
                push_registration_scan(info, out_dir, args.seed, args.slices, args.blobs)
                print(f"ctbot demo: registration scan sent. Open the GUI: {info['gui']}", flush=True)
                print(f"ctbot demo: Ctrl+C to stop (servers: robot-sim pid {sim.pid}, serve pid {srv.pid})", flush=True)
                gone = kids.wait_any()
                print(f"ctbot demo: error: ctbot {gone.name} exited unexpectedly (status {gone.returncode}); "
                      "stopping", file=sys.stderr)
                return 1
        except Interrupted as e:
            # the servers were the point of the interactive demo: stopping them is its normal end;
            # a scripted run cut short did not complete (128 + the signal's number)
            print(f"ctbot demo: {e.name}: servers stopped", file=sys.stderr, flush=True)
            return 0 if not (args.headless or args.point_and_click) else 128 + e.signum
        except (RuntimeError, OSError) as e:
            print(f"ctbot demo: error: {e} (servers stopped)", file=sys.stderr, flush=True)
            return 1


# ---------------------------------------------------------------------------- offline demo


def _offline(args: argparse.Namespace) -> int:
    import numpy as np

    from ctbot.fiducial import builtin_design
    from ctbot.imaging.detect import detect_spots
    from ctbot.imaging.dicom import read_slice
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.imaging.simulate import simulate_slice

    design = builtin_design()
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="ctbot-demo-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    ct, truth = simulate_slice(design, seed=args.seed, n_blobs=args.blobs, n_needles=1)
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
    result = {"dicom": str(path), "read_ms": round((t1 - t0) * 1e3, 2), "detect_ms": round((t2 - t1) * 1e3, 2),
              "spots": [{"row": round(float(r), 3), "col": round(float(c), 3)} for r, c in spots.rc_img],
              "rods_found": {rod: {"spot": j, "error_px": round(e, 4)} for rod, (j, e) in found.items()},
              "outliers_in_slice": len(truth.outliers)}
    if args.json:
        print(json.dumps(result))
        return 0
    print(f"read {path.name}: {slc.shape[1]}x{slc.shape[0]} px, {result['read_ms']} ms; "
          f"detected {len(spots)} spots in {result['detect_ms']} ms ({len(truth.spots)} rods cut)")
    for rod, (j, e) in sorted(found.items()):
        r, c = spots.rc_img[j]
        print(f"  rod {rod}: spot at (row {r:8.3f}, col {c:8.3f}), {e:.3f} px from the truth")
    return 0
