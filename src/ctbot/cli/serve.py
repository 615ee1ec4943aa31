"""``ctbot serve``: the navigation server — DICOM SCP + workflow + robot link + web GUI, one process.

Everything binds 127.0.0.1 unless ``--host`` says otherwise. The operator token is
taken from ``--token-file`` or the ``CTBOT_TOKEN`` environment variable, else generated
and printed (in the GUI URL's fragment, which browsers do not send to servers).

Once listening it prints, on stdout::

    ctbot serve: GUI http://127.0.0.1:8000/#token=...
    ctbot serve: DICOM SCP CTBOT on 127.0.0.1:11112 (calling AE titles accepted: SCANNER)
    ctbot serve ready web=127.0.0.1:8000 dicom=127.0.0.1:11112 store=/path

(the last line is for scripts: ``--port 0`` / ``--dicom-port 0`` pick free ports).

TLS (plain is the default): ``--tls-cert/--tls-key`` serve the GUI and API over HTTPS
(``https://`` and ``wss://``); ``--dicom-tls-cert/--dicom-tls-key`` serve DICOM over TLS on
the DICOM port (plain-TCP peers are refused there), ``--dicom-tls-ca`` also requires each
scanner to present a certificate signed by that CA. PEM files; keys unencrypted.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from ctbot.fiducial.design import DEFAULT_DESIGN


def add_parser(sub) -> None:
    p = sub.add_parser("serve", help="run the navigation server (DICOM SCP, workflow, robot link, web GUI)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--store", type=Path, default=Path("ctbot-store"),
                   help="case store directory (created if missing; default ./ctbot-store)")
    p.add_argument("--host", default="127.0.0.1", help="address for the web GUI and the SCP (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="web GUI/API port (default 8000; 0 = any free port)")
    p.add_argument("--dicom-port", type=int, default=11112, help="DICOM SCP port (default 11112; 0 = any free)")
    p.add_argument("--ae-title", default="CTBOT", help="the SCP's AE title (default CTBOT)")
    p.add_argument("--allow-aet", action="append", default=None, metavar="AET",
                   help="calling AE title allowed to send images (repeat; default SCANNER)")
    p.add_argument("--robot", default="127.0.0.1:18944", metavar="HOST:PORT",
                   help="BRP robot (ctbot robot-sim or a real one), default 127.0.0.1:18944; 'none' for no robot")
    p.add_argument("--robot-wire-frame", choices=("RAS", "LPS"), default="RAS",
                   help="frame of the robot link's transforms (default RAS, as 3D Slicer; see docs/robot-protocol.md)")
    p.add_argument("--fiducial", default=DEFAULT_DESIGN, help=f"fiducial design (built-in name or JSON) or fiducial set file (default {DEFAULT_DESIGN})")
    p.add_argument("--geometry", default=None, help="robot geometry JSON (default built-in ctbot-5dof)")
    p.add_argument("--series-quiet-s", type=float, default=None, metavar="S",
                   help="a registration series counts as complete, and is registered jointly, when no slice of it "
                        "came for S seconds (default 1.0)")
    p.add_argument("--token-file", type=Path, default=None,
                   help="file holding the operator token (else $CTBOT_TOKEN, else a new one is generated)")
    p.add_argument("--allowed-host", action="append", default=None, metavar="NAME",
                   help="extra Host header value accepted by the web server (e.g. the machine's name)")
    p.add_argument("--tls-cert", type=Path, default=None, metavar="CERT.pem",
                   help="serve the GUI/API over HTTPS with this certificate (PEM, chain after the leaf)")
    p.add_argument("--tls-key", type=Path, default=None, metavar="KEY.pem", help="the private key of --tls-cert")
    p.add_argument("--dicom-tls-cert", type=Path, default=None, metavar="CERT.pem",
                   help="serve DICOM over TLS (PS3.15 Annex B) with this certificate; plain-TCP peers are refused")
    p.add_argument("--dicom-tls-key", type=Path, default=None, metavar="KEY.pem",
                   help="the private key of --dicom-tls-cert")
    p.add_argument("--dicom-tls-ca", type=Path, default=None, metavar="CA.pem",
                   help="require DICOM peers to present a certificate signed by this CA (mutual TLS)")
    p.set_defaults(func=run)


def _parse_hostport(s: str) -> tuple[str, int]:
    from ctbot.errors import InputError

    host, _, port = s.rpartition(":")
    try:
        port_i = int(port)
    except ValueError:
        raise InputError(f"--robot must be HOST:PORT or 'none', got {s!r}") from None
    if not host or not 0 < port_i < 65536:
        raise InputError(f"--robot must be HOST:PORT or 'none', got {s!r}")
    return host, port_i


def load_token(token_file: Path | None) -> tuple[str, str]:
    """``(token, where it came from)``."""
    import secrets

    from ctbot.errors import InputError

    if token_file is not None:
        try:
            tok = token_file.read_text().strip()
        except OSError as e:
            raise InputError(f"cannot read --token-file {token_file}: {e}") from None
        src = str(token_file)
    elif os.environ.get("CTBOT_TOKEN"):
        tok, src = os.environ["CTBOT_TOKEN"].strip(), "$CTBOT_TOKEN"
    else:
        return secrets.token_urlsafe(24), "generated"
    if len(tok) < 16:
        raise InputError(f"the operator token from {src} must be at least 16 characters")
    return tok, src


def run(args: argparse.Namespace) -> int:
    import asyncio
    import logging
    import signal
    import socket

    import uvicorn

    from ctbot.errors import InputError
    from ctbot.fiducial.fiducial_set import load_fiducial
    from ctbot.net.tls import server_context
    from ctbot.robot import builtin_geometry, load_geometry
    from ctbot.web.app import create_app
    from ctbot.web.stack import NavigationStack

    log = logging.getLogger("ctbot.serve")
    if args.series_quiet_s is not None and not (0 < args.series_quiet_s <= 600):
        raise InputError(f"--series-quiet-s must be in (0, 600] seconds, got {args.series_quiet_s}")
    design = load_fiducial(args.fiducial)  # a design, or a fiducial set (the pose is then patient_T_base)
    geometry = load_geometry(args.geometry) if args.geometry else builtin_geometry()
    token, token_src = load_token(args.token_file)
    robot_connect = None
    if args.robot.lower() != "none":
        rhost, rport = _parse_hostport(args.robot)

        async def robot_connect():
            from ctbot.net.robot_client import RobotClient

            return await RobotClient.connect(rhost, rport, connect_timeout_s=3.0, wire_frame=args.robot_wire_frame)

    allowed = args.allow_aet or ["SCANNER"]
    # TLS files are checked before anything listens: a bad file is one line and exit 2
    if args.tls_cert is not None or args.tls_key is not None:
        server_context(args.tls_cert, args.tls_key, flag="--tls")
    dicom_tls = None
    if args.dicom_tls_cert is not None or args.dicom_tls_key is not None or args.dicom_tls_ca is not None:
        if args.dicom_tls_cert is None:
            raise InputError("--dicom-tls-ca needs --dicom-tls-cert and --dicom-tls-key")
        dicom_tls = server_context(args.dicom_tls_cert, args.dicom_tls_key, args.dicom_tls_ca, flag="--dicom-tls")
    https = args.tls_cert is not None
    try:
        stack = NavigationStack.open(args.store, design, geometry=geometry, robot_connect=robot_connect,
                                     scp=dict(ae_title=args.ae_title, allowed_calling_aets=allowed, host=args.host,
                                              port=args.dicom_port, ssl_context=dicom_tls),
                                     registration_process=True,
                                     **({} if args.series_quiet_s is None else {"series_quiet_s": args.series_quiet_s}))
    except OSError as e:  # the DICOM port is taken (another ctbot serve, a PACS) or not ours to bind
        print(f"ctbot serve: error: cannot listen for DICOM on {args.host}:{args.dicom_port}: "
              f"{e.strerror or e}; choose another --dicom-port", file=sys.stderr)
        return 2
    store, nav, scp = stack.store, stack.nav, stack.scp
    sock = web_port = None
    try:
        sock = socket.socket(socket.AF_INET6 if ":" in args.host else socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((args.host, args.port))
            sock.listen(64)
        except OSError as e:
            print(f"ctbot serve: error: cannot listen for the GUI on {args.host}:{args.port}: {e.strerror or e}; "
                  "choose another --port", file=sys.stderr)
            return 2
        web_port = sock.getsockname()[1]
        hosts = {"127.0.0.1", "localhost", "[::1]", args.host} | set(args.allowed_host or [])
        app = create_app(nav, token=token, allowed_hosts=sorted(hosts),
                         scp_info={"ae_title": scp.ae_title, "host": args.host, "port": scp.port,
                                   "allowed_calling_aets": allowed, "tls": dicom_tls is not None,
                                   "tls_client_certificates": args.dicom_tls_ca is not None})
        if args.host not in ("127.0.0.1", "localhost", "::1"):
            print(f"ctbot serve: WARNING: listening on {args.host}: reachable from the network; "
                  "the token protects the robot, the images are patient data", file=sys.stderr)
        shown = "127.0.0.1" if args.host in ("0.0.0.0", "::") else args.host
        scheme = "https" if https else "http"
        if token_src == "generated":
            print(f"ctbot serve: GUI {scheme}://{shown}:{web_port}/#token={token}", flush=True)
        else:  # a configured token is not echoed into logs
            print(f"ctbot serve: GUI {scheme}://{shown}:{web_port}/#token=<the token from {token_src}>", flush=True)
        tls_note = "" if dicom_tls is None else (" over TLS, client certificates required" if args.dicom_tls_ca
                                                 else " over TLS")
        print(f"ctbot serve: DICOM SCP {scp.ae_title} on {args.host}:{scp.port}{tls_note} "
              f"(calling AE titles accepted: {', '.join(allowed)})", flush=True)
        print(f"ctbot serve: robot {'none' if robot_connect is None else args.robot}; store {store.root}", flush=True)
        config = uvicorn.Config(app, log_level="warning", lifespan="off", ws="websockets-sansio"
                                if _has_ws_sansio() else "auto", timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S,
                                ssl_certfile=str(args.tls_cert) if https else None,
                                ssl_keyfile=str(args.tls_key) if https else None)
        # set on shutdown: ends the /ws handlers (uvicorn would otherwise wait for them forever)
        app.state.shutdown = asyncio.Event()

        class Server(uvicorn.Server):
            reason = None

            def handle_exit(self, sig, frame):
                self.reason = self.reason or signal.Signals(sig).name
                super().handle_exit(sig, frame)

            async def shutdown(self, sockets=None):
                # in order: no more images (the SCP stops accepting and aborts open associations);
                # no new web connections; the WebSockets closed by their handlers ("going away");
                # uvicorn's shutdown (open requests get GRACEFUL_SHUTDOWN_S, then are cancelled);
                # the navigator and the robot link close once serve() has returned
                _say(f"ctbot serve: {self.reason or 'exit requested'}: shutting down (DICOM SCP, web server, "
                     "navigator, robot link)")
                log.info("shutting down: %s", self.reason)
                await asyncio.to_thread(scp.close)
                for s in getattr(self, "servers", []):
                    s.close()
                app.state.shutdown.set()
                if self.server_state.tasks:
                    await asyncio.wait(set(self.server_state.tasks), timeout=GRACEFUL_SHUTDOWN_S / 3)
                await super().shutdown(sockets)

        server = Server(config)
        # SIGTERM before uvicorn installs its handlers (and after it restores this one): the
        # same clean shutdown; the no-op re-raise after uvicorn's shutdown leaves the cleanup below to run
        def early_exit(signum, frame):
            server.reason = server.reason or signal.Signals(signum).name
            server.should_exit = True

        signal.signal(signal.SIGTERM, early_exit)
        tls = ",".join(n for n, on in (("https", https), ("dicom", dicom_tls is not None)) if on)
        print(f"ctbot serve ready web={shown}:{web_port} dicom={args.host}:{scp.port}{' tls=' + tls if tls else ''} "
              f"store={store.root}", flush=True)
        asyncio.run(server.serve(sockets=[sock]))
    finally:
        log.info("closing the SCP, the navigator and the robot link, the store")
        stack.close(note="server_stopped")
        if sock is not None:
            sock.close()
        if web_port is not None:  # it served: say it stopped (a refused start has said why, in one line)
            _say("ctbot serve: stopped")
    return 0


#: seconds open HTTP requests and WebSockets get once a shutdown begins (then they are cancelled)
GRACEFUL_SHUTDOWN_S = 3


def _say(msg: str) -> None:
    """A line on stderr; never fails (the reader may be gone at shutdown)."""
    try:
        print(msg, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def _has_ws_sansio() -> bool:
    try:
        import uvicorn.protocols.websockets.websockets_sansio_impl  # noqa: F401

        return True
    except ImportError:
        return False
