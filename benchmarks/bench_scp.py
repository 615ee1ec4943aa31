"""DICOM SCP throughput: slices/s received (acknowledged) and registered, beside baselines, in one run.

dcmtk's ``storescu`` (a real DICOM peer, one association) sends the same simulated
series to three receivers in turn:

1. **baseline**: a minimal pynetdicom Storage SCP that writes each data set to a file
   and answers at once (no fsync, no index, no registration) — the ceiling; and the same
   SCP flushing each file and its directory to disk before it answers (``fsync``, what
   "stored durably" costs at the least: the floor of any durable receiver on pynetdicom);
2. **ctbot, store only**: ctbot's SCP with the durable store (file + directory fsync,
   SQLite WAL synchronous=FULL index row and audit event) and no registration;
3. **ctbot, store + register**: the full server path; the registration worker runs
   beside the SCP; "registered" is the time until the last slice's result is stored.

    .venv/bin/python benchmarks/bench_scp.py [--slices N] [--size PX] [--quick]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def _storescu(port: int, paths, tls_args=()) -> float:
    t0 = time.perf_counter()
    r = subprocess.run(["storescu", *tls_args, "-aet", "SCANNER", "-aec", "CTBOT", "127.0.0.1", str(port),
                        *map(str, paths)], capture_output=True, text=True)
    dt = time.perf_counter() - t0
    if r.returncode != 0:
        raise RuntimeError(f"storescu failed: {r.stderr[-500:]}")
    return dt


def baseline(paths, out: Path, flush: bool = False) -> float:
    from pynetdicom import AE, evt

    from ctbot.net.dicom_scp import STORAGE_SOP_CLASSES, TRANSFER_SYNTAXES

    out.mkdir()
    n = [0]

    from ctbot.workflow.store import fsync_dir

    def on_store(event):
        import os

        path = out / f"{n[0]}.dcm"
        if flush:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            try:
                os.write(fd, event.encoded_dataset())
                os.fsync(fd)
            finally:
                os.close(fd)
            fsync_dir(out)
        else:
            path.write_bytes(event.encoded_dataset())
        n[0] += 1
        return 0x0000

    ae = AE(ae_title="CTBOT")
    for uid in STORAGE_SOP_CLASSES:
        ae.add_supported_context(uid, TRANSFER_SYNTAXES)
    srv = ae.start_server(("127.0.0.1", 0), block=False, evt_handlers=[(evt.EVT_C_STORE, on_store)])
    try:
        dt = _storescu(srv.server_address[1], paths)
    finally:
        srv.shutdown()
    assert n[0] == len(paths), (n[0], len(paths))
    return dt


def ctbot(paths, root: Path, register: bool) -> tuple[float, float, int]:
    from ctbot.fiducial import builtin_design
    from ctbot.web.stack import NavigationStack

    stack = NavigationStack.open(root, builtin_design(), scp={"port": 0}, start=register)
    store, nav, scp = stack.store, stack.nav, stack.scp
    done = threading.Event()
    last = [0.0]
    n_reg = [0]

    def on_msg(m):
        if m["type"] == "registration":
            n_reg[0] += 1
            if n_reg[0] == len(paths):
                last[0] = time.perf_counter()
                done.set()

    nav.listen(on_msg)
    try:
        t0 = time.perf_counter()
        dt = _storescu(scp.port, paths)
        t_reg = float("nan")
        if register:
            if not done.wait(600):
                raise RuntimeError("registration did not finish")
            t_reg = last[0] - t0
        assert scp.n_stored == len(paths), (scp.n_stored, len(paths))
        n_ok = sum(s == "ok" for s in store.registrations(nav.active_case()["id"]).values()) if register else 0
    finally:
        stack.close()
    return dt, t_reg, n_ok


def series_args(doc: str, argv=None) -> argparse.Namespace:
    """``--slices N --size PX --quick``: the series an SCP benchmark sends (also ``bench_tls.py``)."""
    ap = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--slices", type=int, default=300)
    ap.add_argument("--size", type=int, default=512, help="image rows = cols (default 512, 0.5 mm pixels)")
    ap.add_argument("--quick", action="store_true", help="100 slices of 256 x 256")
    a = ap.parse_args(argv)
    if a.quick:
        a.slices, a.size = 100, 256
    return a


def main(argv=None) -> int:
    a = series_args(__doc__, argv)
    if shutil.which("storescu") is None:
        print("bench_scp: dcmtk's storescu is not installed (apt-get install dcmtk)", file=sys.stderr)
        return 2
    from ctbot.fiducial import builtin_design
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series

    tmp = Path(tempfile.mkdtemp(prefix="bench-scp-"))
    t0 = time.perf_counter()
    vol = simulate_series(builtin_design(), n_slices=a.slices, spacing_mm=0.5, seed=1, shape=(a.size, a.size),
                          supersample=2)
    paths = write_series([v[0] for v in vol], tmp / "series", sidecar=False)
    mb = sum(p.stat().st_size for p in paths) / 1e6
    print(f"series: {a.slices} CT slices of {a.size} x {a.size} (uncompressed, {mb:.1f} MB), "
          f"simulated in {time.perf_counter() - t0:.1f} s; sender: dcmtk storescu, one association")
    b = baseline(paths, tmp / "baseline")
    bf = baseline(paths, tmp / "baseline-fsync", flush=True)
    s_only, _, _ = ctbot(paths, tmp / "store-only", register=False)
    s_reg, t_reg, n_ok = ctbot(paths, tmp / "store-register", register=True)
    n = a.slices
    print(f"{'receiver':42s} {'received':>14s} {'registered':>14s}")
    print(f"{'baseline: pynetdicom SCP, plain file write':42s} {n / b:10.1f} sl/s {'-':>14s}   ({b:.2f} s)")
    print(f"{'baseline: the same, file + directory fsync':42s} {n / bf:10.1f} sl/s {'-':>14s}   ({bf:.2f} s)")
    print(f"{'ctbot SCP, durable store only':42s} {n / s_only:10.1f} sl/s {'-':>14s}   ({s_only:.2f} s)")
    print(f"{'ctbot SCP, durable store + registration':42s} {n / s_reg:10.1f} sl/s {n / t_reg:10.1f} sl/s"
          f"   ({s_reg:.2f} / {t_reg:.2f} s)")
    print(f"registration: {n_ok} of {n} slices registered ok (the others do not cut the fiducial); "
          f"last result {t_reg:.2f} s after the first byte; durability costs {1e3 * (s_only - b) / n:.2f} ms/slice")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
