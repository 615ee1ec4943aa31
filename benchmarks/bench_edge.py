"""The DICOM edge, end to end: from a C-STORE to the pose on a GUI client's WebSocket.

A real ``ctbot serve`` (subprocess, durable store, registration worker, robot simulator)
and a real WebSocket client authenticated as the GUI is (first message). A pynetdicom
scanner on one association sends slices of a simulated registration series (512², the
fiducial in every slice); for each slice the time is taken just before its C-STORE
request is sent and again when the server's ``registration`` event for that SOP Instance
reaches the client — what a radiologist waits for: its first result (with the lazy
re-measurement, a provisional one for most slices). A series' time is until every slice
has its result and the case's registration (always a final, re-measured one) has reached
the client; the table gives too when the case's registration was first set, last replaced
by a slice's, and replaced by the series' joint registration (the run waits for it, at most
6 s after the last result; the server CPU counts that time).

The server is started at least 3 s before the first slice, and until it is idle (its
registration worker and process warm up at start). 

- **paced**: one slice every ``--pace-ms`` (a scanner reconstructing as it goes): the
  pipeline's own latency;
- **burst**: the whole series back to back (a series pushed from the console after the
  scan): latency includes waiting behind the slices before it; the series' throughput
  (slices stored and registered per second) is printed beside it.

Baseline in the same run: the C-STORE round trip alone (request sent → response received,
the slice durably stored), so the share of the registration and of the push is visible.
The server's CPU time (``ctbot serve`` and its registration process, from /proc) per slice
is printed too: on a machine shared with other work it varies less than the times do.

    .venv/bin/python benchmarks/bench_edge.py [--paced 60] [--burst 300] [--pace-ms 250]
        [--baseline REV] [--repeat N] [--storescu | --only-storescu] [--slices DIR]

``--baseline REV`` runs a server from another git revision too (its ``src/`` on the
server's PYTHONPATH), alternating with this checkout's, ``--repeat`` times each: both
measured in the same run, on the same slices, by the same sender and client.
``--storescu`` sends the burst from dcmtk's ``storescu`` too (a scanner whose own sending
costs little CPU; the series' time only), to a fresh server.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


def _series(out: Path, n: int, seed: int, size: int):
    from ctbot.cli.demo import scene
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series

    sc = scene(seed)
    vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=n, spacing_mm=0.05, seed=seed,
                          shape=(size, size), pixel_spacing=(0.5, 0.5), patient_T_slice=sc["patient_T_slice"])
    return write_series(vol, out, sidecar=False)


def _cached(out: Path, n: int, seed: int, size: int):
    done = out / "complete"
    if done.exists():
        return sorted(out.glob("*.dcm"))
    paths = _series(out, n, seed, size)
    done.write_text("")
    return paths


class _Listener(threading.Thread):
    """A GUI-like WebSocket client: records when each SOP Instance's registration event arrives."""

    def __init__(self, url: str, token: str):
        super().__init__(daemon=True)
        self.url, self.token = url, token
        self.seen: dict[str, float] = {}
        self.applied: list[float] = []  # a slice's (final) registration became the case's
        self.joint: list[float] = []  # the series' joint registration became the case's
        self.provisional = 0  # results pushed as provisional (lazy re-measurement)
        self.ready = threading.Event()
        self.stop = False

    def run(self) -> None:
        asyncio.run(self._run())

    async def _run(self) -> None:
        import websockets

        async with websockets.connect(self.url, max_size=None) as ws:
            await ws.send(json.dumps({"type": "auth", "token": self.token}))
            while not self.stop:
                try:
                    msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=0.5))
                except asyncio.TimeoutError:
                    continue
                except websockets.ConnectionClosed:  # the server stopped
                    return
                if msg.get("type") == "hello":
                    self.ready.set()
                elif msg.get("type") == "registration" and msg.get("joint"):
                    if msg.get("applied"):
                        self.joint.append(time.perf_counter())
                elif msg.get("type") == "registration" and msg.get("sop_instance_uid"):
                    t = time.perf_counter()
                    self.seen.setdefault(msg["sop_instance_uid"], t)  # its first result (provisional or final)
                    self.provisional += bool(msg.get("provisional"))
                    if msg.get("applied"):
                        self.applied.append(t)


