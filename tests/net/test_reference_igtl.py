"""Interoperability with the REFERENCE OpenIGTLink C++ library (Debian's libopenigtlink-dev 1.11).

Real processes on both sides: ``ctbot robot-sim`` against ``tests/peers/igtl_peer.cpp`` playing a
navigation as 3D Slicer's OpenIGTLinkIF / ProstateBRP does (RAS on the wire, the library's
``GET_TRANS``), and ctbot's :class:`RobotClient` against the same program playing a minimal BRP
robot on ``igtl::ServerSocket``. The peer is compiled with g++ on first use (``build/peers/``);
without g++ or the library the tests are skipped, and fail when ``CI`` is set.
"""

import asyncio
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ctbot.net.brp import Code
from ctbot.net.robot_client import RobotClient
from ctbot.robot import builtin_geometry, fk, guide_frame, home_joints, reachable

REPO = Path(__file__).resolve().parents[2]
PEER_SRC = REPO / "tests" / "peers" / "igtl_peer.cpp"
BUILD_DIR = REPO / "build" / "peers"
IGTL_INCLUDE = Path("/usr/include/openigtlink")
F = np.diag([-1.0, -1.0, 1.0, 1.0])  #: RAS <- LPS (and back)
ANSWER_TYPES = {"STRING", "STATUS", "TRANSFORM"}


# --------------------------------------------------------------------------- the C++ peer


def _missing(what: str):
    msg = f"{what}: the reference OpenIGTLink peer cannot be built (apt-get install g++ libopenigtlink-dev)"
    if os.environ.get("CI"):
        pytest.fail(f"{msg}; CI is set, so this is a failure: `make test` must install them")
    pytest.skip(msg)


@pytest.fixture(scope="session")
def igtl_peer() -> Path:
    """The compiled ``igtl_peer`` (rebuilt when missing or older than its source)."""
    gxx = shutil.which("g++")
    if gxx is None:
        _missing("g++ is not installed")
    if not (IGTL_INCLUDE / "igtlMessageHeader.h").exists():
        _missing(f"the OpenIGTLink headers are not in {IGTL_INCLUDE}")
    libs = [Path("/usr/lib/libOpenIGTLink.so"), *Path("/usr/lib").glob("*/libOpenIGTLink.so")]
    if not any(p.exists() for p in libs):
        _missing("libOpenIGTLink.so is not installed")
    exe = BUILD_DIR / "igtl_peer"
    if not exe.exists() or exe.stat().st_mtime < PEER_SRC.stat().st_mtime:
        BUILD_DIR.mkdir(parents=True, exist_ok=True)
        tmp = BUILD_DIR / f"igtl_peer.{os.getpid()}.tmp"
        r = subprocess.run([gxx, "-O1", "-std=c++17", f"-I{IGTL_INCLUDE}", str(PEER_SRC), "-lOpenIGTLink",
                            "-pthread", "-o", str(tmp)], capture_output=True, text=True, timeout=180)
        assert r.returncode == 0, f"g++ could not build {PEER_SRC.name}:\n{r.stderr[-4000:]}"
        os.replace(tmp, exe)
    return exe


def _start_listening(cmd: list, tmp_path: Path, name: str, pattern: str):
    """Start a server process with stdout/stderr in files; wait for its 'listening on' line."""
    out, err = tmp_path / f"{name}.out", tmp_path / f"{name}.err"
    p = subprocess.Popen(cmd, stdout=out.open("w"), stderr=err.open("w"), text=True,
                         env=dict(os.environ, PYTHONUNBUFFERED="1"))
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        first = out.read_text().split("\n", 1)[0]
        m = re.match(pattern, first)
        if m:
            return p, int(m.group(1)), out, err
        if p.poll() is not None:
            break
        time.sleep(0.02)
    _stop(p)
    raise AssertionError(f"{name} did not start: stdout {out.read_text()[:500]!r}, stderr {err.read_text()[-2000:]}")


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(5)
        except subprocess.TimeoutExpired:  # pragma: no cover
            p.kill()
            p.wait()


@pytest.fixture
def robot_sim(tmp_path):
    """``ctbot robot-sim --port 0`` as a separate process: (process, port)."""
    p, port, _, _ = _start_listening([sys.executable, "-m", "ctbot", "robot-sim", "--port", "0"], tmp_path, "sim",
                                       r"ctbot robot-sim listening on 127\.0\.0\.1:(\d+)")
    yield p, port
    _stop(p)


