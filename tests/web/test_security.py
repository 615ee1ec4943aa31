"""Issue 14, items 9-11: the WebSocket's authentication, the e-stop that another site cannot
forge, and the API description behind the token; over real sockets to a real ``ctbot serve``
(and its ``ctbot robot-sim``), in Debian's Chromium where a browser is the attacker.
"""

import asyncio
import http.server
import json
import os
import subprocess
import sys
import threading

import pytest

from .conftest import CHROMIUM, open_case_tab
from .test_api import _req

needs_chromium = pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium not installed")


def _api(servers):
    from ctbot.cli.demo import Api

    return Api(servers["web"], servers["token"])


def _not_stopped(servers, case, n_events):
    """The robot is not latched, the case still plans, and no stop was recorded since ``n_events``."""
    api = _api(servers)
    assert api("GET", "/api/status")["robot"]["estop_latched"] is False
    assert api("GET", f"/api/cases/{case}")["case"]["phase"] == "planning"
    new = api("GET", f"/api/cases/{case}/events")[n_events:]
    assert not [e for e in new if "emergency" in json.dumps(e)], new


def _reset(servers, case):
    api = _api(servers)
    api("POST", f"/api/cases/{case}/event/reset")
    assert api("GET", f"/api/cases/{case}")["case"]["phase"] == "planning"


# ---------------------------------------------------------------------- item 9: the WebSocket


def _ws_close(url, first=None, origin=None):
    """Connect, send ``first`` (if any), return the server's close frame (code, reason) or the first message."""
    import websockets
    import websockets.exceptions

    async def go():
        try:
            async with websockets.connect(url, origin=origin) as ws:
                if first is not None:
                    await ws.send(first)
                return ("message", await asyncio.wait_for(ws.recv(), 30))
        except websockets.exceptions.ConnectionClosed as e:
            return (e.rcvd.code, e.rcvd.reason) if e.rcvd else ("no close frame", None)

    return asyncio.run(go())


def test_websocket_refuses_the_token_in_the_url(servers):
    ws = servers["web"].replace("http", "ws") + "/ws"
    code, reason = _ws_close(f"{ws}?token={servers['token']}", json.dumps({"type": "auth", "token": servers["token"]}))
    assert code == 1008 and "the token does not go in the URL" in reason, (code, reason)


@pytest.mark.parametrize("first,why", [
    (None, "not authenticated within 5 s"),
    ("hello", "the first message must be"),
    (json.dumps({"type": "subscribe"}), "the first message must be"),
    (json.dumps({"type": "auth"}), "operator token wrong"),
    (json.dumps({"type": "auth", "token": ["x"]}), "operator token wrong"),
])
def test_websocket_unauthenticated_is_closed_with_policy_violation(servers, first, why):
    code, reason = _ws_close(servers["web"].replace("http", "ws") + "/ws", first)
    assert code == 1008 and why in reason, (code, reason)


def test_websocket_from_another_sites_page_is_refused_even_with_the_token(servers):
    """Browsers let any page open a WebSocket anywhere (no same-origin rule): a foreign Origin is refused."""
    url = servers["web"].replace("http", "ws") + "/ws"
    auth = json.dumps({"type": "auth", "token": servers["token"]})
    code, reason = _ws_close(url, auth, origin="http://evil.example")
    assert code == 1008 and "another site's page (http://evil.example)" in reason, (code, reason)
    kind, msg = _ws_close(url, auth, origin=servers["web"])  # ctbot's own page
    assert kind == "message" and json.loads(msg)["type"] == "hello"


def test_websocket_first_message_auth_gets_hello(servers):
    kind, msg = _ws_close(servers["web"].replace("http", "ws") + "/ws",
                          json.dumps({"type": "auth", "token": servers["token"]}))
    assert kind == "message" and json.loads(msg)["type"] == "hello"


@needs_chromium
def test_the_gui_never_puts_the_token_in_a_url(servers, browser, case):
    """Before: ``/ws?token=...`` in every WebSocket URL (and so in Chromium's console errors).
    After: the socket's URL is ``/ws``, the token goes in its first message; live updates work."""
    page = browser.new_page()
    urls, console = [], []
    page.on("websocket", lambda ws: urls.append(ws.url))
    page.on("console", lambda m: console.append(m.text))
    page.on("request", lambda r: urls.append(r.url))
    page.goto(servers["gui"])
    page.wait_for_function("document.body.dataset.ws == 'open'")
    assert any(u.endswith("/ws") for u in urls), urls
    # the live updates work: a new case made elsewhere appears in this window's list
    cid = _api(servers)("POST", "/api/cases", {"label": "made elsewhere"})["id"]
    page.wait_for_function(f"!!document.querySelector('#case-select option[value=\"{cid}\"]')")
    token = servers["token"]
    assert not [u for u in urls if token in u], urls
    assert not [c for c in console if token in c], console
    page.close()


