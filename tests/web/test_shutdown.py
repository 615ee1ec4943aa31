"""Stopping the servers with signals: real processes, real sockets, no mocks.

- ``ctbot demo`` ended by SIGTERM / SIGINT stops its ``robot-sim`` and ``serve`` children;
- ``ctbot serve`` with a WebSocket client and a DICOM association open exits 0 on SIGTERM,
  its DICOM and web ports closed, the store closed with a ``server_stopped`` event;
- :class:`ctbot.cli.procs.ChildProcess` leaves no child behind when one fails to start.
"""

import json
import os
import queue
import re
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from ctbot.cli.procs import ChildProcess

TOKEN = "shutdown-test-token-0123456789"


# ---------------------------------------------------------------------- helpers


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def _children(pid: int) -> dict[int, str]:
    """``{pid: command line}`` of the processes whose parent is ``pid``."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == pid:
                out[int(d.name)] = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue
    return out


def _until(pred, timeout: float, what: str):
    """Poll ``pred`` (processes that are not ours cannot be waited for) until true or ``timeout``."""
    end = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > end:
            raise AssertionError(f"timed out ({timeout} s) waiting for {what}")
        time.sleep(0.05)


class Lines:
    """A child's stdout read by a thread; :meth:`wait_for` a line matching a pattern."""

    def __init__(self, stream):
        self.q: queue.Queue = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream):
        for line in stream:
            self.q.put(line.rstrip("\n"))
        self.q.put(None)

    def wait_for(self, pattern: str, timeout: float = 120.0) -> re.Match:
        end = time.monotonic() + timeout
        while True:
            try:
                line = self.q.get(timeout=max(0.01, end - time.monotonic()))
            except queue.Empty:
                raise AssertionError(f"no line matching {pattern!r} within {timeout} s; got {self.seen[-20:]}")
            if line is None:
                raise AssertionError(f"output ended before a line matching {pattern!r}; got {self.seen[-20:]}")
            self.seen.append(line)
            m = re.search(pattern, line)
            if m:
                return m