@pytest.fixture
def cpp_robot(igtl_peer, tmp_path):
    """``igtl_peer robot 0``: (process, port, stdout file)."""
    p, port, out, _ = _start_listening([str(igtl_peer), "robot", "0"], tmp_path, "cpp-robot",
                                       r"igtl_peer robot listening on 127\.0\.0\.1:(\d+)")
    yield p, port, out
    _stop(p)


def _rows(M) -> str:
    """The 12 numbers of a script's CLB / TGT line: the first three rows of the 4x4."""
    return " ".join(f"{x:.9g}" for x in np.asarray(M, float)[:3].ravel())


class NavRun:
    """What one ``igtl_peer nav`` run received (``rx``) and sent (``tx``)."""

    def __init__(self, proc: subprocess.CompletedProcess):
        self.returncode = proc.returncode
        self.rx = [json.loads(l) for l in proc.stdout.splitlines() if l.startswith("{")]
        self.tx = [json.loads(l) for l in proc.stderr.splitlines() if l.startswith("{")]
        self.errors = "\n".join(l for l in proc.stderr.splitlines() if not l.startswith("{"))

    def check(self):
        assert self.returncode == 0, f"igtl_peer nav exited {self.returncode}: {self.errors}\nreceived: {self.rx}"
        return self

    def of(self, device: str, type_: str | None = None) -> list:
        return [m for m in self.rx if m["device"] == device and (type_ is None or m["type"] == type_)]


def run_nav(peer: Path, port: int, script: str, tmp_path: Path, *, v2: bool = False, timeout_s: float = 5.0) -> NavRun:
    path = tmp_path / f"script-{time.monotonic_ns()}.txt"
    path.write_text(script)
    cmd = [str(peer), "nav", "127.0.0.1", str(port), "--script", str(path), "--timeout", str(timeout_s)]
    if v2:
        cmd.append("--v2")
    return NavRun(subprocess.run(cmd, capture_output=True, text=True, timeout=20))


# --------------------------------------------------------------------------- geometry


@pytest.fixture
def case(patient_T_base):
    """LPS ``patient_T_base`` and a reachable LPS ``patient_T_target`` whose mirror (the same numbers
    read in the other frame) is not: the depth reported tells which frame the robot used."""
    d = np.array([0.25, -0.15, 1.0])
    T = patient_T_base @ guide_frame(np.array([6.0, -4.0, 60.0]), d / np.linalg.norm(d))
    depth = lps_depth(patient_T_base, T)
    assert depth is not None
    mirror = lps_depth(patient_T_base, F @ T)
    assert mirror is None or abs(mirror - depth) > 1.0
    return patient_T_base, T, depth


def lps_depth(patient_T_base, patient_T_target) -> float | None:
    """Insertion depth (mm) the robot geometry gives for an LPS target; None if unreachable."""
    geom = builtin_geometry()
    B = np.linalg.inv(patient_T_base) @ patient_T_target
    t, d = B[:3, 3], B[:3, 2] / np.linalg.norm(B[:3, 2])
    if d[2] <= 1e-6:
        return None
    depth = (t[2] - geom.guide_exit_z) / d[2]
    lo, hi = geom.needle.depth_range
    if not lo <= depth <= hi:
        return None
    return depth if reachable(geom, t - depth * d, d).ok else None


def home_patient_T_guide(patient_T_base) -> np.ndarray:
    geom = builtin_geometry()
    entry, d = fk(geom, home_joints(geom))
    return patient_T_base @ guide_frame(entry, d)


def same_target(A, B, atol_mm=1e-3) -> bool:
    """Same target point and needle direction (roll is ignored by BRP targets)."""
    A, B = np.asarray(A, float), np.asarray(B, float)
    return np.allclose(A[:3, 3], B[:3, 3], atol=atol_mm) and np.allclose(A[:3, 2], B[:3, 2], atol=1e-4)


def arm_script(ras_T_base, ras_T_target) -> str:
    """START_UP, CALIBRATION + CLB_, TARGETING + TGT_, each waited for, as a navigation would."""
    return f"""
CMD START_UP
WAIT STRING ACK_0001
WAIT STATUS START_UP 1
CMD CALIBRATION
WAIT STRING ACK_0002
WAIT STATUS CALIBRATION 1
CLB {_rows(ras_T_base)}
WAIT TRANSFORM ACK_0003
WAIT STATUS CALIBRATION 1
CMD TARGETING
WAIT STRING ACK_0004
WAIT STATUS TARGETING 1
TGT {_rows(ras_T_target)}
WAIT TRANSFORM ACK_0005
WAIT STATUS TARGET 1
WAIT TRANSFORM REACHABLE_TARGET
"""


# --------------------------------------------------------------------------- C++ navigation -> robot-sim


def test_slicer_target_in_ras_reaches_the_lps_point(igtl_peer, robot_sim, case, tmp_path):
    """The C++ peer plays Slicer: CLB_ and TGT_ in RAS. The robot reports the depth of the LPS target."""
    _, port = robot_sim
    P_T_B, T, depth = case
    run = run_nav(igtl_peer, port, arm_script(F @ P_T_B, F @ T), tmp_path).check()
    assert {m["type"] for m in run.rx} <= ANSWER_TYPES
    assert all(m["header_version"] == 1 and m["message_id"] == 0 and m["crc_ok"] for m in run.rx)
    assert np.allclose(run.of("ACK_0005", "TRANSFORM")[0]["matrix"], F @ T, atol=1e-4)
    (st,) = run.of("TARGET", "STATUS")
    m = re.search(r"insertion depth (-?\d+\.\d) mm", st["status"])
    assert m, st
    assert abs(float(m.group(1)) - depth) <= 0.051, (st["status"], depth)
    (reach,) = run.of("REACHABLE_TARGET", "TRANSFORM")
    assert same_target(reach["matrix"], F @ T), "REACHABLE_TARGET must be the target as sent (RAS)"


def test_untagged_transforms_are_read_as_ras(igtl_peer, robot_sim, case, tmp_path):
    """The absolute check: CLB_ untagged (so RAS, the default) and TGT_ tagged ``coordinate_frame: LPS``
    (ctbot's documented header-v2 option) carrying the LPS target. Only if the robot reads the untagged
    matrix as RAS do the two meet at the LPS depth; read as LPS, the target would be its mirror."""
    _, port = robot_sim
    P_T_B, T, depth = case
    script = arm_script(F @ P_T_B, T).replace("\nTGT ", "\nMETA coordinate_frame LPS\nTGT ")
    run = run_nav(igtl_peer, port, script, tmp_path, v2=True).check()
    assert [t["device"] for t in run.tx if t["tx"] == "TRANSFORM"] == ["CLB_0003", "TGT_0005"]
    (st,) = run.of("TARGET", "STATUS")
    m = re.search(r"insertion depth (-?\d+\.\d) mm", st["status"])
    assert st["code"] == Code.OK and m, st
    assert abs(float(m.group(1)) - depth) <= 0.051, (st["status"], depth)
    (reach,) = run.of("REACHABLE_TARGET", "TRANSFORM")
    frame = reach.get("metadata", {}).get("coordinate_frame", "RAS")
    assert same_target(reach["matrix"], T if frame == "LPS" else F @ T), reach


def test_get_trans_is_answered_by_a_transform_or_a_not_found_status(igtl_peer, robot_sim, case, tmp_path):
    """The library's GET_TRANS: a TRANSFORM of that device, or STATUS code 4 when there is no data."""
    _, port = robot_sim
    P_T_B, T, _ = case
    query = "GET_TRANS {0}\nWAIT * {0}\n"
    script = (query.format("CURRENT_POSITION") + query.format("REACHABLE_TARGET")
              + arm_script(F @ P_T_B, F @ T).split("CMD TARGETING")[0]
              + query.format("CURRENT_POSITION") + query.format("REACHABLE_TARGET")
              + "CMD TARGETING\nWAIT STATUS TARGETING 1\n"
              + f"TGT {_rows(F @ T)}\nWAIT STATUS TARGET 1\nWAIT TRANSFORM REACHABLE_TARGET\n"
              + query.format("REACHABLE_TARGET"))
    run = run_nav(igtl_peer, port, script, tmp_path).check()
    types = {m["type"] for m in run.rx}
    assert types <= ANSWER_TYPES, f"answered with a non-type: {types - ANSWER_TYPES}"
    empty = [m for m in run.rx if m["type"] == "TRANSFORM" and m["matrix"] is None]
    assert not empty, f"empty TRANSFORM(s) {empty}: 'no data' must be a STATUS code 4"
    pos = run.of("CURRENT_POSITION")
    assert [(m["type"], m.get("code")) for m in pos] == [("STATUS", Code.NOT_FOUND), ("TRANSFORM", None)]
    assert np.allclose(pos[1]["matrix"], F @ home_patient_T_guide(P_T_B), atol=1e-3)
    reach = run.of("REACHABLE_TARGET")
    assert [(m["type"], m.get("code")) for m in reach] == [("STATUS", Code.NOT_FOUND), ("STATUS", Code.NOT_FOUND),
                                                           ("TRANSFORM", None), ("TRANSFORM", None)]
    assert all(same_target(m["matrix"], F @ T) for m in reach[2:])


