"""The case store's durable step alone: ``CaseStore.put_instance`` per slice, beside another revision's.

What the SCP's association thread waits for before it acknowledges a slice (write, rename,
index row and audit event, the flushes). The same slices (``--slices DIR``, DICOM files, or
rendered 512² ones) go into a fresh store of this checkout's ``ctbot.workflow.store`` and of
``--baseline REV``'s (its ``store.py`` from ``git show``, loaded as a module), alternating,
``--repeat`` times each, in one process: the ratio of the best medians is the measurement
(the disk's flush time varies with the machine's other work).

    .venv/bin/python benchmarks/bench_store.py [--baseline a05a18b] [--repeat 5] [--n 100]
        [--slices /tmp/edge/slices/burst-300-512]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CT = "1.2.840.10008.5.1.4.1.1.2"


def _old_store(rev: str, tmp: Path):
    repo = Path(__file__).resolve().parents[1]
    src = subprocess.run(["git", "-C", str(repo), "show", f"{rev}:src/ctbot/workflow/store.py"], check=True,
                         capture_output=True, text=True).stdout
    path = tmp / f"store_{rev}.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location(f"store_{rev}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _slices(a, tmp: Path):
    from pydicom import dcmread

    if a.slices is not None:
        paths = sorted(Path(a.slices).glob("*.dcm"))[: a.n]
    else:
        from ctbot.cli.demo import scene
        from ctbot.imaging.dicom_write import write_series
        from ctbot.imaging.simulate import simulate_series

        sc = scene(2)
        vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=a.n, spacing_mm=0.05, seed=2,
                              shape=(512, 512), pixel_spacing=(0.5, 0.5), patient_T_slice=sc["patient_T_slice"])
        paths = write_series(vol, tmp / "slices", sidecar=False)
    return [(p.read_bytes(), str(dcmread(p, stop_before_pixels=True).SOPInstanceUID)) for p in paths]


def _run(mod, slices, tmp: Path) -> list[float]:
    store = mod.CaseStore(tempfile.mkdtemp(prefix="store-", dir=tmp))
    case = store.create_case()
    out = []
    try:
        for data, uid in slices:
            t0 = time.perf_counter()
            store.put_instance(case["id"], data, sop_uid=uid, sop_class_uid=CT, series_uid="1.2.3")
            out.append(time.perf_counter() - t0)
    finally:
        store.close()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--baseline", default="a05a18b", metavar="REV")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--n", type=int, default=100, help="slices per run")
    ap.add_argument("--slices", type=Path, default=None, metavar="DIR", help="DICOM files to store (default: rendered)")
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="ctbot-bench-store-"))
    import ctbot.workflow.store as new

    mods = [(a.baseline, _old_store(a.baseline, tmp)), ("this checkout", new)]
    slices = _slices(a, tmp)
    best: dict[str, float] = {}
    for k in range(a.repeat):
        for name, mod in mods:
            ts = _run(mod, slices, tmp)
            med = statistics.median(ts) * 1e3
            p90 = sorted(ts)[int(0.9 * (len(ts) - 1))] * 1e3
            best[name] = min(best.get(name, float("inf")), med)
            print(f"run {k + 1}/{a.repeat} {name:>14}: put_instance median {med:.2f} ms, p90 {p90:.2f} ms, "
                  f"{len(ts)} slices in {sum(ts):.2f} s", flush=True)
    print(f"\nbest median: {a.baseline} {best[a.baseline]:.2f} ms, this checkout {best['this checkout']:.2f} ms "
          f"({best[a.baseline] / best['this checkout']:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