# ---------------------------------------------------------------------- item 11: the API description


def test_the_api_description_needs_the_token(servers):
    """Before: GET /api/openapi.json answered 200 without a token. After: 401 without, 200 with."""
    for tok in (None, "wrong-token-wrong-token"):
        assert _req(servers["web"], "GET", "/api/openapi.json", token=tok)[0] == 401
    code, data = _req(servers["web"], "GET", "/api/openapi.json", token=servers["token"])
    assert code == 200 and "/api/estop" in json.loads(data)["paths"]
    for page in ("/docs", "/redoc", "/openapi.json", "/docs/oauth2-redirect"):
        assert _req(servers["web"], "GET", page)[0] == 404, page


# ---------------------------------------------------------------------- item 10: the e-stop


@pytest.mark.parametrize("headers,why", [
    ({"Origin": "http://evil.example"}, "cross-origin emergency stop"),
    ({"Origin": "null"}, "cross-origin emergency stop"),
    ({"Origin": "http://evil.example", "X-Ctbot-Estop": "1"}, "cross-origin emergency stop"),
    ({"Sec-Fetch-Site": "cross-site", "X-Ctbot-Estop": "1"}, "sent by a cross-site page"),
    ({"User-Agent": "Mozilla/5.0 (X11; Linux x86_64) Chrome/120"}, "needs the header X-Ctbot-Estop: 1"),
    ({"Referer": "http://evil.example/page"}, "needs the header X-Ctbot-Estop: 1"),
])
def test_estop_forged_by_a_browser_is_refused_with_the_reason(servers, case, headers, why):
    n = len(_api(servers)("GET", f"/api/cases/{case}/events"))
    code, data = _req(servers["web"], "POST", f"/api/estop?case_id={case}", headers=headers)
    assert code == 403 and why in json.loads(data)["error"], (code, data)
    _not_stopped(servers, case, n)


def test_estop_by_dns_rebinding_or_a_get_is_refused(servers, case):
    """A page on the attacker's name resolved to 127.0.0.1 is "same-origin" to the browser: the Host
    check refuses it (400). An <img src> or a link is a GET: not a stop (405)."""
    n = len(_api(servers)("GET", f"/api/cases/{case}/events"))
    port = servers["web"].rsplit(":", 1)[1]
    code, _ = _req(servers["web"], "POST", "/api/estop", headers={
        "Host": f"evil.example:{port}", "Origin": f"http://evil.example:{port}", "X-Ctbot-Estop": "1",
        "Sec-Fetch-Site": "same-origin", "User-Agent": "Mozilla/5.0"})
    assert code == 400
    assert _req(servers["web"], "GET", "/api/estop", headers={"User-Agent": "Mozilla/5.0"})[0] == 405
    _not_stopped(servers, case, n)


@pytest.mark.parametrize("headers", [
    {},  # a program (curl, a foot switch's script): no browser headers at all
    {"X-Ctbot-Estop": "1"},
    {"Origin": "{web}", "X-Ctbot-Estop": "1", "Sec-Fetch-Site": "same-origin",
     "User-Agent": "Mozilla/5.0 Chrome/120"},  # ctbot's own window
    {"Origin": "http://evil.example", "Authorization": "Bearer {token}"},  # whoever holds the token
    {"Origin": "https://{host}", "X-Ctbot-Estop": "1", "User-Agent": "Mozilla/5.0"},  # own page via a TLS proxy
])
def test_estop_from_a_program_or_the_own_window_stops(servers, case, headers):
    h = {k: v.format(web=servers["web"], token=servers["token"], host=servers["web"].removeprefix("http://"))
         for k, v in headers.items()}
    code, data = _req(servers["web"], "POST", f"/api/estop?case_id={case}", headers=h)
    out = json.loads(data)
    assert code == 200 and out["phase"] == "emergency_stop" and out["robot"]["code"] == 1, out
    _reset(servers, case)