def test_header_version_2_answers_carry_the_message_id(igtl_peer, robot_sim, case, tmp_path):
    """A v2 navigation gets every answer in header version 2 with the id of the message it answers;
    the next (v1) navigation gets version 1 again."""
    _, port = robot_sim
    P_T_B, T, _ = case
    script = ("GET_TRANS REACHABLE_TARGET\nWAIT STATUS REACHABLE_TARGET 4\n" + arm_script(F @ P_T_B, F @ T)
              + "GET_TRANS CURRENT_POSITION\nWAIT TRANSFORM CURRENT_POSITION\n"
              + "GET_TRANS REACHABLE_TARGET\nWAIT TRANSFORM REACHABLE_TARGET\n"
              + "GET_STATUS CURRENT_STATUS\nWAIT STATUS CURRENT_STATUS 1\n")
    expected = [("STATUS", "REACHABLE_TARGET", 1001),
                ("STRING", "ACK_0001", 1002), ("STATUS", "START_UP", 1002),
                ("STRING", "ACK_0002", 1003), ("STATUS", "CALIBRATION", 1003),
                ("TRANSFORM", "ACK_0003", 1004), ("STATUS", "CALIBRATION", 1004),
                ("STRING", "ACK_0004", 1005), ("STATUS", "TARGETING", 1005),
                ("TRANSFORM", "ACK_0005", 1006), ("STATUS", "TARGET", 1006), ("TRANSFORM", "REACHABLE_TARGET", 1006),
                ("TRANSFORM", "CURRENT_POSITION", 1007), ("TRANSFORM", "REACHABLE_TARGET", 1008),
                ("STATUS", "CURRENT_STATUS", 1009)]
    v2 = run_nav(igtl_peer, port, script, tmp_path, v2=True).check()
    assert [t["message_id"] for t in v2.tx] == list(range(1001, 1010)) and all(t["header_version"] == 2 for t in v2.tx)
    assert all(m["crc_ok"] for m in v2.rx)
    assert [m["header_version"] for m in v2.rx] == [2] * len(v2.rx)
    assert [(m["type"], m["device"], m["message_id"]) for m in v2.rx] == expected
    v1 = run_nav(igtl_peer, port, script.split("\n", 2)[2], tmp_path).check()  # (no query before START_UP)
    assert [(m["type"], m["device"], m["header_version"], m["message_id"]) for m in v1.rx] == [
        (t, d, 1, 0) for t, d, _ in expected[1:]]


@pytest.mark.parametrize("v2", [False, True], ids=["header-v1", "header-v2"])
def test_full_move_from_the_reference_navigation(igtl_peer, robot_sim, case, tmp_path, v2):
    """START_UP, CLB_, TARGETING, TGT_, MOVE_TO_TARGET with keepalives: target reached, position streamed."""
    _, port = robot_sim
    P_T_B, T, depth = case
    run = run_nav(igtl_peer, port, arm_script(F @ P_T_B, F @ T) + "MOVE 15\n", tmp_path, v2=v2).check()
    assert {m["type"] for m in run.rx} <= ANSWER_TYPES
    (done,) = run.of("MOVE_TO_TARGET", "STATUS")
    assert done["code"] == Code.OK, done
    i_ack = run.rx.index(run.of("ACK_0006", "STRING")[0])
    i_done = run.rx.index(done)
    stream = [m for m in run.rx[i_ack:i_done + 1] if m["type"] == "TRANSFORM" and m["device"] == "CURRENT_POSITION"]
    assert len(stream) >= 5 and not np.allclose(stream[0]["matrix"], stream[-1]["matrix"])
    final = np.asarray(stream[-1]["matrix"])  # RAS patient_T_guide: the needle line through the RAS target
    ras_T = F @ T
    z, o = final[:3, 2], final[:3, 3]
    assert np.allclose(z, ras_T[:3, 2], atol=1e-4)
    assert np.allclose(o + depth * z, ras_T[:3, 3], atol=0.05)
    assert not [m for m in run.rx if m["type"] == "STATUS" and m["code"] != Code.OK], "no refusal, no watchdog"
    assert all(m["header_version"] == (2 if v2 else 1) for m in run.rx)
    if v2:  # the keepalives are answered with their own ids
        kept = {t["message_id"] for t in run.tx if t["device"] == "KEEPALIVE"}
        answers = run.of("KEEPALIVE", "STATUS")
        assert kept and answers and {m["message_id"] for m in answers} <= kept


