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
