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