@pytest.fixture
def reap():
    """Kills whatever a failed test left running (by pid, the processes it started)."""
    procs: list[subprocess.Popen] = []
    pids: list[int] = []
    yield procs, pids
    for p in procs:
        if p.poll() is None:
            p.kill()
            p.wait(10)
    for pid in pids:
        if _alive(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def _start_demo(args, reap):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen([sys.executable, "-m", "ctbot", "demo", *args], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=env)
    reap[0].append(p)
    err: list[str] = []
    threading.Thread(target=lambda: err.extend(p.stderr), daemon=True).start()
    return p, Lines(p.stdout), err


def _demo_children(p, reap) -> dict[int, str]:
    kids = _children(p.pid)
    reap[1].extend(kids)
    assert sorted("robot-sim" in c for c in kids.values()) == [False, True], kids
    assert sum(" serve " in c for c in kids.values()) == 1, kids
    return kids


# ---------------------------------------------------------------------- ctbot demo


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_demo_stopped_by_a_signal_stops_its_servers(sig, reap):
    p, out, err = _start_demo(["--port", "0"], reap)
    m = out.wait_for(r"Ctrl\+C to stop \(servers: robot-sim pid (\d+), serve pid (\d+)\)")
    kids = _demo_children(p, reap)
    assert set(kids) == {int(m.group(1)), int(m.group(2))}
    p.send_signal(sig)
    assert p.wait(10) == 0  # stopping the interactive demo is its normal end
    _until(lambda: not any(_alive(pid) for pid in kids), 10, f"the demo's children {sorted(kids)} to exit")
    assert any(f"{sig.name}: servers stopped" in line for line in err), err[-20:]


@pytest.mark.slow
def test_headless_demo_cut_short_by_sigterm_stops_its_servers(reap):
    p, out, err = _start_demo(["--headless", "--seed", "5"], reap)
    out.wait_for(r"^scanner: \d+ slices sent")  # mid-run: the servers are up, the script is waiting on them
    kids = _demo_children(p, reap)
    p.send_signal(signal.SIGTERM)
    assert p.wait(10) == 128 + signal.SIGTERM  # the run did not complete
    _until(lambda: not any(_alive(pid) for pid in kids), 10, f"the demo's children {sorted(kids)} to exit")
    assert not any(line.startswith("FINAL ERROR") for line in out.seen)


# ---------------------------------------------------------------------- ctbot serve


def test_serve_exits_on_sigterm_with_a_websocket_and_an_association_open(tmp_path, reap):
    from pynetdicom import AE
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    store = tmp_path / "store"
    p = subprocess.Popen([sys.executable, "-m", "ctbot", "serve", "--store", str(store), "--port", "0",
                          "--dicom-port", "0", "--robot", "none"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True, env={**os.environ, "CTBOT_TOKEN": TOKEN})
    reap[0].append(p)
    err: list[str] = []
    threading.Thread(target=lambda: err.extend(p.stderr), daemon=True).start()
    m = Lines(p.stdout).wait_for(r"ready web=([\d.]+):(\d+) dicom=([\d.]+):(\d+)", timeout=60)
    web = (m.group(1), int(m.group(2)))
    dicom = (m.group(3), int(m.group(4)))
    ae = AE(ae_title="SCANNER")
    ae.add_requested_context("1.2.840.10008.1.1")
    with connect(f"ws://{web[0]}:{web[1]}/ws", open_timeout=10) as ws:
        ws.send(json.dumps({"type": "auth", "token": TOKEN}))
        assert '"hello"' in ws.recv(timeout=10)
        assoc = ae.associate(*dicom, ae_title="CTBOT")
        assert assoc.is_established
        assert assoc.send_c_echo().Status == 0
        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        with pytest.raises(ConnectionClosed) as closed:
            ws.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001  # closed by the server: going away
        assert p.wait(10) == 0
    elapsed = time.monotonic() - t0
    assert elapsed < 8, f"shutdown took {elapsed:.1f} s"
    # the open association was aborted; nothing listens any more
    _until(lambda: not assoc.is_established, 10, "the association to end")
    for port in (dicom, web):
        with pytest.raises(ConnectionRefusedError):
            socket.create_connection(port, timeout=5).close()
    text = "".join(err)
    assert "SIGTERM: shutting down" in text and "ctbot serve: stopped" in text, text[-2000:]
    assert "Traceback" not in text, text[-2000:]
    db = sqlite3.connect(store / "ctbot.sqlite3")
    try:
        last = db.execute("SELECT kind FROM events ORDER BY seq DESC LIMIT 1").fetchone()[0]
    finally:
        db.close()
    assert last == "server_stopped"  # the cleanup ran: the store was closed properly


# ---------------------------------------------------------------------- ChildProcess


def test_child_that_exits_before_ready_is_reported():
    with pytest.raises(RuntimeError, match=r"ctbot robot-sim exited early \(status 2\)"):
        ChildProcess(["robot-sim", "--port", "0", "--watchdog-ms", "0"], r"listening on")


def test_child_not_ready_in_time_is_stopped(reap):
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="did not get ready within 3 s"):
        ChildProcess(["robot-sim", "--port", "0"], r"a line robot-sim never prints", timeout=3)
    assert time.monotonic() - t0 < 10
    assert not [pid for pid, c in _children(os.getpid()).items() if "robot-sim" in c and _alive(pid)]


def test_child_stop_returns_its_status_and_reads_its_output():
    sim = ChildProcess(["robot-sim", "--port", "0"], r"listening on ([\d.]+):(\d+)")
    assert _alive(sim.pid) and sim.returncode is None
    assert sim.lines[-1].startswith("ctbot robot-sim listening on")
    assert sim.stop() == 0  # robot-sim exits cleanly on SIGTERM
    assert not _alive(sim.pid) and sim.stop() == 0  # idempotent


@pytest.mark.parametrize("which", ["--dicom-port", "--port"])
def test_serve_on_a_busy_port_says_so_in_one_line_and_exits_2(tmp_path, which):
    """Issue 14.8: a port already in use is an operator's error, not a traceback."""
    import socket
    import subprocess
    import sys

    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    other = "--port" if which == "--dicom-port" else "--dicom-port"
    try:
        r = subprocess.run([sys.executable, "-m", "ctbot", "serve", "--store", str(tmp_path / "st"), "--robot", "none",
                            which, str(port), other, "0"], capture_output=True, text=True, timeout=60)
    finally:
        busy.close()
    assert r.returncode == 2
    lines = [line for line in r.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("ctbot serve: error: cannot listen") and which in lines[0]
    assert "Traceback" not in r.stderr
