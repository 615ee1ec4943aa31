"""The DICOM edge, end to end: from a C-STORE to the pose on a GUI client's WebSocket.

A real ``ctbot serve`` (subprocess, durable store, registration worker, robot simulator)
and a real WebSocket client authenticated as the GUI is (first message). A pynetdicom
scanner on one association sends slices of a simulated registration series (512², the
fiducial in every slice); for each slice the time is taken just before its C-STORE
request is sent and again when the server's ``registration`` event for that SOP Instance
reaches the client — what a radiologist waits for.

The server is started 3 s before the first slice (its registration worker warms up at
start). 

- **paced**: one slice every ``--pace-ms`` (a scanner reconstructing as it goes): the
  pipeline's own latency;
- **burst**: the whole series back to back (a series pushed from the console after the
  scan): latency includes waiting behind the slices before it; the series' throughput
  (slices stored and registered per second) is printed beside it.

Baseline in the same run: the C-STORE round trip alone (request sent → response received,
the slice durably stored), so the share of the registration and of the push is visible.

    .venv/bin/python benchmarks/bench_edge.py [--paced 60] [--burst 300] [--pace-ms 250]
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


class _Listener(threading.Thread):
    """A GUI-like WebSocket client: records when each SOP Instance's registration event arrives."""

    def __init__(self, url: str, token: str):
        super().__init__(daemon=True)
        self.url, self.token = url, token
        self.seen: dict[str, float] = {}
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
                if msg.get("type") == "hello":
                    self.ready.set()
                elif msg.get("type") == "registration" and msg.get("sop_instance_uid") and not msg.get("joint"):
                    self.seen.setdefault(msg["sop_instance_uid"], time.perf_counter())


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
            assert st and int(st.Status) == 0, st
            sent[str(ds.SOPInstanceUID)] = t0
            if pace_s:
                time.sleep(max(0.0, pace_s - (time.perf_counter() - t0)))
    finally:
        assoc.release()
    return sent, np.array(rtt), t_start


def _run(info, paths, pace_s: float, listener: _Listener, timeout_s: float = 300.0):
    sent, rtt, t_start = _send(paths, info["dicom_host"], info["dicom_port"], pace_s)
    end = time.perf_counter() + timeout_s
    while time.perf_counter() < end and not all(u in listener.seen for u in sent):
        time.sleep(0.05)
    lat = np.array([listener.seen[u] - t for u, t in sent.items() if u in listener.seen])  # in sending order
    done = max(listener.seen[u] for u in sent if u in listener.seen)
    return lat, rtt, len(sent) - len(lat), done - t_start


def _q(a, q):
    return float(np.percentile(a, q)) * 1e3 if len(a) else float("nan")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--paced", type=int, default=60, help="slices sent one every --pace-ms")
    ap.add_argument("--burst", type=int, default=300, help="slices sent back to back")
    ap.add_argument("--pace-ms", type=float, default=250.0)
    ap.add_argument("--size", type=int, default=512, help="slice size, px")
    a = ap.parse_args(argv)
    from ctbot.cli.demo import start_servers

    tmp = Path(tempfile.mkdtemp(prefix="ctbot-edge-"))
    print(f"rendering {a.paced} + {a.burst} slices of {a.size}^2 ...", file=sys.stderr, flush=True)
    paced = _series(tmp / "paced", a.paced, 1, a.size) if a.paced else []
    burst = _series(tmp / "burst", a.burst, 2, a.size) if a.burst else []
    sim, srv, info = start_servers(tmp / "store", port=0)
    rows = []
    try:
        listener = _Listener(info["web"].replace("http://", "ws://") + "/ws", info["token"])
        listener.start()
        assert listener.ready.wait(30), "the WebSocket was not authenticated"
        time.sleep(3.0)  # a scanner sends long after the server started: its warm-up is done
        for name, paths, pace in (("paced", paced, a.pace_ms / 1e3), ("burst", burst, 0.0)):
            if not paths:
                continue
            lat, rtt, lost, span = _run(info, paths, pace, listener)
            rows.append((name, len(paths), lat, rtt, lost, span))
        listener.stop = True
    finally:
        srv.stop()
        sim.stop()
    print(f"\n| mode | slices | C-STORE round trip p50 / p99, ms (baseline: stored, not yet registered) | "
          f"C-STORE → pose on the WebSocket p50 / p99, ms | first slice (a new case), ms | missing | "
          f"stored + registered, slices/s |")
    print("|---|---|---|---|---|---|---|")
    for name, n, lat, rtt, lost, span in rows:
        print(f"| {name} | {n} | {_q(rtt, 50):.1f} / {_q(rtt, 99):.1f} | **{_q(lat, 50):.1f} / {_q(lat, 99):.1f}** | "
              f"{lat[0] * 1e3:.0f} | {lost} | {n / span:.1f} ({span:.2f} s) |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
