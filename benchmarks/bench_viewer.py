"""What the viewer's additions cost (issue 14, items 13-14), beside baselines.

1. **Header of a stored instance** (patient, series, position along the normal: what the case
   view now adds to every instance; read once per instance, then cached):
   ``ctbot.imaging.dicom.header_summary`` against ``read_slices`` (the full read, pixels
   decoded) of the same 512 × 512 file.
2. **Drawing one slice in Chromium** (``--browser``): the view's draw at devicePixelRatio 1 and 2
   (the backing store is the CSS size × dpr), a 512 × 512 slice, W/L mapping + overlay; the
   baseline is the same draw at dpr 1, which is the old 640 px backing store's order of work.

    .venv/bin/python benchmarks/bench_viewer.py [--n 300] [--browser]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path


def bench_headers(n: int) -> None:
    from ctbot.imaging.dicom import header_summary, read_slices
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series

    d = Path(tempfile.mkdtemp(prefix="bench-viewer-"))
    vol = simulate_series(n_slices=min(n, 40), spacing_mm=1.0, seed=1, shape=(512, 512), n_blobs=0)
    paths = write_series(vol, d, sidecar=False)
    reps = max(1, n // len(paths))

    def per_file(f) -> float:
        t0 = time.perf_counter()
        for _ in range(reps):
            for p in paths:
                f(p)
        return (time.perf_counter() - t0) / (reps * len(paths)) * 1e3

    per_file(header_summary)  # warm the OS cache and the imports
    runs_h = [per_file(header_summary) for _ in range(5)]
    runs_r = [per_file(read_slices) for _ in range(5)]
    h, r = min(runs_h), min(runs_r)
    print(f"header of one 512x512 instance: header_summary {h:.2f} ms (median {statistics.median(runs_h):.2f}) | "
          f"baseline read_slices {r:.2f} ms (median {statistics.median(runs_r):.2f})")
    print(f"first case view of {n} instances: + {h * n / 1e3:.2f} s of header reads, once; then cached "
          f"(the baseline full read would be {r * n / 1e3:.2f} s)")


def bench_draw() -> None:
    from playwright.sync_api import sync_playwright

    from ctbot.cli.demo import start_servers

    here = Path(__file__).resolve().parents[1]
    import sys

    sys.path.insert(0, str(here))
    from tests.web.conftest import ARGS, CHROMIUM, open_case_tab
    from tests.web.test_gui_viewer import _case_of, _header, _send, _series

    d = Path(tempfile.mkdtemp(prefix="bench-viewer-"))
    sim, srv, info = start_servers(d / "store", port=0)
    info["files"] = d
    try:
        paths, _ = _series(info, "s", seed=4, n_slices=2)
        _send(info, paths)
        cid = _case_of(info, str(_header(paths[0]).StudyInstanceUID))
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(str(d / "profile"), executable_path=CHROMIUM, headless=True,
                                                        args=ARGS, viewport={"width": 1400, "height": 900})
            for dpr in (1, 2):
                page = open_case_tab(ctx, info, cid, device_scale_factor=dpr)
                page.wait_for_function("window.ctbot.state.cache.size > 0")
                ms = page.evaluate("""(() => { const t = []; for (let i = 0; i < 60; i++) {
                    const t0 = performance.now(); window.ctbot.draw(); t.push(performance.now() - t0); }
                    t.sort((a, b) => a - b); const c = document.getElementById('view');
                    return [t[Math.floor(t.length / 2)], t[Math.floor(0.95 * t.length)], c.width, c.height]; })()""")
                print(f"draw at dpr {dpr} ({ms[2]}x{ms[3]} backing store): median {ms[0]:.2f} ms, p95 {ms[1]:.2f} ms"
                      + ("  (baseline)" if dpr == 1 else ""))
                page.close()
            ctx.close()
    finally:
        srv.stop()
        sim.stop()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300, help="instances of the case view figure")
    ap.add_argument("--browser", action="store_true", help="also time the draw in Chromium")
    a = ap.parse_args()
    bench_headers(a.n)
    if a.browser:
        bench_draw()


if __name__ == "__main__":
    main()