class _EvilSite:
    """Another web site, on its own origin (another port), serving one page that attacks the e-stop."""

    def __init__(self, target: str):
        page = f"""<!doctype html><html><body>
<iframe name="sink" id="sink"></iframe>
<form id="f" method="POST" action="{target}/api/estop" target="sink"><input name="x" value="1"></form>
<script>
window.results = {{}};
window.formPost = () => new Promise((res) => {{
  document.getElementById("sink").onload = () => res("loaded"); document.getElementById("f").submit(); }});
window.tryFetch = async (name, init) => {{
  try {{ const r = await fetch("{target}/api/estop", init);
        window.results[name] = "status " + r.status + " " + r.type; }}
  catch (e) {{ window.results[name] = "blocked: " + e.message; }}
  return window.results[name];
}};
</script></body></html>""".encode()

        class H(http.server.BaseHTTPRequestHandler):
            def do_GET(self):
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(page)))
                self.end_headers()
                self.wfile.write(page)

            def log_message(self, *a):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/"
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def close(self):
        self.httpd.shutdown()
        self.httpd.server_close()


@needs_chromium
def test_a_cross_origin_page_in_chromium_cannot_press_the_estop(servers, browser, case):
    """Before: any page the operator had open could POST /api/estop (a form, a fetch), forcing a
    Reset that cleared the registration and the plan. After: every way a page can send it is
    refused — the form post and the no-cors fetch by the Origin check (403), the fetch with the
    custom header by Chromium itself (the CORS preflight is not granted) — and nothing stops."""
    evil = _EvilSite(servers["web"])
    page = browser.new_page()
    try:
        page.goto(evil.url)
        n = len(_api(servers)("GET", f"/api/cases/{case}/events"))
        assert page.evaluate("window.formPost()") == "loaded"
        assert "cross-origin emergency stop" in page.frame("sink").content()
        _not_stopped(servers, case, n)
        got = page.evaluate("window.tryFetch('no-cors', {method: 'POST', mode: 'no-cors'})")
        assert got == "status 0 opaque", got  # sent, answered 403; the page cannot even read that
        _not_stopped(servers, case, n)
        got = page.evaluate("window.tryFetch('cors', {method: 'POST', headers: {'X-Ctbot-Estop': '1'}})")
        assert got.startswith("blocked"), got  # the preflight (OPTIONS) is refused: the POST never leaves
        got = page.evaluate("window.tryFetch('keepalive', {method: 'POST', mode: 'no-cors', keepalive: true, "
                            "body: 'x'})")
        assert got == "status 0 opaque", got
        _not_stopped(servers, case, n)
    finally:
        page.close()
        evil.close()


@needs_chromium
def test_the_own_gui_estop_works_in_every_window_and_keeps_the_case(servers, browser, case):
    """Each of two windows on the case stops the robot; after Reset the registration is the same."""
    api = _api(servers)
    reg0 = api("GET", f"/api/cases/{case}")["case"]["data"]["registration"]
    pages = [open_case_tab(browser, servers, case, registered=True) for _ in range(2)]
    try:
        for pressed in pages:
            pressed.click("#estop")
            for p in pages:  # every window shows the stop
                p.wait_for_function("document.getElementById('phase').dataset.phase == 'emergency_stop'")
            pressed.wait_for_function("document.getElementById('robot-status').textContent"
                                      ".includes('robot answered')")
            assert api("GET", "/api/status")["robot"]["estop_latched"] is True
            pressed.click("#reset-btn")
            for p in pages:
                p.wait_for_function("document.getElementById('phase').dataset.phase == 'planning'")
            assert api("GET", f"/api/cases/{case}")["case"]["data"]["registration"] == reg0
        assert all(p.errors == [] for p in pages), [p.errors for p in pages]
    finally:
        for p in pages:
            p.close()


def test_ctbot_estop_cli_stops_the_robot(servers, case):
    cmd = [sys.executable, "-m", "ctbot", "estop", "--server", servers["web"], "--case", case]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "robot halted and latched" in r.stdout and "emergency_stop" in r.stdout, r.stdout
    assert _api(servers)("GET", "/api/status")["robot"]["estop_latched"] is True
    _reset(servers, case)
    # a server that is not there: said in one line, exit 1 (use the hardware stop)
    r = subprocess.run([sys.executable, "-m", "ctbot", "estop", "--server", "http://127.0.0.1:9"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 1 and "CANNOT REACH" in r.stderr and "hardware stop" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr
