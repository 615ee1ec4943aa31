import pytest


@pytest.fixture(scope="module")
def servers(tmp_path_factory):
    """Real ``ctbot robot-sim`` and ``ctbot serve`` subprocesses on free ports, a fresh store."""
    from ctbot.cli.demo import start_servers

    d = tmp_path_factory.mktemp("srv")
    sim, srv, info = start_servers(d / "store", port=0)
    info["files"] = d
    yield info
    srv.stop()
    sim.stop()


@pytest.fixture(scope="module")
def case(servers):
    """The id of a case registered from a 3-slice scan sent to ``servers``, in planning."""
    from ctbot.cli.demo import Api, push_registration_scan

    push_registration_scan(servers, servers["files"], seed=9, n_slices=3)
    api = Api(servers["web"], servers["token"])
    cid = api.wait(lambda: api("GET", "/api/status")["active_case"], "case")
    api.wait(lambda: api("GET", f"/api/cases/{cid}")["case"]["phase"] == "planning", "registration")
    joint_decided(api, cid)
    return cid


def joint_decided(api, cid, timeout: float = 30.0) -> None:
    """Wait until the case's series has its joint registration decided (applied or not): the
    registration is settled. Before it, a slice's re-measured result or the joint registration
    may still replace the case's registration (rightly voiding a plan or a tick made on it)."""
    api.wait(lambda: any(e["kind"] == "joint_registration" or (e.get("payload") or {}).get("joint")
                         for e in api("GET", f"/api/cases/{cid}/events")), "the series' joint registration",
             timeout=timeout)


CHROMIUM = "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    """Debian's Chromium, headless, driven by Playwright; a fresh profile per test module."""
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        ctx = pw.chromium.launch_persistent_context(str(tmp_path_factory.mktemp("chromium-profile")),
                                                    executable_path=CHROMIUM, headless=True, args=ARGS,
                                                    viewport={"width": 1400, "height": 900})
        yield ctx
        ctx.close()


def js_text(el: str) -> str:
    """The JavaScript expression for the text of element ``el`` (for ``page.wait_for_function``)."""
    return f"document.getElementById('{el}').textContent"


def open_case_tab(browser, info, case_id, *, registered: bool = False, device_scale_factor: float | None = None):
    """A new tab on the GUI, showing ``case_id`` (and, with ``registered``, its registration
    described), live updates open; page errors are collected in ``page.errors``.
    ``device_scale_factor`` emulates a screen of that devicePixelRatio (Chromium's DevTools protocol)."""
    page = browser.new_page()
    if device_scale_factor is not None:
        vp = page.viewport_size
        page.context.new_cdp_session(page).send("Emulation.setDeviceMetricsOverride", {
            "width": vp["width"], "height": vp["height"], "deviceScaleFactor": device_scale_factor, "mobile": False})
    page.errors = []
    page.on("pageerror", lambda e: page.errors.append(str(e)))
    page.goto(info["gui"])
    page.wait_for_function("window.ctbot && window.ctbot.state.view")
    if page.evaluate("window.ctbot.state.caseId") != case_id:
        page.wait_for_function(f"!!document.querySelector('#case-select option[value=\"{case_id}\"]')")
        page.select_option("#case-select", case_id)
    page.wait_for_function(f"window.ctbot.state.view && window.ctbot.state.view.case.id == '{case_id}'")
    if registered:
        page.wait_for_function(f"{js_text('reg-status')}.includes('Robot registered')")
    page.wait_for_function("document.body.dataset.ws == 'open'")
    return page
