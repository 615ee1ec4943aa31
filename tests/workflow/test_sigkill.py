"""Kill ``ctbot serve`` with SIGKILL in the middle of a series, restart it: nothing acknowledged is lost.

Real subprocess, real DICOM association (pynetdicom SCU), real SQLite file read by a
second connection while the server runs.
"""

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from ctbot.fiducial import builtin_design

TOKEN = "sigkill-test-token-0123456789"


def _start(store):
    env = {**os.environ, "CTBOT_TOKEN": TOKEN}
    p = subprocess.Popen([sys.executable, "-m", "ctbot", "serve", "--store", str(store), "--port", "0",
                          "--dicom-port", "0", "--robot", "none"], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                         text=True, env=env)
    for line in p.stdout:
        m = re.search(r"ready web=([\d.]+:\d+) dicom=[\d.]+:(\d+)", line)
        if m:
            return p, f"http://{m.group(1)}", int(m.group(2))
    raise RuntimeError("serve did not start")


def _children(pid: int) -> list[int]:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{task}/children") as f:
            out += [int(c) for c in f.read().split()]
    return out


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False


def _get(base, path):
    req = urllib.request.Request(base + path, headers={"Authorization": f"Bearer {TOKEN}"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def _post(base, path, body):
    req = urllib.request.Request(base + path, data=json.dumps(body).encode(), method="POST",
                                 headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def _wait(pred, timeout=60):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        v = pred()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError("timed out")


@pytest.mark.slow
def test_sigkill_mid_series_loses_nothing_acknowledged(tmp_path):
    from pydicom import dcmread
    from pynetdicom import AE

    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series

    vol = simulate_series(builtin_design(), n_slices=160, spacing_mm=0.5, seed=5, shape=(160, 160), supersample=2)
    paths = write_series([v[0] for v in vol], tmp_path / "series", sidecar=False)
    dss = [dcmread(p) for p in paths]
    store = tmp_path / "store"
    proc, base, dport = _start(store)
    try:
        # 1. a registration scan (the central slices), then a plan: the case is in 'planning'
        ae = AE(ae_title="SCANNER")
        ae.add_requested_context("1.2.840.10008.5.1.4.1.1.2", "1.2.840.10008.1.2.1")
        assoc = ae.associate("127.0.0.1", dport, ae_title="CTBOT")
        assert assoc.is_established
        first = dss[78:82]
        assert all(assoc.send_c_store(ds).Status == 0 for ds in first)
        assoc.release()
        cid = _wait(lambda: _get(base, "/api/status")["active_case"])
        view = _wait(lambda: (lambda v: v if v["case"]["phase"] == "planning" else None)(_get(base, f"/api/cases/{cid}")))
        T = np.asarray(view["case"]["data"]["registration"]["patient_T_fid"]) @ np.linalg.inv(
            builtin_design().base_T_fid)  # patient_T_base
        to_p = lambda p: (T[:3, :3] @ p + T[:3, 3]).tolist()  # noqa: E731
        plan = _post(base, f"/api/cases/{cid}/plan", {"entry": {"patient": to_p(np.array([0, 0, 2.0]))},
                                                     "target": {"patient": to_p(np.array([3, -2, 70.0]))}})
        assert plan["status"] == "ok", plan["reason"]
        # 2. the rest of the series; SIGKILL after 60 acknowledgements, while slices keep coming
        assoc = ae.associate("127.0.0.1", dport, ae_title="CTBOT")
        acked = [str(ds.SOPInstanceUID) for ds in first]
        rest = dss[:78] + dss[82:]
        db = sqlite3.connect(store / "ctbot.sqlite3")
        events_before = None
        for k, ds in enumerate(rest):
            st = assoc.send_c_store(ds)
            if st and st.Status == 0:
                acked.append(str(ds.SOPInstanceUID))
            if k == 59:
                events_before = db.execute("SELECT seq, hash FROM events ORDER BY seq").fetchall()
                children = _children(proc.pid)
                assert children, "the registration runs in a child process of ctbot serve"
                proc.send_signal(signal.SIGKILL)
                proc.wait(10)
            if not assoc.is_established:
                break
        db.close()
        assert proc.returncode == -signal.SIGKILL
        assert 60 <= len(acked) - len(first) <= 61
        _wait(lambda: not any(_alive(c) for c in children), timeout=20)  # the registration process went too
    finally:
        if proc.poll() is None:
            proc.kill()
    # 3. restart on the same store
    proc, base, dport = _start(store)
    try:
        view = _get(base, f"/api/cases/{cid}")
        stored = {i["sop_uid"] for i in view["instances"]}
        assert set(acked) <= stored, f"lost: {set(acked) - stored}"
        assert view["case"]["phase"] == "planning"  # the workflow resumes where it was
        assert view["case"]["data"]["plan"]["plan_id"] == plan["plan_id"]
        # every instance acknowledged before the kill gets registered after the restart
        _wait(lambda: (lambda v: v["n_registered"] == v["n_instances"])(_get(base, f"/api/cases/{cid}")))
        db = sqlite3.connect(store / "ctbot.sqlite3")
        after = dict(db.execute("SELECT seq, hash FROM events").fetchall())
        db.close()
        assert all(after.get(seq) == h for seq, h in events_before)  # every logged event, unchanged
        # every indexed instance's file is there, complete: the bytes hash to what the row says
        import hashlib

        db = sqlite3.connect(store / "ctbot.sqlite3")
        rows = db.execute("SELECT path, sha256, size FROM instances").fetchall()
        db.close()
        assert len(rows) == len(stored)
        for path, sha, size in rows:
            data = (store / path).read_bytes()
            assert (len(data), hashlib.sha256(data).hexdigest()) == (size, sha), path
        ex = _get(base, f"/api/cases/{cid}/export")
        assert ex["audit_chain"]["ok"]
        kinds = [e["kind"] for e in _get(base, f"/api/cases/{cid}/events")]
        assert kinds.count("image_received") == len(stored)
    finally:
        proc.terminate()
        proc.wait(10)
