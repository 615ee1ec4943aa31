"""``ctbot design study``: a Monte-Carlo study of a fiducial design on a Dask cluster.

Case ``i`` of a study is drawn from ``numpy.random.default_rng([seed, i])`` alone
(:func:`draw_setting`): its pose, pixel size, slab, gantry tilt, dose, clutter and whether
the slice cuts the rods near one end. Cases run in chunks of ``chunk`` consecutive
indices, each chunk one Dask task (:func:`run_chunk`) on a worker process; every chunk
that comes back is written at once as one Parquet file of the dataset
``DIR/results.parquet/`` (a directory, as pyarrow and pandas read it:
``pyarrow.parquet.read_table("DIR/results.parquet")``), by a rename, so an interrupted
study loses at most the chunks that were running. ``DIR/manifest.json`` records what the
study is (design and its digest, seed, chain, the sampled space, the chunk size); a re-run
with the same ``DIR`` reads it, refuses a different study with the differences named, and
runs only the cases not yet in the dataset. More cases than before extend the study.

The cluster: a ``LocalCluster`` of ``workers`` processes (one thread each, bound to
127.0.0.1, no dashboard) by default, or an existing scheduler by address
(``tcp://HOST:PORT``; its workers must have ctbot installed). The design travels to the
workers as its JSON object, so a design file need not exist on their machines.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ctbot.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["SPACE", "CHAINS", "StudyError", "draw_setting", "run_chunk", "run_study", "read_results", "StudyRun"]

MANIFEST_VERSION = 1
CHAINS = ("fast", "physics", "both")
#: The scanner settings a study samples, uniformly and independently per case.
SPACE = {
    "pixel_mm": [0.5, 0.65, 0.8],
    "slab_mm": [1.0, 2.0, 3.0, 5.0],
    "tilt_deg": [0.0, 25.0],  # uniform in this range, rounded to 0.1 deg
    "dose": [0.25, 0.5, 1.0, 2.0],  # relative to the chains' defaults
    "clutter": {"none": [0, 0], "some": [10, 1], "heavy": [30, 3]},  # blobs, needle-like objects (fast chain)
    "near_end_p": 0.25,  # share of cases cut in the outer 15 % of the rods' height
    "physics_shape": {"0.5": 320, "0.65": 256, "0.8": 200},  # the physics chain's grid (160-200 mm field)
    "fast_shape": 256,
}
RESULTS = "results.parquet"
MANIFEST = "manifest.json"


class StudyError(InputError):
    """A study that cannot run as asked (bad directory, a manifest of another study)."""


def design_digest(design) -> str:
    """SHA-1 of the design's JSON object (rods, body, mounting), 16 hex digits."""
    return hashlib.sha1(json.dumps(design.to_dict(), sort_keys=True).encode()).hexdigest()[:16]


def draw_setting(design_name: str, seed: int, i: int, chain: str):
    """The :class:`~ctbot.study.cases.Setting` of case ``i``: a function of ``seed`` and ``i``
    only (and of the chain, for the physics grid), whatever else the study holds.

    Examples
    --------
    >>> a = draw_setting("ctbot-cube", 3, 17, "fast")
    >>> a == draw_setting("ctbot-cube", 3, 17, "fast"), a == draw_setting("ctbot-cube", 3, 18, "fast")
    (True, False)
    """
    from ctbot.study.cases import Setting

    rng = np.random.default_rng([int(seed), int(i)])
    px = float(SPACE["pixel_mm"][rng.integers(len(SPACE["pixel_mm"]))])
    slab = float(SPACE["slab_mm"][rng.integers(len(SPACE["slab_mm"]))])
    tilt = float(np.round(rng.uniform(*SPACE["tilt_deg"]), 1))
    dose = float(SPACE["dose"][rng.integers(len(SPACE["dose"]))])
    levels = list(SPACE["clutter"])
    blobs, needles = SPACE["clutter"][levels[rng.integers(len(levels))]]
    near_end = bool(rng.random() < SPACE["near_end_p"])
    case_seed = int(rng.integers(2**31 - 1))
    if chain == "physics":
        shape, blobs, needles = SPACE["physics_shape"][f"{px:g}"], 0, 0
    else:
        shape = SPACE["fast_shape"]
    return Setting(chain, design_name, px, slab, tilt, case_seed, shape=shape, dose=dose, n_blobs=int(blobs),
                   n_needles=int(needles), near_end=near_end)


