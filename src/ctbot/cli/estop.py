"""``ctbot estop``: press the emergency stop of a running ``ctbot serve`` from a terminal or a script.

It needs no token (as the GUI's button): it sends ``POST /api/estop`` as a program, with
the ``X-Ctbot-Estop: 1`` header, and prints the robot's answer. Exit status: 0 when the
robot acknowledged the stop; 1 when the server could not be reached, refused the request,
or the robot did not answer (then: use the hardware stop); 2 for a usage error.
"""

from __future__ import annotations

import argparse
import json
import sys


def add_parser(sub) -> None:
    p = sub.add_parser("estop", help="emergency stop of a running ctbot serve (no token needed)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="http://127.0.0.1:8000", metavar="URL",
                   help="the server's web address (default http://127.0.0.1:8000; https://... with --tls-ca)")
    p.add_argument("--case", default=None, metavar="CASE_ID", help="the case the stop is filed against (default: "
                   "the moving or the active case; a wrong id is reported, the robot is stopped anyway)")
    p.add_argument("--tls-ca", default=None, metavar="CA.pem",
                   help="certificate (or CA) to trust for an https:// server with a self-signed certificate")
    p.add_argument("--json", action="store_true", help="print the server's answer as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import ssl
    import urllib.error
    import urllib.parse
    import urllib.request

    from ctbot.web.app import ESTOP_HEADER

    url = args.server.rstrip("/")
    if urllib.parse.urlsplit(url).scheme not in ("http", "https"):
        print(f"ctbot estop: error: --server must be an http:// or https:// address, got {args.server!r}",
              file=sys.stderr)
        return 2
    ctx = None
    if url.startswith("https://"):
        try:
            ctx = ssl.create_default_context(cafile=args.tls_ca)
        except (OSError, ssl.SSLError) as e:
            print(f"ctbot estop: error: cannot read --tls-ca {args.tls_ca}: {e}", file=sys.stderr)
            return 2
    path = "/api/estop" + (f"?case_id={urllib.parse.quote(args.case)}" if args.case else "")
    req = urllib.request.Request(url + path, method="POST", data=b"",
                                 headers={ESTOP_HEADER: "1", "User-Agent": "ctbot-estop"})
    try:
        with urllib.request.urlopen(req, timeout=10, context=ctx) as r:
            out = json.loads(r.read())
    except urllib.error.HTTPError as e:
        print(f"ctbot estop: THE SERVER REFUSED THE STOP (HTTP {e.code}): {e.read()[:300].decode(errors='replace')}"
              " — use the hardware stop", file=sys.stderr)
        return 1
    except (OSError, ValueError) as e:
        print(f"ctbot estop: CANNOT REACH {url}: {getattr(e, 'reason', e)} — use the hardware stop", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(out))
    if out.get("robot"):
        if not args.json:
            print(f"ctbot estop: robot halted and latched (robot answered: {out['robot'].get('status')}); "
                  f"case {out.get('case_id')}: {out.get('phase')}; release it in the GUI (Reset)")
        if out.get("case_error"):
            print(f"ctbot estop: note: {out['case_error']}", file=sys.stderr)
        return 0
    why = out.get("robot_error") or "no robot is configured on this server"
    print(f"ctbot estop: stop recorded but THE ROBOT DID NOT ACKNOWLEDGE IT: {why} — use the hardware stop",
          file=sys.stderr)
    return 1
