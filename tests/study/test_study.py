"""``ctbot design study``: a real Dask scheduler + worker pair, resume after a kill, reproducibility, bad input."""

from __future__ import annotations

import json
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")
pytest.importorskip("pyarrow")

from ctbot.errors import DesignError  # noqa: E402
from ctbot.study.run import StudyError, draw_setting, read_results, run_study  # noqa: E402

BIN = Path(sys.executable).parent
# what a case's outcome is (not when or where it ran)
VOLATILE = ("render_ms", "register_ms", "total_ms", "cpu_ms", "worker_rss_mb", "worker")


def _outcome(rows):
    """The rows without their timing and place; NaN (no error for a failed case) as None, to compare."""
    return [{k: (None if isinstance(v, float) and v != v else v) for k, v in r.items() if k not in VOLATILE}
            for r in rows]


class _Proc:
    """A child process whose merged stdout/stderr lines are read by a thread; ``wait_for``
    blocks until a line matches (or the deadline passes, or the child exits)."""

    def __init__(self, argv, cwd=None):
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=cwd, env=env,
                                  start_new_session=True)
        self.lines: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def wait_for(self, pattern, timeout=60.0):
        end = time.monotonic() + timeout
        while True:
            try:
                line = self.lines.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"timed out waiting for {pattern!r}; output: {''.join(self.seen)[-2000:]}") from None
            if line is None:
                raise AssertionError(f"{self.p.args[0]} exited ({self.p.wait()}) before {pattern!r}: "
                                     f"{''.join(self.seen)[-2000:]}")
            self.seen.append(line)
            m = re.search(pattern, line)
            if m:
                return m

    def stop(self):
        if self.p.poll() is None:
            os.killpg(self.p.pid, signal.SIGTERM)
            try:
                self.p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(self.p.pid, signal.SIGKILL)
                self.p.wait()


@pytest.fixture
def dask_pair():
    """``dask scheduler`` and ``dask worker`` as separate processes on loopback (free ports)."""
    procs = []
    try:
        sch = _Proc([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", "0",
                     "--dashboard-address", "127.0.0.1:0", "--no-show"])
        procs.append(sch)
        addr = sch.wait_for(r"Scheduler at:\s+(tcp://127\.0\.0\.1:\d+)").group(1)
        wk = _Proc([str(BIN / "dask"), "worker", addr, "--nworkers", "1", "--nthreads", "1", "--host", "127.0.0.1",
                    "--no-dashboard"])
        procs.append(wk)
        sch.wait_for(r"Register worker")
        yield addr, wk
    finally:
        for p in reversed(procs):
            p.stop()


def test_a_study_runs_on_a_real_scheduler_and_worker_and_matches_a_local_run(dask_pair, tmp_path):
    addr, wk = dask_pair
    r = run_study("ctbot-cube", 4, tmp_path / "remote", scheduler=addr, seed=11, chunk=2, progress=False)
    assert (r.ran, r.skipped, r.workers) == (4, 0, 1)
    rows = read_results(tmp_path / "remote")
    assert [x["case"] for x in rows] == [0, 1, 2, 3]
    # every case ran in the worker process, not here
    assert all(x["worker"].rsplit(":", 1)[1] != str(os.getpid()) for x in rows)
    assert all(x["status"] in ("ok", "failed", "ambiguous") for x in rows), [x["reason"] for x in rows]
    assert any(x["status"] == "ok" for x in rows)
    # the same seed on a local cluster: the same cases, the same outcomes
    run_study("ctbot-cube", 4, tmp_path / "local", workers=1, seed=11, chunk=2, progress=False)
    assert _outcome(read_results(tmp_path / "local")) == _outcome(rows)


def test_a_killed_study_resumes_to_the_rows_of_an_uninterrupted_run(tmp_path):
    out = tmp_path / "killed"
    argv = [sys.executable, "-m", "ctbot", "design", "study", "ctbot-cube", "--cases", "8", "--chunk", "1",
            "--workers", "1", "--seed", "5", "--out", str(out)]
    p = _Proc(argv)
    try:
        # wait (on the progress bar's lines) until some chunks are written, then kill the whole process group
        p.wait_for(r"study:\s+\d+%\|.*\| [2-6]/8", timeout=120)
        os.killpg(p.p.pid, signal.SIGKILL)
        p.p.wait()
    finally:
        p.stop()
    parts = sorted((out / "results.parquet").glob("part-*.parquet"))
    assert 2 <= len(parts) < 8, parts  # interrupted mid-way
    before = read_results(out)
    r = run_study("ctbot-cube", 8, out, workers=1, seed=5, chunk=1, progress=False)
    assert r.skipped == len({x["case"] for x in before}) and r.ran == 8 - r.skipped
    resumed = read_results(out)
    assert [x["case"] for x in resumed] == list(range(8))
    ref = tmp_path / "whole"
    run_study("ctbot-cube", 8, ref, workers=1, seed=5, chunk=3, progress=False)
    assert _outcome(resumed) == _outcome(read_results(ref))
    # a third run has nothing left to do
    again = run_study("ctbot-cube", 8, out, workers=1, seed=5, chunk=1, progress=False)
    assert (again.ran, again.skipped) == (0, 8)


