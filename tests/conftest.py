import shutil
import subprocess
from pathlib import Path
from types import SimpleNamespace

import pytest


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


@pytest.fixture(scope="session")
def pki(tmp_path_factory):
    """A throw-away test CA, and a server and a client certificate it signed (PEM, keys unencrypted):
    ``ca``, ``server_cert``, ``server_key`` (for 127.0.0.1 and localhost), ``client_cert``,
    ``client_key``; and ``other_ca``, a CA that signed none of them. Made with the openssl CLI."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    d = tmp_path_factory.mktemp("pki")
    for ca in ("ca", "other-ca"):
        _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2", "-subj", f"/CN=ctbot test {ca}",
                 "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)
    for name, eku in (("server", "serverAuth"), ("client", "clientAuth")):
        _openssl("req", "-new", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN=ctbot test {name}",
                 "-keyout", f"{name}.key", "-out", f"{name}.csr", cwd=d)
        (d / f"{name}.ext").write_text(
            "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\n"
            f"extendedKeyUsage={eku}\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n"
            "authorityKeyIdentifier=keyid\nsubjectKeyIdentifier=hash\n")
        _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                 "-days", "2", "-extfile", f"{name}.ext", "-out", f"{name}.pem", cwd=d)
    return SimpleNamespace(dir=Path(d), ca=d / "ca.pem", other_ca=d / "other-ca.pem", server_cert=d / "server.pem",
                           server_key=d / "server.key", client_cert=d / "client.pem", client_key=d / "client.key")
