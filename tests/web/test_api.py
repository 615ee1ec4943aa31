"""The JSON API's security and validation, over real HTTP/WebSocket to a real ``ctbot serve``."""

import asyncio
import json
import urllib.error
import urllib.request

import pytest


def _req(base, method, path, body=None, token=None, headers=None, raw: bytes | None = None):
    """HTTP request; ``raw``: send these bytes as the JSON body as they are (malformed on purpose)."""
    h = dict(headers or {})
    if token:
        h["Authorization"] = f"Bearer {token}"
    if body is not None or raw is not None:
        h["Content-Type"] = "application/json"
    data = raw if raw is not None else None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(base + path, method=method, headers=h, data=data)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


@pytest.mark.parametrize("method,path,body", [
    ("GET", "/api/cases", None), ("POST", "/api/cases", {"label": "x"}), ("GET", "/api/status", None),
    ("POST", "/api/cases/c20240101-000000-abcdef/confirm", {"digest": "0" * 64, "epoch": 1}),
    ("POST", "/api/cases/c20240101-000000-abcdef/plan", {"entry": {"patient": [0, 0, 0]}, "target": {"patient": [0, 0, 9]}}),
    ("POST", "/api/cases/c20240101-000000-abcdef/event/reset", None),
])
def test_token_required(servers, method, path, body):
    for tok in (None, "wrong-token-wrong-token"):
        code, data = _req(servers["web"], method, path, body, token=tok)
        assert code == 401, (path, code, data)


def test_health_without_token(servers):
    assert _req(servers["web"], "GET", "/api/health")[0] == 200


def test_dns_rebinding_host_is_refused(servers):
    code, _ = _req(servers["web"], "GET", "/api/health", headers={"Host": "evil.example.com"})
    assert code == 400


def test_no_path_reaches_outside_the_store(servers):
    t = servers["token"]
    for path in ["/api/instances/..%2F..%2Fctbot.sqlite3/pixels", "/api/instances/1.2.3%2F..%2F..%2Fx/pixels",
                 "/api/instances/..%2Fctbot.sqlite3"]:
        code, data = _req(servers["web"], "GET", path, token=t)
        assert code in (400, 404), (path, code)
        assert b"SQLite" not in data
    code, data = _req(servers["web"], "GET", "/static/..%2F..%2F..%2Fworkflow%2Fstore.py")
    assert code == 404 and b"CaseStore" not in data
    code, data = _req(servers["web"], "GET", "/api/instances/1.2.3.4.5/pixels", token=t)
    assert code == 404 and b"no instance" in data


def test_inputs_are_validated(servers, case):
    t = servers["token"]
    # values JSON cannot carry back (1e400, NaN, Infinity) are refused with 422, never a 500
    for body in (b'{"digest": "' + b"0" * 64 + b'", "epoch": 1e400}', b'{"digest": "' + b"0" * 64 + b'", "epoch": NaN}',
                 b'{"sop_instance_uid": Infinity}', b"{", b"[]"):
        for route in ("confirm", "keep-registration"):
            code, data = _req(servers["web"], "POST", f"/api/cases/{case}/{route}", raw=body, token=t)
            assert code == 422 and b"invalid request" in data, (route, body, code, data[:200])
    code, data = _req(servers["web"], "POST", "/api/robot/release?case_id=c20240101-000000-abcdef", token=t)
    assert code == 404 and b"no case" in data  # an unknown case: nothing sent
    code, data = _req(servers["web"], "POST", f"/api/cases/{case}/plan", {"entry": {"patient": [0, 0]}}, token=t)
    assert code == 422
    code, data = _req(servers["web"], "POST", f"/api/cases/{case}/plan",
                      {"entry": {"row": 3}, "target": {"patient": [0, 0, 1]}}, token=t)
    assert code == 400 and b"a point is either" in data
    code, data = _req(servers["web"], "GET", "/api/cases/not-a-case", token=t)
    assert code == 400 and b"case id must look like" in data
    code, data = _req(servers["web"], "POST", f"/api/cases/{case}/event/confirm_move", token=t)
    assert code == 400 and b"dedicated endpoint" in data


