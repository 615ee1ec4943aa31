"""Issue 14.12: HTTPS for the GUI and API, TLS for the DICOM SCP, with a self-signed test CA
(``tests/conftest.py::pki``); real peers: urllib/websockets/Chromium over HTTPS, dcmtk's
``storescu``/``echoscu`` with ``--enable-tls`` and pynetdicom with an ``ssl_context``."""

import asyncio
import base64
import hashlib
import http.client
import json
import os
import shutil
import socket
import sqlite3
import ssl
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import pytest

from ctbot.cli.procs import ChildProcess

from .conftest import ARGS, CHROMIUM

TOKEN = "tls-test-token-0123456789"
needs_dcmtk = pytest.mark.skipif(shutil.which("storescu") is None, reason="dcmtk not installed")


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory, pki):
    """``ctbot serve`` with HTTPS and DICOM TLS requiring client certificates (no robot)."""
    store = tmp_path_factory.mktemp("tls") / "store"
    srv = ChildProcess(["serve", "--store", store, "--port", "0", "--dicom-port", "0", "--robot", "none",
                        "--tls-cert", pki.server_cert, "--tls-key", pki.server_key,
                        "--dicom-tls-cert", pki.server_cert, "--dicom-tls-key", pki.server_key,
                        "--dicom-tls-ca", pki.ca],
                       r"ready web=([\d.]+:\d+) dicom=([\d.]+):(\d+) tls=https,dicom", env={**os.environ,
                                                                                         "CTBOT_TOKEN": TOKEN})
    yield {"web": f"https://{srv.match.group(1)}", "host": srv.match.group(2), "dicom_port": int(srv.match.group(3)),
           "store": store, "lines": srv.lines}
    srv.stop()


def _get(url, ctx, token=None):
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"} if token else {})
    with urllib.request.urlopen(req, timeout=10, context=ctx) as r:
        return r.status, r.read()


def _trusting(pki):
    return ssl.create_default_context(cafile=str(pki.ca))


def test_https_serves_the_gui_and_the_api(tls_server, pki):
    ctx = _trusting(pki)
    assert any("GUI https://127.0.0.1:" in line for line in tls_server["lines"])
    code, page = _get(tls_server["web"] + "/", ctx)
    assert code == 200 and b"app.js" in page
    code, body = _get(tls_server["web"] + "/api/status", ctx, TOKEN)
    scp = json.loads(body)["scp"]
    assert code == 200 and scp["tls"] is True and scp["tls_client_certificates"] is True
    with pytest.raises(urllib.error.HTTPError) as e:
        _get(tls_server["web"] + "/api/status", ctx)
    assert e.value.code == 401  # the token still applies over HTTPS


def test_https_refuses_plain_http_and_an_untrusted_certificate_is_not_accepted(tls_server, pki):
    host, port = tls_server["web"].removeprefix("https://").split(":")
    c = http.client.HTTPConnection(host, int(port), timeout=10)
    with pytest.raises((http.client.HTTPException, ConnectionError)):
        c.request("GET", "/api/health")
        c.getresponse().read()
    c.close()
    with pytest.raises(urllib.error.URLError) as e:  # a client trusting another CA: the handshake fails
        _get(tls_server["web"] + "/api/health", ssl.create_default_context(cafile=str(pki.other_ca)))
    assert isinstance(e.value.reason, ssl.SSLCertVerificationError)


def test_wss_live_updates(tls_server, pki):
    import websockets

    async def go():
        async with websockets.connect(tls_server["web"].replace("https", "wss") + "/ws", ssl=_trusting(pki)) as ws:
            await ws.send(json.dumps({"type": "auth", "token": TOKEN}))
            return json.loads(await asyncio.wait_for(ws.recv(), 10))

    assert asyncio.run(go())["type"] == "hello"


def test_ctbot_estop_over_https(tls_server, pki):
    r = subprocess.run([sys.executable, "-m", "ctbot", "estop", "--server", tls_server["web"], "--tls-ca", str(pki.ca),
                        "--json"], capture_output=True, text=True, timeout=60)
    # reached over TLS (no robot on this server: recorded, not acknowledged, exit 1)
    assert r.returncode == 1 and "no robot is configured" in r.stderr, r.stderr
    assert "case_id" in json.loads(r.stdout)


def _spki_sha256(cert) -> str:
    """base64 SHA-256 of a certificate's public key (what Chromium pins with --ignore-certificate-errors-spki-list)."""
    pem = subprocess.run(["openssl", "x509", "-in", str(cert), "-pubkey", "-noout"], capture_output=True,
                         check=True).stdout
    der = subprocess.run(["openssl", "pkey", "-pubin", "-outform", "der"], input=pem, capture_output=True,
                         check=True).stdout
    return base64.b64encode(hashlib.sha256(der).digest()).decode()


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium not installed")
def test_chromium_over_https(tls_server, pki):
    """The GUI in Chromium over HTTPS: refused while Chromium does not trust the certificate; with the
    server's key pinned (the test CA is not in Chromium's store), the page loads and its live updates
    (wss://) open."""
    sync_api = pytest.importorskip("playwright.sync_api")
    url = f"{tls_server['web']}/#token={TOKEN}"
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        try:
            with pytest.raises(sync_api.Error, match="ERR_CERT_AUTHORITY_INVALID"):
                b.new_page().goto(url)
        finally:
            b.close()
        pin = f"--ignore-certificate-errors-spki-list={_spki_sha256(pki.server_cert)}"
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=[*ARGS, pin])
        try:
            page = b.new_page()
            page.goto(url)
            page.wait_for_function("document.body.dataset.ws == 'open'")
            assert page.evaluate("location.protocol") == "https:"
        finally:
            b.close()


# ---------------------------------------------------------------------- DICOM over TLS


def _ct_file(tmp_path, seed=11):
    out = tmp_path / f"ct{seed}.dcm"
    subprocess.run([sys.executable, "-m", "ctbot", "simulate", str(out), "--seed", str(seed)], check=True,
                   capture_output=True, timeout=120)
    from pydicom import dcmread

    return out, str(dcmread(out).SOPInstanceUID)


def _stored(store, sop):
    db = sqlite3.connect(f"file:{store / 'ctbot.sqlite3'}?mode=ro", uri=True)
    try:
        return db.execute("SELECT COUNT(*) FROM instances WHERE sop_uid = ?", (sop,)).fetchone()[0] == 1
    finally:
        db.close()


def _tls_refusals(store):
    db = sqlite3.connect(f"file:{store / 'ctbot.sqlite3'}?mode=ro", uri=True)
    try:
        return [json.loads(p)["reason"] for (p,) in db.execute(
            "SELECT payload FROM events WHERE kind = 'association_rejected'") if "TLS" in p]
    finally:
        db.close()


@needs_dcmtk
def test_dcmtk_stores_over_tls_with_a_client_certificate(tls_server, pki, tmp_path):
    f, sop = _ct_file(tmp_path, 11)
    tls = ["+tls", str(pki.client_key), str(pki.client_cert), "+cf", str(pki.ca)]
    peer = ["-aet", "SCANNER", "-aec", "CTBOT", tls_server["host"], str(tls_server["dicom_port"])]
    r = subprocess.run(["echoscu", *tls, *peer], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(["storescu", *tls, *peer, str(f)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert _stored(tls_server["store"], sop)


@needs_dcmtk
def test_plain_and_certificate_less_peers_are_refused_on_the_tls_port(tls_server, pki, tmp_path):
    f, sop = _ct_file(tmp_path, 12)
    peer = ["-aet", "SCANNER", "-aec", "CTBOT", tls_server["host"], str(tls_server["dicom_port"])]
    n0 = len(_tls_refusals(tls_server["store"]))
    r = subprocess.run(["storescu", *peer, str(f)], capture_output=True, text=True, timeout=60)  # plain TCP
    assert r.returncode != 0 and "Association Request Failed" in r.stderr, r.stderr
    r = subprocess.run(["storescu", "+tla", "+cf", str(pki.ca), *peer, str(f)],  # TLS without a client certificate
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0, r.stderr
    assert not _stored(tls_server["store"], sop)
    # each refusal is in the audit log, with its reason (written by the association's own thread,
    # which may finish after the peer has given up: wait for it, do not race it)
    end = time.monotonic() + 15
    while len(refusals := _tls_refusals(tls_server["store"])[n0:]) < 2 and time.monotonic() < end:
        time.sleep(0.05)
    assert len(refusals) == 2 and all(x.startswith("TLS handshake failed") for x in refusals), refusals


def test_pynetdicom_stores_over_tls(tls_server, pki, tmp_path):
    from ctbot.errors import CtbotError
    from ctbot.net.dicom_scp import send_files
    from ctbot.net.tls import HANDSHAKE_TIMEOUT_S, client_context

    f, sop = _ct_file(tmp_path, 13)
    ctx = client_context(pki.ca, pki.client_cert, pki.client_key)
    # peers that connect and say nothing hold their own connections only, not the server's accept loop
    # (a handshake there would hold every later scanner for HANDSHAKE_TIMEOUT_S each: 40 s here)
    # — so the store completes before even one handshake deadline has passed (a protocol bound, not a speed figure)
    idle = [socket.create_connection((tls_server["host"], tls_server["dicom_port"]), timeout=30) for _ in range(4)]
    out: list = []
    try:
        t = threading.Thread(target=lambda: out.append(send_files([f], tls_server["host"], tls_server["dicom_port"],
                                                                  ssl_context=ctx)), daemon=True)
        t.start()
        t.join(HANDSHAKE_TIMEOUT_S)
        assert out == [[0]], "the store was held up by peers that said nothing"
    finally:
        for s in idle:
            s.close()
        t.join(60)
    assert _stored(tls_server["store"], sop)
    f2, sop2 = _ct_file(tmp_path, 14)
    with pytest.raises(CtbotError, match="rejected or failed"):  # plain TCP on the TLS port
        send_files([f2], tls_server["host"], tls_server["dicom_port"], timeout_s=10)
    untrusted = client_context(pki.ca, pki.other_ca, pki.other_key)  # a certificate the SCP's CA did not sign
    with pytest.raises(CtbotError, match="rejected or failed"):
        send_files([f2], tls_server["host"], tls_server["dicom_port"], timeout_s=10, ssl_context=untrusted)
    assert not _stored(tls_server["store"], sop2)


@pytest.mark.parametrize("flags,why", [
    (["--tls-cert", "{pki.server_cert}"], "--tls-cert and --tls-key go together"),
    (["--tls-cert", "{pki.dir}/missing.pem", "--tls-key", "{pki.server_key}"], "cannot load --tls-cert"),
    (["--tls-cert", "{pki.server_cert}", "--tls-key", "{pki.client_key}"], "cannot load --tls-cert"),
    (["--dicom-tls-cert", "{pki.server_cert}", "--dicom-tls-key", "{pki.server_key}", "--dicom-tls-ca",
      "{pki.server_key}"], "cannot load --dicom-tls-ca"),
    (["--dicom-tls-ca", "{pki.ca}"], "--dicom-tls-ca needs --dicom-tls-cert"),
])
def test_bad_tls_files_are_one_line_and_exit_2(pki, tmp_path, flags, why):
    args = [a.format(pki=pki) for a in flags]
    r = subprocess.run([sys.executable, "-m", "ctbot", "serve", "--store", str(tmp_path / "s"), "--port", "0",
                        "--dicom-port", "0", "--robot", "none", *args], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "CTBOT_TOKEN": TOKEN})
    assert r.returncode == 2 and why in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert len(r.stderr.strip().splitlines()) == 1, r.stderr
