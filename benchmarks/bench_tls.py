"""What TLS costs: DICOM C-STORE throughput and API request time, plain beside TLS, one run.

dcmtk's ``storescu`` (one association) sends the same simulated series to ctbot's SCP with
the durable store (no registration), first over plain TCP (the baseline), then over TLS with
a client certificate (``--dicom-tls-ca``: mutual TLS). Then ``GET /api/status`` on a
``ctbot serve``-like app (uvicorn on a real socket) over HTTP, then HTTPS: the median time of
a request on a kept-alive connection, and of a new connection's first request (the handshake).

    .venv/bin/python benchmarks/bench_tls.py [--slices N] [--size PX] [--quick]
"""

from __future__ import annotations

import http.client
import shutil
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_scp import _storescu, series_args  # noqa: E402 - the SCP benchmark's sender and series


def dicom(paths, root: Path, pki, tls: bool) -> float:
    from ctbot.fiducial import builtin_design
    from ctbot.net.tls import server_context
    from ctbot.web.stack import NavigationStack

    ctx = server_context(pki.server_cert, pki.server_key, pki.ca) if tls else None
    stack = NavigationStack.open(root, builtin_design(), scp={"port": 0, "ssl_context": ctx}, start=False)
    try:
        args = ("+tls", str(pki.client_key), str(pki.client_cert), "+cf", str(pki.ca)) if tls else ()
        dt = _storescu(stack.scp.port, paths, args)
        assert stack.scp.n_stored == len(paths), (stack.scp.n_stored, len(paths))
    finally:
        stack.close()
    return dt


def api(root: Path, pki, tls: bool, n: int = 200) -> tuple[float, float]:
    """(median ms of a request on one kept-alive connection, median ms of a new connection's first request)."""
    import ssl

    import uvicorn

    from ctbot.fiducial import builtin_design
    from ctbot.web.app import create_app
    from ctbot.web.stack import NavigationStack

    token = "bench-tls-token-0123456789"
    stack = NavigationStack.open(root, builtin_design(), start=False)
    cfg = uvicorn.Config(create_app(stack.nav, token=token), host="127.0.0.1", port=0, log_level="warning",
                         lifespan="off", ssl_certfile=str(pki.server_cert) if tls else None,
                         ssl_keyfile=str(pki.server_key) if tls else None)
    server = uvicorn.Server(cfg)
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    while not server.started:
        time.sleep(0.01)
    port = server.servers[0].sockets[0].getsockname()[1]
    ctx = ssl.create_default_context(cafile=str(pki.ca)) if tls else None

    def conn():
        return (http.client.HTTPSConnection("127.0.0.1", port, context=ctx, timeout=10) if tls
                else http.client.HTTPConnection("127.0.0.1", port, timeout=10))

    def get(c):
        c.request("GET", "/api/status", headers={"Authorization": f"Bearer {token}"})
        r = c.getresponse()
        r.read()
        assert r.status == 200, r.status

    try:
        c = conn()
        get(c)
        kept = []
        for _ in range(n):
            t0 = time.perf_counter()
            get(c)
            kept.append(time.perf_counter() - t0)
        c.close()
        fresh = []
        for _ in range(n // 4):
            t0 = time.perf_counter()
            c = conn()
            get(c)
            fresh.append(time.perf_counter() - t0)
            c.close()
    finally:
        server.should_exit = True
        th.join(10)
        stack.close()
    return 1e3 * statistics.median(kept), 1e3 * statistics.median(fresh)


def main(argv=None) -> int:
    a = series_args(__doc__, argv)
    if shutil.which("storescu") is None or shutil.which("openssl") is None:
        print("bench_tls: dcmtk's storescu and openssl are needed (apt-get install dcmtk openssl)", file=sys.stderr)
        return 2
    from ctbot.fiducial import builtin_design
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series
    from ctbot.net.tls import make_test_pki

    tmp = Path(tempfile.mkdtemp(prefix="bench-tls-"))
    try:
        pki = make_test_pki(tmp / "pki")
        vol = simulate_series(builtin_design(), n_slices=a.slices, spacing_mm=0.5, seed=1, shape=(a.size, a.size),
                              supersample=2)
        paths = write_series([v[0] for v in vol], tmp / "series", sidecar=False)
        mb = sum(p.stat().st_size for p in paths) / 1e6
        print(f"series: {a.slices} CT slices of {a.size} x {a.size} ({mb:.1f} MB); sender: dcmtk storescu, "
              "one association; receiver: ctbot SCP, durable store, no registration")
        plain = dicom(paths, tmp / "plain", pki, tls=False)
        tls = dicom(paths, tmp / "tls", pki, tls=True)
        n = a.slices
        print(f"{'DICOM C-STORE':34s} {'slices/s':>10s} {'MB/s':>8s}")
        print(f"{'baseline: plain TCP':34s} {n / plain:10.1f} {mb / plain:8.1f}")
        print(f"{'TLS 1.2+, client certificate':34s} {n / tls:10.1f} {mb / tls:8.1f}   "
              f"({100 * (tls / plain - 1):+.0f} % time)")
        print(f"{'GET /api/status (median)':34s} {'kept-alive':>10s} {'new conn.':>10s}")
        for name, on in (("baseline: HTTP", False), ("HTTPS", True)):
            kept, fresh = api(tmp / f"api-{name[:4]}", pki, tls=on)
            print(f"{name:34s} {kept:8.2f} ms {fresh:8.2f} ms")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