def test_confirm_needs_the_plan_the_operator_saw(servers, case):
    t = servers["token"]
    from ctbot.cli.demo import Api
    import numpy as np

    api = Api(servers["web"], t)
    reg = api("GET", f"/api/cases/{case}")["case"]["data"]["registration"]
    from ctbot.fiducial import builtin_design

    T = np.asarray(reg["patient_T_fid"]) @ np.linalg.inv(builtin_design().base_T_fid)  # patient_T_base
    to_p = lambda p: (T[:3, :3] @ np.asarray(p, float) + T[:3, 3]).tolist()  # noqa: E731
    # an unreachable plan (direction 80 degrees off the base axis) is stored with its reason, cannot be confirmed
    bad = api("POST", f"/api/cases/{case}/plan", {"entry": {"patient": to_p([0, 0, 2])}, "target": {"patient": to_p([60, 0, 12])}})
    assert bad["status"] == "unreachable" and bad["reason"]
    epoch = api("GET", f"/api/cases/{case}")["motion"]["epoch"]
    code, data = _req(servers["web"], "POST", f"/api/cases/{case}/confirm", {"digest": bad["digest"], "epoch": epoch},
                      token=t)
    assert code == 422 and b"cannot be executed" in data
    good = api("POST", f"/api/cases/{case}/plan", {"entry": {"patient": to_p([0, 0, 2])}, "target": {"patient": to_p([2, 1, 60])}})
    assert good["status"] == "ok", good["reason"]
    view = api("GET", f"/api/cases/{case}")
    assert view["motion"]["digest"] == good["digest"] and view["motion"]["epoch"] > epoch
    # the old plan's digest, even with the current epoch: refused, 409
    code, data = _req(servers["web"], "POST", f"/api/cases/{case}/confirm",
                      {"digest": bad["digest"], "epoch": view["motion"]["epoch"]}, token=t)
    assert code == 409 and b"the plan changed" in data
    # the right digest with the epoch of before the new plan: refused, 409 (a confirmation given before a change)
    code, data = _req(servers["web"], "POST", f"/api/cases/{case}/confirm", {"digest": good["digest"], "epoch": epoch},
                      token=t)
    assert code == 409 and b"before a change" in data
    # a window that changes its picks voids every confirmation
    d = api("POST", f"/api/cases/{case}/draft")
    assert d["epoch"] == view["motion"]["epoch"] + 1
    code, data = _req(servers["web"], "POST", f"/api/cases/{case}/confirm",
                      {"digest": good["digest"], "epoch": view["motion"]["epoch"]}, token=t)
    assert code == 409 and b"not planned yet" in data
    assert api("GET", f"/api/cases/{case}")["case"]["phase"] == "planning"  # nothing moved
    evs = [e for e in api("GET", f"/api/cases/{case}/events") if e["kind"] == "confirmations_void"]
    assert [e["payload"]["epoch"] for e in evs[-2:]] == [view["motion"]["epoch"], d["epoch"]]


def test_estop_needs_no_token_and_latches(servers, case):
    code, data = _req(servers["web"], "POST", f"/api/estop?case_id={case}")
    assert code == 200
    out = json.loads(data)
    assert out["phase"] == "emergency_stop"
    assert out["robot"]["code"] == 1  # the simulator acknowledged EMERGENCY
    from ctbot.cli.demo import Api

    api = Api(servers["web"], servers["token"])
    assert api("GET", f"/api/cases/{case}")["allowed"] == ["reset", "emergency_stop"]
    evs = api("GET", f"/api/cases/{case}/events")
    assert any(e["kind"] == "robot_status" and e["payload"]["command"] == "EMERGENCY" for e in evs)
    reg0 = api("GET", f"/api/cases/{case}")["case"]["data"]["registration"]
    api("POST", f"/api/cases/{case}/event/reset")
    view = api("GET", f"/api/cases/{case}")  # the stop destroys nothing (issue 14.10)
    assert view["case"]["phase"] == "planning" and view["case"]["data"]["registration"] == reg0 is not None
    # nothing about the request can refuse the stop: a malformed case id is reported, the robot stopped
    for bad in ("garbage", "..%2F..%2Fx", "c20240101-000000-abcdef"):
        code, data = _req(servers["web"], "POST", f"/api/estop?case_id={bad}")
        out = json.loads(data)
        assert code == 200 and out["robot"]["code"] == 1 and out["case_error"], (bad, out)
    api("POST", f"/api/cases/{case}/event/reset")


def test_websocket_needs_token_and_pushes_updates(servers):
    import websockets
    import websockets.exceptions

    url = servers["web"].replace("http", "ws") + "/ws"

    async def go():
        with pytest.raises(websockets.exceptions.ConnectionClosed) as closed:
            async with websockets.connect(url) as ws:
                await ws.send(json.dumps({"type": "auth", "token": "nope-nope-nope-nope"}))
                await asyncio.wait_for(ws.recv(), 10)
        assert closed.value.rcvd.code == 1008 and closed.value.rcvd.reason == "operator token wrong"
        async with websockets.connect(url) as ws:
            await ws.send(json.dumps({"type": "auth", "token": servers["token"]}))
            hello = json.loads(await asyncio.wait_for(ws.recv(), 5))
            assert hello["type"] == "hello"
            await asyncio.to_thread(_req, servers["web"], "POST", "/api/cases", {"label": "ws"}, servers["token"])
            seen = []
            while not seen or seen[-1]["type"] != "case":  # robot state updates may come first
                seen.append(json.loads(await asyncio.wait_for(ws.recv(), 5)))
            assert seen[-1]["type"] == "case" and {m["type"] for m in seen} <= {"case", "robot"}

    asyncio.run(go())