def _send(paths, host: str, port: int, pace_s: float):
    from pydicom import dcmread
    from pynetdicom import AE

    ae = AE(ae_title="SCANNER")
    datasets = [dcmread(p) for p in paths]
    for uid in sorted({str(ds.SOPClassUID) for ds in datasets}):
        ae.add_requested_context(uid, sorted({str(ds.file_meta.TransferSyntaxUID) for ds in datasets}))
    assoc = ae.associate(host, port, ae_title="CTBOT")
    assert assoc.is_established
    sent, rtt = {}, []
    t_start = time.perf_counter()
    try:
        for ds in datasets:
            t0 = time.perf_counter()
            st = assoc.send_c_store(ds)
            rtt.append(time.perf_counter() - t0)
            if not st or int(st.Status) != 0:
                raise RuntimeError(f"C-STORE of {ds.SOPInstanceUID} not acknowledged: {st}")
            sent[str(ds.SOPInstanceUID)] = t0
            if pace_s:
                time.sleep(max(0.0, pace_s - (time.perf_counter() - t0)))
    finally:
        assoc.release()
    return sent, np.array(rtt), t_start


def _send_storescu(paths, host: str, port: int):
    """The series from dcmtk's ``storescu`` on one association (a scanner that is not Python):
    no per-slice times, every slice counted from the start."""
    import subprocess

    from pydicom import dcmread

    uids = [str(dcmread(p, stop_before_pixels=True).SOPInstanceUID) for p in paths]
    t_start = time.perf_counter()
    r = subprocess.run(["storescu", "-aet", "SCANNER", "-aec", "CTBOT", host, str(port), *map(str, paths)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise RuntimeError(f"storescu failed ({r.returncode}): {r.stderr[-500:]}")
    return {u: t_start for u in uids}, np.array([]), t_start


def _run(info, paths, pace_s: float, listener: _Listener, timeout_s: float = 300.0):
    n_applied, n_joint, n_prov = len(listener.applied), len(listener.joint), listener.provisional
    if pace_s is None:
        sent, rtt, t_start = _send_storescu(paths, info["dicom_host"], info["dicom_port"])
    else:
        sent, rtt, t_start = _send(paths, info["dicom_host"], info["dicom_port"], pace_s)
    end = time.perf_counter() + timeout_s
    while time.perf_counter() < end and not all(u in listener.seen for u in sent):
        time.sleep(0.05)
    lat = np.array([listener.seen[u] - t for u, t in sent.items() if u in listener.seen])  # in sending order
    done = max(listener.seen[u] for u in sent if u in listener.seen)
    end = time.perf_counter() + 6.0  # the series' joint registration (after its quiet period), or 6 s
    while time.perf_counter() < end and len(listener.joint) == n_joint:
        time.sleep(0.05)
    time.sleep(0.3)
    applied = listener.applied[n_applied:]
    joint = listener.joint[n_joint:]
    # the series' figure: every slice with its result and the case's registration (final) on the GUI
    first_reg = applied[0] - t_start if applied else float("nan")
    times = {"results": done - t_start, "first_registration": first_reg,
             "last_slice_registration": applied[-1] - t_start if applied else float("nan"),
             "joint": joint[0] - t_start if joint else float("nan"),
             "provisional": listener.provisional - n_prov, "replacements": len(applied)}
    span = max(done - t_start, first_reg if applied else 0.0)
    return lat, rtt, len(sent) - len(lat), span, times


def _cpu_s(pid: int) -> float:
    """CPU time (user + system) of a process and of its children still running, s (Linux /proc)."""
    import os

    def one(p: int) -> float:
        try:
            with open(f"/proc/{p}/stat") as f:
                v = f.read().rsplit(")", 1)[1].split()
            return (int(v[11]) + int(v[12])) / os.sysconf("SC_CLK_TCK")
        except (FileNotFoundError, ProcessLookupError):
            return 0.0

    kids = []
    try:
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                kids += [int(c) for c in f.read().split()]
    except FileNotFoundError:
        pass
    return one(pid) + sum(one(k) for k in kids)


def _wait_quiet(pid: int, timeout_s: float = 30.0) -> None:
    """Until the server (and its registration process) uses < 10 % of a core over 0.5 s: warmed
    up, however long that took on a busy machine."""
    end = time.monotonic() + timeout_s
    last = _cpu_s(pid)
    while time.monotonic() < end:
        time.sleep(0.5)
        now = _cpu_s(pid)
        if now - last < 0.05:
            return
        last = now


def _q(a, q):
    return float(np.percentile(a, q)) * 1e3 if len(a) else float("nan")


def _code(rev: str | None, tmp: Path) -> str | None:
    """The ``src`` of git revision ``rev`` extracted under ``tmp`` (a PYTHONPATH for the server), or None."""
    if rev is None:
        return None
    import io
    import subprocess
    import tarfile

    repo = Path(__file__).resolve().parents[1]
    tar = subprocess.run(["git", "-C", str(repo), "archive", rev, "src"], check=True, capture_output=True).stdout
    out = tmp / f"rev-{rev}"
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(out, filter="data")
    return str(out / "src")


def _serve_and_send(tmp: Path, name: str, code: str | None, series, pace_ms: float) -> list:
    """One ``ctbot serve`` (from ``code``, a PYTHONPATH, or this checkout) fed the series in turn."""
    import os

    from ctbot.cli.demo import start_servers

    old = os.environ.get("PYTHONPATH")
    if code is not None:
        os.environ["PYTHONPATH"] = code  # ahead of the editable install: the server runs that revision
    try:
        sim, srv, info = start_servers(tmp / f"store-{name}-{time.monotonic_ns()}", port=0)
    finally:
        if code is not None:
            if old is None:
                del os.environ["PYTHONPATH"]
            else:
                os.environ["PYTHONPATH"] = old
    rows = []
    try:
        listener = _Listener(info["web"].replace("http://", "ws://") + "/ws", info["token"])
        listener.start()
        assert listener.ready.wait(30), "the WebSocket was not authenticated"
        time.sleep(3.0)  # a scanner sends long after the server started: its warm-up is done
        _wait_quiet(srv.pid)
        for mode, paths, pace in series:
            if not paths:
                continue
            c0 = _cpu_s(srv.pid)
            lat, rtt, lost, span, times = _run(info, paths, pace, listener)
            rows.append((name, mode, len(paths), lat, rtt, lost, span, _cpu_s(srv.pid) - c0, times))
        listener.stop = True
    finally:
        srv.stop()
        sim.stop()
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paced", type=int, default=60, help="slices sent one every --pace-ms")
    ap.add_argument("--burst", type=int, default=300, help="slices sent back to back")
    ap.add_argument("--pace-ms", type=float, default=250.0)
    ap.add_argument("--size", type=int, default=512, help="slice size, px")
    ap.add_argument("--baseline", metavar="REV", default=None,
                    help="also run a server from git revision REV (its src/, by PYTHONPATH), alternating with "
                         "this checkout's: the same slices, sender and client")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each server (fresh server and store each)")
    ap.add_argument("--storescu", action="store_true",
                    help="also send the burst from dcmtk's storescu, to a server of its own (the series' time "
                         "only: storescu gives no per-slice times)")
    ap.add_argument("--only-storescu", action="store_true",
                    help="the storescu burst only (implies --storescu): the series' time, quickly")
    ap.add_argument("--slices", type=Path, default=None, metavar="DIR",
                    help="keep the rendered slices in DIR and reuse them on the next run (same counts and size)")
    a = ap.parse_args(argv)

    tmp = Path(tempfile.mkdtemp(prefix="ctbot-edge-"))
    codes = [("this checkout", None)]
    if a.baseline:
        codes.insert(0, (a.baseline, _code(a.baseline, tmp)))
    print(f"rendering {a.paced} + {a.burst} slices of {a.size}^2 ...", file=sys.stderr, flush=True)
    where = a.slices if a.slices is not None else tmp
    paced = _cached(where / f"paced-{a.paced}-{a.size}", a.paced, 1, a.size) if a.paced else []
    burst = _cached(where / f"burst-{a.burst}-{a.size}", a.burst, 2, a.size) if a.burst else []
    series = (("paced", paced, a.pace_ms / 1e3), ("burst", burst, 0.0))
    rows = []
    for k in range(a.repeat):
        for name, code in codes:
            print(f"run {k + 1}/{a.repeat}: {name}", file=sys.stderr, flush=True)
            if not a.only_storescu:
                rows += _serve_and_send(tmp, name, code, series, a.pace_ms)
            if (a.storescu or a.only_storescu) and burst:
                rows += _serve_and_send(tmp, name, code, (("burst (storescu)", burst, None),), a.pace_ms)
    print(f"\n| server | mode | slices | C-STORE round trip p50 / p99, ms (baseline: stored, not yet registered) | "
          f"C-STORE → first result on the WebSocket p50 / p99, ms | first slice (a new case), ms | missing | "
          f"every slice's result + the case's registration (final), slices/s | server CPU, ms/slice | "
          f"provisional results | case registration: first / last from a slice / joint, s | slice replacements |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, mode, n, lat, rtt, lost, span, cpu, tm in rows:
        tail = (f" {tm['provisional']} | {tm['first_registration']:.2f} / {tm['last_slice_registration']:.2f} / "
                f"{tm['joint']:.2f} | {tm['replacements']} |")
        if not len(rtt):  # storescu: no per-slice times
            print(f"| {name} | {mode} | {n} | – | – | – | {lost} | {n / span:.1f} ({span:.2f} s) | {cpu / n * 1e3:.1f} |"
                  + tail)
            continue
        print(f"| {name} | {mode} | {n} | {_q(rtt, 50):.1f} / {_q(rtt, 99):.1f} | **{_q(lat, 50):.1f} / "
              f"{_q(lat, 99):.1f}** | {lat[0] * 1e3:.0f} | {lost} | {n / span:.1f} ({span:.2f} s) | "
              f"{cpu / n * 1e3:.1f} |" + tail)
    if a.repeat > 1 or a.baseline:
        print("\nbest of the runs (burst: the shortest series time; paced: the run with the lowest p99):")
        best = {}
        for r in rows:
            key = (r[0], r[1])
            score = r[6] if r[1].startswith("burst") else _q(r[3], 99)
            if key not in best or score < best[key][0]:
                best[key] = (score, r)
        for (name, mode), (_, r) in best.items():
            if not len(r[4]):
                print(f"  {name:>14} {mode}: {r[6]:.2f} s for {r[2]} slices ({r[2] / r[6]:.1f} slices/s), "
                      f"server CPU {r[7] / r[2] * 1e3:.1f} ms/slice, "
                  f"case registration final at {r[8]['first_registration']:.2f} s")
                continue
            print(f"  {name:>14} {mode}: {r[6]:.2f} s for {r[2]} slices ({r[2] / r[6]:.1f} slices/s), "
                  f"C-STORE round trip p50 {_q(r[4], 50):.1f} ms, C-STORE → pose p50 / p99 "
                  f"{_q(r[3], 50):.1f} / {_q(r[3], 99):.1f} ms, server CPU {r[7] / r[2] * 1e3:.1f} ms/slice, "
                  f"case registration final at {r[8]['first_registration']:.2f} s")
        for mode in ("burst", "burst (storescu)"):
            if a.baseline and (a.baseline, mode) in best and ("this checkout", mode) in best:
                print(f"  {mode} series time, {a.baseline} / this checkout: "
                      f"{best[(a.baseline, mode)][0] / best[('this checkout', mode)][0]:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
