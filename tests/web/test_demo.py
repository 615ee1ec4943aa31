"""``ctbot demo --headless``: the scripted intervention passes end to end (real servers, real robot-sim)."""

import json
import subprocess
import sys

import pytest


def test_headless_run_through(servers):
    from ctbot.cli.demo import run_through

    lines = []
    res = run_through(servers, servers["files"], seed=3, n_slices=5, log=lines.append)
    # planned on the joint registration of the series: all 5 slices, all 6 rods in each
    assert res["registration"]["joint_slices"] == 5 and res["registration"]["n_rods"] == 30
    assert any(line.startswith("registration: joint, 5 of 5 slices") for line in lines)
    # the needle tip the server measured in the control scan agrees with the simulator's truth
    # (the saturated needle's tip is found up to ~1 px = 0.5 mm beyond its end: docs/server.md)
    assert res["tip_measurement_error_mm"] < 0.8
    assert res["measured_tip_error_mm"] < 1.5 and res["true_tip_error_mm"] < 1.5
    assert any(line.startswith("FINAL ERROR TO TARGET") for line in lines)
    from ctbot.cli.demo import Api

    api = Api(servers["web"], servers["token"])
    case = api("GET", f"/api/cases/{res['case_id']}")["case"]
    assert case["phase"] == "done"
    kinds = [e["kind"] for e in api("GET", f"/api/cases/{res['case_id']}/events")]
    for k in ("image_received", "registration", "command_sent", "robot_status", "transition"):
        assert k in kinds
    sent = [e["payload"]["command"] for e in api("GET", f"/api/cases/{res['case_id']}/events")
            if e["kind"] == "command_sent"]
    assert sent == ["START_UP", "CALIBRATION", "TARGETING", "MOVE_TO_TARGET"]


@pytest.mark.slow
def test_ctbot_demo_headless_command():
    r = subprocess.run([sys.executable, "-m", "ctbot", "demo", "--headless", "--json", "--seed", "5"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads(r.stdout.strip().splitlines()[-1])
    assert res["measured_tip_error_mm"] < 1.5
    assert "FINAL ERROR TO TARGET" in r.stderr