# --------------------------------------------------------------------------- RobotClient -> C++ robot


def _robot_log(out: Path, proc: subprocess.Popen) -> list:
    _stop(proc)
    return [json.loads(l) for l in out.read_text().splitlines() if l.startswith("{")]


async def _client_session(port: int, P_T_B, T, **kw):
    async with await RobotClient.connect("127.0.0.1", port, **kw) as r:
        res = {"start_up": await r.start_up(), "calibrate": await r.calibrate(P_T_B),
               "target": await r.set_target(T), "move": await r.move_to_target(timeout_s=10),
               "position": await r.get_position()}
    return res


def test_robot_client_session_against_the_reference_robot(cpp_robot, case):
    proc, port, out = cpp_robot
    P_T_B, T, _ = case
    res = asyncio.run(asyncio.wait_for(_client_session(port, P_T_B, T), 20))
    for k in ("start_up", "calibrate", "move"):
        assert res[k].code == Code.OK, (k, res[k])
    assert "TARGET" == res["target"].status.device_name and res["target"].status.code == Code.OK
    assert res["position"] is not None
    log = _robot_log(out, proc)
    cmds = [m["text"] for m in log if m["type"] == "STRING" and m["device"].startswith("CMD_")]
    assert cmds == ["START_UP", "CALIBRATION", "TARGETING", "MOVE_TO_TARGET"]
    assert [m["device"][:4] for m in log if m["type"] == "TRANSFORM"] == ["CLB_", "TGT_"]
    queries = [m for m in log if m["device"] == "CURRENT_POSITION"]
    assert queries and all(m["type"] in ("GET_TRANS", "GET_TRANSFOR") for m in queries)
    assert any(m["type"] == "GET_STATUS" and m["device"] == "KEEPALIVE" for m in log)
    assert all(m["header_version"] == 1 and m["crc_ok"] and not m.get("skipped") for m in log)


def test_robot_client_puts_ras_on_the_wire_and_reads_lps_back(cpp_robot, case):
    """LPS in the API, RAS on the wire: CLB_/TGT_ arrive as F @ M; REACHABLE_TARGET and CURRENT_POSITION
    (the C++ robot echoes the RAS target) come back as the LPS target."""
    proc, port, out = cpp_robot
    P_T_B, T, _ = case
    res = asyncio.run(asyncio.wait_for(_client_session(port, P_T_B, T), 20))
    log = _robot_log(out, proc)
    (clb,) = [m for m in log if m["device"].startswith("CLB_")]
    (tgt,) = [m for m in log if m["device"].startswith("TGT_")]
    assert np.allclose(clb["matrix"], F @ P_T_B, atol=1e-4), "CLB_ must carry RAS patient_T_base"
    assert np.allclose(tgt["matrix"], F @ T, atol=1e-4), "TGT_ must carry RAS patient_T_target"
    assert np.allclose(res["target"].patient_T_reachable, T, atol=1e-4), "REACHABLE_TARGET read back as LPS"
    assert np.allclose(res["position"], T, atol=1e-4), "CURRENT_POSITION read back as LPS"


def test_robot_client_header_version_2_against_the_reference_robot(cpp_robot, case):
    """RobotClient in header version 2: the C++ robot (v2 parsed with the library's primitives) sees v2
    with distinct message ids and answers in kind; the session works."""
    proc, port, out = cpp_robot
    P_T_B, T, _ = case
    res = asyncio.run(asyncio.wait_for(_client_session(port, P_T_B, T, header_version=2), 20))
    assert res["move"].code == Code.OK and res["move"].header_version == 2
    assert np.allclose(res["position"], T, atol=1e-4)
    log = _robot_log(out, proc)
    assert log and all(m["header_version"] == 2 and m["crc_ok"] and not m.get("skipped") for m in log)
    ids = [m["message_id"] for m in log]
    assert 0 not in ids and len(set(ids)) == len(ids)
