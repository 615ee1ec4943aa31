"""TLS for ctbot's servers: one place that builds (and checks) a server's ``ssl.SSLContext``.

Used by ``ctbot serve`` for HTTPS (the files are then handed to uvicorn) and for the DICOM
SCP (pynetdicom's ``AE.start_server(ssl_context=...)``, DICOM PS3.15 Annex B "Secure
Transport Connection Profiles": TLS 1.2 or later, as in the BCP 195 profile dcmtk uses by
default). A certificate/key pair that cannot be loaded is an :class:`~ctbot.errors.InputError`
naming the flag and the reason, before anything listens.
"""

from __future__ import annotations

import logging
import shutil
import ssl
import subprocess
from pathlib import Path
from types import SimpleNamespace

from ctbot.errors import InputError

__all__ = ["server_context", "client_context", "make_test_pki", "HANDSHAKE_TIMEOUT_S"]

log = logging.getLogger(__name__)

#: seconds a peer has to complete its TLS handshake (a plain-TCP or silent peer is dropped then)
HANDSHAKE_TIMEOUT_S = 10.0


class _HandshakeOnFirstRead(ssl.SSLSocket):
    """A server socket that does its TLS handshake on its first read, within HANDSHAKE_TIMEOUT_S,
    then goes back to blocking reads (the DICOM timeouts apply from there)."""

    _handshaken = False

    def recv(self, *args, **kw):
        if not self._handshaken:
            self._handshaken = True
            try:
                self.do_handshake()
            except (OSError, ssl.SSLError) as e:  # a plain-TCP peer, no or a wrong client certificate, silence
                try:
                    peer = "%s:%d" % self.getpeername()[:2]
                except OSError:
                    peer = "?"
                why = _why(e)
                log.warning("TLS handshake with %s failed: %s", peer, why)
                on_refused = getattr(self.context, "on_refused", None)
                if on_refused is not None:
                    try:
                        on_refused(peer, why)
                    except Exception:  # noqa: BLE001 - auditing must not break the server
                        log.exception("cannot record a refused TLS handshake")
                return b""  # to the server: the peer closed before saying anything (no association)
            self.settimeout(None)
        return super().recv(*args, **kw)


class _DeferredHandshakeContext(ssl.SSLContext):
    """An SSLContext whose server sockets do their handshake on first use, with a deadline.

    pynetdicom wraps each accepted socket in its accept loop; with the default
    ``do_handshake_on_connect=True`` one peer that connects and sends nothing (or speaks
    plain DICOM) would hold that loop, and with it every other scanner. Deferred, the
    handshake happens in the association's own thread, and fails there alone.
    """

    sslsocket_class = _HandshakeOnFirstRead
    #: ``on_refused(peer, reason)``, called when a peer's handshake fails (the SCP audits it)
    on_refused = None

    def wrap_socket(self, sock, server_side=False, do_handshake_on_connect=True, *args, **kw):
        if server_side:
            sock.settimeout(HANDSHAKE_TIMEOUT_S)
            do_handshake_on_connect = False
        return super().wrap_socket(sock, server_side, do_handshake_on_connect, *args, **kw)


def server_context(cert, key, ca=None, *, flag: str = "--tls") -> ssl.SSLContext:
    """A TLS server context: ``cert`` (PEM, the chain after the leaf) and its ``key`` (PEM, unencrypted).

    Parameters
    ----------
    cert, key : path
        The server's certificate and private key.
    ca : path, optional
        CA certificate(s) (PEM) that clients must present a certificate from (mutual TLS);
        None: no client certificate asked for.
    flag : str
        The command-line flag prefix, for the error message (``--tls``, ``--dicom-tls``).
    """
    if (cert is None) != (key is None):
        raise InputError(f"{flag}-cert and {flag}-key go together: give both, or neither")
    ctx = _DeferredHandshakeContext(ssl.PROTOCOL_TLS_SERVER)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    try:
        ctx.load_cert_chain(str(Path(cert)), str(Path(key)))
    except (OSError, ssl.SSLError) as e:
        raise InputError(f"cannot load {flag}-cert {cert} / {flag}-key {key}: {_why(e)}") from None
    if ca is not None:
        try:
            ctx.load_verify_locations(cafile=str(Path(ca)))
        except (OSError, ssl.SSLError) as e:
            raise InputError(f"cannot load {flag}-ca {ca}: {_why(e)}") from None
        ctx.verify_mode = ssl.CERT_REQUIRED
    return ctx


def client_context(ca=None, cert=None, key=None) -> ssl.SSLContext:
    """A TLS client context trusting ``ca`` (else the system's CAs), with a client certificate if given."""
    try:
        ctx = ssl.create_default_context(cafile=None if ca is None else str(ca))
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        if cert is not None:
            ctx.load_cert_chain(str(cert), None if key is None else str(key))
    except (OSError, ssl.SSLError) as e:
        raise InputError(f"cannot load the TLS client files ({ca}, {cert}): {_why(e)}") from None
    return ctx


def _why(e: Exception) -> str:
    if isinstance(e, ssl.SSLError):
        return e.reason or str(e)
    return e.strerror or str(e)


def make_test_pki(directory, *, days: int = 2) -> SimpleNamespace:
    """A throw-away certificate authority and a server and a client certificate it signed, for
    tests, benchmarks and a first trial (never for clinical use: a real site's CA issues these).

    Made with the ``openssl`` command (PEM, RSA 2048, keys unencrypted), in ``directory``.
    Returns paths ``ca``, ``server_cert``, ``server_key`` (valid for 127.0.0.1 and localhost),
    ``client_cert``, ``client_key`` (for a DICOM peer, mutual TLS), ``other_ca`` and ``other_key``
    (a self-signed CA that signed none of them: an untrusted certificate), and ``dir``.
    """
    if shutil.which("openssl") is None:
        raise InputError("the openssl command is needed to make test certificates (apt-get install openssl)")
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)

    def openssl(*args):
        r = subprocess.run(["openssl", *map(str, args)], cwd=d, capture_output=True, text=True, timeout=60)
        if r.returncode != 0:
            raise InputError(f"openssl {args[0]} failed: {r.stderr.strip()[-300:]}")

    for ca in ("ca", "other-ca"):
        openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", days, "-subj", f"/CN=ctbot test {ca}",
                "-keyout", f"{ca}.key", "-out", f"{ca}.pem", "-addext", "basicConstraints=critical,CA:TRUE",
                "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    for name, eku in (("server", "serverAuth"), ("client", "clientAuth")):
        openssl("req", "-new", "-newkey", "rsa:2048", "-nodes", "-subj", f"/CN=ctbot test {name}",
                "-keyout", f"{name}.key", "-out", f"{name}.csr")
        (d / f"{name}.ext").write_text(
            "basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature,keyEncipherment\n"
            f"extendedKeyUsage={eku}\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n"
            "authorityKeyIdentifier=keyid\nsubjectKeyIdentifier=hash\n")
        openssl("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
                "-days", days, "-extfile", f"{name}.ext", "-out", f"{name}.pem")
    return SimpleNamespace(dir=d, ca=d / "ca.pem", other_ca=d / "other-ca.pem", other_key=d / "other-ca.key",
                           server_cert=d / "server.pem", server_key=d / "server.key", client_cert=d / "client.pem",
                           client_key=d / "client.key")