_COLUMNS = [  # name, pyarrow type name; the Parquet schema of one row
    ("case", "int64"), ("chain", "string"), ("design", "string"), ("seed", "int64"), ("case_seed", "int64"),
    ("pixel_mm", "float64"), ("slab_mm", "float64"), ("tilt_deg", "float64"), ("dose", "float64"),
    ("clutter", "string"), ("n_blobs", "int64"), ("n_needles", "int64"), ("near_end", "bool"),
    ("height_frac", "float64"), ("shape", "int64"),
    ("status", "string"), ("reason", "string"), ("n_rods", "int64"), ("n_truth", "int64"), ("n_candidates", "int64"),
    ("err_mm", "float64"), ("err6_max_mm", "float64"), ("err_at_pred_mm", "float64"),
    ("predicted_tre_mm", "float64"), ("bound95_mm", "float64"), ("bound99_mm", "float64"),
    ("sigma_px", "float64"), ("render_ms", "float64"), ("register_ms", "float64"), ("total_ms", "float64"),
    ("cpu_ms", "float64"), ("worker_rss_mb", "float64"), ("worker", "string"),
]


def _clutter_name(blobs: int, needles: int) -> str:
    for name, (b, n) in SPACE["clutter"].items():
        if (b, n) == (blobs, needles):
            return name
    return f"{blobs}+{needles}"


def _f(v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return v


def _rss_mb() -> float:
    try:
        import psutil

        return psutil.Process().memory_info().rss / 2**20
    except Exception:  # noqa: BLE001 - psutil comes with distributed; without it the figure is left out
        return float("nan")


def _row(i: int, seed: int, s, out: dict, total_ms: float, cpu_ms: float) -> dict:
    return {
        "case": i, "chain": s.chain, "design": s.design, "seed": seed, "case_seed": s.seed,
        "pixel_mm": s.pixel_mm, "slab_mm": s.slab_mm, "tilt_deg": s.tilt_deg, "dose": s.dose,
        "clutter": _clutter_name(s.n_blobs, s.n_needles), "n_blobs": s.n_blobs, "n_needles": s.n_needles,
        "near_end": s.near_end, "height_frac": _f(out.get("height_frac")), "shape": s.shape,
        "status": out["status"], "reason": out.get("reason"), "n_rods": int(out.get("n_rods") or 0),
        "n_truth": int(out.get("n_truth") or 0), "n_candidates": int(out.get("n_candidates") or 0),
        **{k: _f(out.get(k)) for k in ("err_mm", "err6_max_mm", "err_at_pred_mm", "predicted_tre_mm", "bound95_mm",
                                       "bound99_mm", "sigma_px", "render_ms", "register_ms")},
        "total_ms": total_ms, "cpu_ms": cpu_ms, "worker_rss_mb": _rss_mb(),
        "worker": f"{os.uname().nodename}:{os.getpid()}",
    }


def run_chunk(design_data: dict, design_name: str, seed: int, indices: list[int], chain: str) -> list[dict]:
    """Run cases ``indices`` of a study (one Dask task): one row per case and chain.

    A case that raises is a row with status ``"error"`` and the exception as its reason;
    the chunk itself does not fail.
    """
    for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(v, "1")
    from ctbot.fiducial import design_from_dict
    from ctbot.study.cases import score

    root = logging.getLogger("ctbot")
    if not any(isinstance(h, logging.NullHandler) for h in root.handlers):  # once per worker process
        root.addHandler(logging.NullHandler())  # the simulator's notes: not on the worker's stderr
    design = design_from_dict(design_data, source=design_name)
    chains = ("fast", "physics") if chain == "both" else (chain,)
    rows = []
    for i in indices:
        for c in chains:
            s = draw_setting(design_name, seed, i, c)
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                out = score(s, design=design)
            except Exception as e:  # noqa: BLE001 - a case that cannot be rendered is counted and said
                out = {"status": "error", "reason": f"{type(e).__name__}: {e}"}
            rows.append(_row(i, seed, s, out, (time.perf_counter() - t0) * 1e3, (time.process_time() - c0) * 1e3))
    return rows


def _schema():
    import pyarrow as pa

    return pa.schema([(n, getattr(pa, "bool_" if t == "bool" else t)()) for n, t in _COLUMNS])


def _write_chunk(results: Path, rows: list[dict]) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    lo, hi = min(r["case"] for r in rows), max(r["case"] for r in rows)
    path = results / f"part-{lo:08d}-{hi:08d}.parquet"
    tmp = results / f".{path.name}.tmp"
    pq.write_table(pa.Table.from_pylist(rows, schema=_schema()), tmp)
    os.replace(tmp, path)
    return path


def read_results(out_dir) -> list[dict]:
    """Every row of a study's ``results.parquet`` dataset, ordered by case and chain."""
    import pyarrow.parquet as pq

    results = Path(out_dir) / RESULTS
    parts = sorted(results.glob("part-*.parquet")) if results.is_dir() else []
    rows = [r for p in parts for r in pq.read_table(p).to_pylist()]
    return sorted(rows, key=lambda r: (r["case"], r["chain"]))


def _done_cases(results: Path) -> set[int]:
    import pyarrow.parquet as pq

    done: set[int] = set()
    for p in sorted(results.glob("part-*.parquet")):
        try:
            done.update(pq.read_table(p, columns=["case"]).column("case").to_pylist())
        except Exception as e:  # noqa: BLE001 - a damaged part is set aside and its cases run again
            log.warning("%s is not a readable Parquet file (%s): set aside, its cases run again", p, e)
            p.rename(p.with_suffix(".damaged"))
    return done


@dataclass
class StudyRun:
    """What :func:`run_study` did."""

    out_dir: Path
    n_cases: int
    ran: int  # cases run now
    skipped: int  # cases already in the dataset
    seconds: float
    workers: int
    rows: list[dict] = field(default_factory=list)

    @property
    def cases_per_s(self) -> float:
        return self.ran / self.seconds if self.seconds > 0 else float("nan")


def _manifest(design, seed: int, chain: str, chunk: int) -> dict:
    return {"version": MANIFEST_VERSION, "design": design.name, "design_digest": design_digest(design),
            "design_json": design.to_dict(), "seed": int(seed), "chain": chain, "chunk": int(chunk), "space": SPACE}


def _check_dir(out_dir: Path, manifest: dict) -> None:
    """Create the study directory or check the one there is the same study."""
    if out_dir.exists() and not out_dir.is_dir():
        raise StudyError(f"--out {out_dir}: exists and is not a directory")
    mf = out_dir / MANIFEST
    if out_dir.is_dir() and not mf.exists() and any(out_dir.iterdir()):
        raise StudyError(f"--out {out_dir}: a directory that holds other files and no {MANIFEST}: not a study "
                         "this command can resume; give a new or empty directory")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        (out_dir / RESULTS).mkdir(exist_ok=True)
    except OSError as e:
        raise StudyError(f"--out {out_dir}: cannot create the study directory ({e.strerror or e})") from None
    if not os.access(out_dir, os.W_OK) or not os.access(out_dir / RESULTS, os.W_OK):
        raise StudyError(f"--out {out_dir}: not writable")
    if not mf.exists():
        tmp = out_dir / f".{MANIFEST}.tmp"
        tmp.write_text(json.dumps(manifest, indent=1) + "\n")
        os.replace(tmp, mf)
        return
    try:
        old = json.loads(mf.read_text())
    except (OSError, ValueError) as e:
        raise StudyError(f"--out {out_dir}: {MANIFEST} is not readable JSON ({e}); give a new directory") from None
    keys = ("version", "design", "design_digest", "seed", "chain", "chunk", "space")
    diff = [k for k in keys if old.get(k) != json.loads(json.dumps(manifest[k]))]
    if diff:
        said = "; ".join(f"{k}: {json.dumps(old.get(k))[:60]} there, {json.dumps(manifest[k])[:60]} now"
                         for k in diff if k not in ("design_json",))
        raise StudyError(f"--out {out_dir} holds another study ({said}): re-run with the same design, seed "
                         "and chain to resume it, or give a new directory")


def _client(workers: int | None, scheduler: str | None):
    from distributed import Client, LocalCluster

    if scheduler:
        if not scheduler.startswith(("tcp://", "tls://", "inproc://", "ucx://")):
            raise StudyError(f"--scheduler must be an address such as tcp://127.0.0.1:8786, got {scheduler!r}")
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as e:
            raise StudyError(f"--scheduler {scheduler}: cannot connect ({e})") from None
        return client, None
    n = workers or min(2, os.cpu_count() or 1)
    if not log.isEnabledFor(logging.INFO):  # the in-process scheduler's chatter, unless -v
        logging.getLogger("distributed").setLevel(logging.WARNING)
    # loopback only; its HTTP server (no dashboard without bokeh) on a free port, not 8787
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                           dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR)
    return Client(cluster), cluster


def _n_workers(client) -> int:
    try:
        info = client.scheduler_info(n_workers=-1)  # recent distributed lists only some workers by default
    except TypeError:
        info = client.scheduler_info()
    return len(info.get("workers", {}))


def _progress(total: int, initial: int, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="case", desc="study", file=sys.stderr, disable=not enabled,
                dynamic_ncols=True, smoothing=0.1)


def run_study(design, n_cases: int, out_dir, *, workers: int | None = None, scheduler: str | None = None,
              seed: int = 0, chain: str = "fast", chunk: int = 8, progress: bool = True,
              max_chunks: int | None = None) -> StudyRun:
    """Run (or resume, or extend) a study; see the module docstring.

    Parameters
    ----------
    design : Design, path or built-in name
    n_cases : int
        Cases in the study (``chain="both"``: each case on both chains, two rows).
    out_dir : path
        The study directory: ``manifest.json`` and ``results.parquet/`` (created).
    workers : int, optional
        Worker processes of the local cluster (default 2, or the cores there are).
    scheduler : str, optional
        Address of a running Dask scheduler instead of a local cluster.
    chunk : int
        Cases per task.
    max_chunks : int, optional
        Stop after this many chunks have been written (tests, benchmarks).

    Raises
    ------
    StudyError, DesignError
        A bad argument, directory or manifest; an unknown design.
    """
    from ctbot.fiducial import load_design

    design = load_design(design)
    if isinstance(n_cases, bool) or not isinstance(n_cases, (int, np.integer)) or n_cases < 1:
        raise StudyError(f"--cases must be a whole number >= 1, got {n_cases!r}")
    if chain not in CHAINS:
        raise StudyError(f"--chain must be one of {', '.join(CHAINS)}, got {chain!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise StudyError(f"--seed must be a whole number >= 0, got {seed!r}")
    if workers is not None and (workers < 1 or scheduler):
        raise StudyError("--workers must be >= 1, and is not given with --scheduler"
                         if workers >= 1 else f"--workers must be >= 1, got {workers}")
    if chunk < 1:
        raise StudyError(f"chunk must be >= 1, got {chunk}")
    if chain in ("physics", "both"):
        try:
            import spekpy  # noqa: F401
            import xraylib  # noqa: F401
        except ImportError as e:
            raise StudyError(f"--chain {chain} needs the physics chain's packages: pip install 'ctbot[sim]' "
                             f"({e.name} is missing)") from None
    out_dir = Path(out_dir)
    _check_dir(out_dir, _manifest(design, seed, chain, chunk))
    results = out_dir / RESULTS
    done = _done_cases(results)
    todo = [i for i in range(int(n_cases)) if i not in done]
    chunks = [todo[k:k + chunk] for k in range(0, len(todo), chunk)]
    skipped = int(n_cases) - len(todo)
    t0 = time.perf_counter()
    ran = 0
    n_workers = 0
    if chunks:
        client, cluster = _client(workers, scheduler)
        try:
            n_workers = _n_workers(client) if scheduler else (workers or min(2, os.cpu_count() or 1))
            if scheduler and n_workers == 0:
                try:
                    client.wait_for_workers(1, timeout=60)
                except TimeoutError:
                    raise StudyError(f"--scheduler {scheduler}: no worker joined in 60 s (start one: "
                                     f"dask worker {scheduler})") from None
                n_workers = _n_workers(client)
            from distributed import as_completed

            data = design.to_dict()
            futs = [client.submit(run_chunk, data, design.name, seed, c, chain, pure=False,
                                  key=f"study-{design_digest(design)}-{seed}-{chain}-{c[0]}") for c in chunks]
            first = {f.key: c[0] for f, c in zip(futs, chunks)}
            bar = _progress(int(n_cases), skipped, progress)
            written = 0
            try:
                for fut in as_completed(futs):
                    try:
                        rows = fut.result()
                    except Exception as e:  # noqa: BLE001 - the cluster's failure (a case's own is a row)
                        raise StudyError(
                            f"the chunk from case {first[fut.key]} failed on the cluster ({type(e).__name__}: {e}); "
                            "is ctbot installed on every worker (pip install 'ctbot[study]')? The chunks written "
                            "are kept: run the same command again to resume") from e
                    _write_chunk(results, rows)
                    n = len({r["case"] for r in rows})
                    ran += n
                    bar.update(n)
                    written += 1
                    if max_chunks is not None and written >= max_chunks:
                        for f in futs:
                            f.cancel()
                        break
            finally:
                bar.close()
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    secs = time.perf_counter() - t0
    return StudyRun(out_dir, int(n_cases), ran, skipped, secs, n_workers)


def summarise(rows: list[dict]) -> dict:
    """The study's figures per chain: cases, shares ok / failed / ambiguous / error, TRE80 of
    the accepted (median, 95th percentile, max of the worst of six points), the share of
    accepted cases inside their 95 % bound, silent wrongs (ok with err80 > 2 mm), median
    time per slice (render + register) and per registration."""
    out = {}
    for chain in sorted({r["chain"] for r in rows}):
        g = [r for r in rows if r["chain"] == chain]
        ok = [r for r in g if r["status"] == "ok"]
        e6 = np.array([r["err6_max_mm"] for r in ok], float)
        inb = [r["err_mm"] <= r["bound95_mm"] for r in ok if math.isfinite(r["err_mm"])]

        def q(a, p):
            return float(np.percentile(a, p)) if len(a) else None

        out[chain] = {
            "cases": len(g),
            **{f"{k}_share": (sum(r["status"] == k for r in g) / len(g)) for k in ("ok", "failed", "ambiguous", "error")},
            "tre80_median_mm": q(e6, 50), "tre80_p95_mm": q(e6, 95), "tre80_max_mm": q(e6, 100),
            "predicted_tre_median_mm": q(np.array([r["predicted_tre_mm"] for r in ok], float), 50),
            "in_bound95_share": (sum(inb) / len(inb)) if inb else None,
            "silent_wrong": int(np.sum(e6 > 2.0)),
            "slice_ms_median": q(np.array([r["total_ms"] for r in g], float), 50),
            "register_ms_median": q(np.array([r["register_ms"] for r in g], float), 50),
        }
    return out


def as_dict(run: StudyRun) -> dict:
    d = asdict(run)
    d.pop("rows", None)
    d["out_dir"] = str(run.out_dir)
    d["cases_per_s"] = run.cases_per_s
    return d
