import shutil

import pytest


@pytest.fixture(scope="session")
def pki(tmp_path_factory):
    """A throw-away test CA and the server and client certificates it signed
    (:func:`ctbot.net.tls.make_test_pki`: ``ca``, ``server_cert``, ``server_key``, ``client_cert``,
    ``client_key``, ``other_ca``)."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    from ctbot.net.tls import make_test_pki

    return make_test_pki(tmp_path_factory.mktemp("pki"))