def test_case_parameters_depend_only_on_seed_and_index():
    a = [draw_setting("ctbot-facecube", 3, i, "fast") for i in range(40)]
    assert a == [draw_setting("ctbot-facecube", 3, i, "fast") for i in range(40)]
    b = [draw_setting("ctbot-facecube", 4, i, "fast") for i in range(40)]
    assert sum(x == y for x, y in zip(a, b)) == 0
    # the study samples every setting it reports on
    assert {s.pixel_mm for s in a} == {0.5, 0.65, 0.8} and {s.slab_mm for s in a} == {1.0, 2.0, 3.0, 5.0}
    assert any(s.near_end for s in a) and any(s.n_blobs for s in a) and len({s.dose for s in a}) == 4
    # the physics chain: the same draw, a grid for its pixel size, no clutter
    ph = draw_setting("ctbot-facecube", 3, 7, "physics")
    assert (ph.pixel_mm, ph.slab_mm, ph.tilt_deg, ph.seed) == (a[7].pixel_mm, a[7].slab_mm, a[7].tilt_deg, a[7].seed)
    assert ph.n_blobs == 0 and ph.shape in (200, 256, 320)


def test_a_study_and_its_report(tmp_path):
    out = tmp_path / "s"
    res = subprocess.run([sys.executable, "-m", "ctbot", "design", "study", "ctbot-facecube", "--cases", "3",
                          "--chunk", "2", "--workers", "1", "--seed", "2", "--out", str(out), "--json",
                          "--no-progress"], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    s = json.loads(res.stdout)
    assert s["run"]["ran"] == 3 and s["by_chain"]["fast"]["cases"] == 3
    html = (out / "report.html").read_text()
    assert "data:image/png;base64," in html and "ctbot-facecube" in html
    assert (out / "study.png").stat().st_size > 10_000
    summ = json.loads((out / "summary.json").read_text())
    assert summ["by_chain"]["fast"]["cases"] == 3
    rows = read_results(out)
    assert {"pixel_mm", "slab_mm", "tilt_deg", "dose", "clutter", "near_end", "status", "reason", "err6_max_mm",
            "predicted_tre_mm", "bound95_mm", "total_ms"} <= set(rows[0])


def test_bad_input_is_refused_with_a_clear_message(tmp_path):
    with pytest.raises(DesignError, match="no-such-design"):
        run_study("no-such-design", 2, tmp_path / "a", workers=1, progress=False)
    f = tmp_path / "file.txt"
    f.write_text("x")
    with pytest.raises(StudyError, match="exists and is not a directory"):
        run_study("ctbot-cube", 2, f, workers=1, progress=False)
    with pytest.raises(StudyError, match="cannot create the study directory"):
        run_study("ctbot-cube", 2, f / "sub", workers=1, progress=False)
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "notes.txt").write_text("mine")
    with pytest.raises(StudyError, match="holds other files and no manifest.json"):
        run_study("ctbot-cube", 2, tmp_path / "home", workers=1, progress=False)
    assert sorted(p.name for p in (tmp_path / "home").iterdir()) == ["notes.txt"]
    with pytest.raises(StudyError, match="--cases must be a whole number >= 1"):
        run_study("ctbot-cube", 0, tmp_path / "b", workers=1, progress=False)
    with pytest.raises(StudyError, match="--scheduler must be an address"):
        run_study("ctbot-cube", 1, tmp_path / "c", scheduler="127.0.0.1:1", progress=False)
    # a manifest of another study: refused, naming what differs, and nothing stored is touched
    d = tmp_path / "m"
    run_study("ctbot-cube", 1, d, workers=1, seed=1, progress=False)
    before = sorted(p.name for p in (d / "results.parquet").iterdir())
    with pytest.raises(StudyError, match=r"holds another study \(seed: 1 there, 2 now\)"):
        run_study("ctbot-cube", 1, d, workers=1, seed=2, progress=False)
    with pytest.raises(StudyError, match="design: \"ctbot-cube\" there, \"zframe\" now"):
        run_study("zframe", 1, d, workers=1, seed=1, progress=False)
    assert sorted(p.name for p in (d / "results.parquet").iterdir()) == before
    # the command line: exit 2 and one line
    res = subprocess.run([sys.executable, "-m", "ctbot", "design", "study", "ctbot-cube", "--cases", "1", "--seed", "3",
                          "--out", str(d)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.startswith("ctbot design study: error: ") and "seed" in res.stderr


def test_both_chains_give_two_rows_per_case_with_the_same_setting():
    from ctbot.fiducial import builtin_design
    from ctbot.study.run import run_chunk

    i = next(k for k in range(100) if draw_setting("ctbot-cube", 4, k, "physics").shape == 200)  # the smallest grid
    rows = run_chunk(builtin_design("ctbot-cube").to_dict(), "ctbot-cube", 4, [i], "both")
    assert [r["chain"] for r in rows] == ["fast", "physics"] and {r["case"] for r in rows} == {i}
    keys = ("pixel_mm", "slab_mm", "tilt_deg", "dose", "near_end", "case_seed")
    assert [rows[0][k] for k in keys] == [rows[1][k] for k in keys]
    assert rows[1]["shape"] == 200 and rows[1]["n_blobs"] == 0
    assert all(r["status"] in ("ok", "failed", "ambiguous") for r in rows), [r["reason"] for r in rows]


def test_a_damaged_chunk_file_is_set_aside_and_its_cases_run_again(tmp_path):
    d = tmp_path / "s"
    run_study("ctbot-cube", 2, d, workers=1, seed=9, chunk=1, progress=False)
    good = read_results(d)
    part = sorted((d / "results.parquet").glob("part-*.parquet"))[1]
    part.write_bytes(b"not parquet")  # as a disk fault would leave it
    (d / "results.parquet" / ".part-00000007-00000007.parquet.tmp").write_bytes(b"half")  # a write cut short
    r = run_study("ctbot-cube", 2, d, workers=1, seed=9, chunk=1, progress=False)
    assert (r.ran, r.skipped) == (1, 1)
    assert part.with_suffix(".damaged").read_bytes() == b"not parquet"  # kept, not deleted
    assert _outcome(read_results(d)) == _outcome(good)
