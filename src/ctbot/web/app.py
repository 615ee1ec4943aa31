"""The web GUI's server: a JSON API, a WebSocket of live updates and the static GUI (FastAPI).

Security by default (see ``docs/server.md``):

- ``ctbot serve`` binds 127.0.0.1 unless told otherwise; the ``Host`` header must name
  an allowed host (protection against DNS rebinding from a web page);
- every ``/api`` request except ``GET /api/health`` and ``POST /api/estop`` needs the
  operator token (``Authorization: Bearer <token>`` or ``X-Ctbot-Token``), compared in
  constant time; so does the API description ``GET /api/openapi.json`` (``/docs`` and
  ``/redoc`` are not served). The token is not a cookie, so another site's page cannot make
  the browser send it (no CSRF);
- the WebSocket ``/ws`` is authenticated by its first message, ``{"type": "auth", "token":
  ...}`` (never the URL, which browsers print in their error messages); a socket that has
  not authenticated within :data:`WS_AUTH_TIMEOUT_S`, sends a wrong token, puts one in the
  URL or comes from another site's page (:func:`foreign_origin`) is closed with 1008
  (policy violation) and the reason;
- the emergency stop needs no token: it can only stop the robot, and nothing may stand
  between an operator and stopping it. It is logged with the client's address. It cannot
  be forged by another site's page (:func:`estop_refusal`: a browser's request must be
  same-origin and carry ``X-Ctbot-Estop: 1``, which no cross-origin page can send without
  a CORS preflight, and the server grants none). See ``docs/safety.md`` (H29);
- images are addressed by SOP Instance UID (validated as a DICOM UID) and read from the
  path the store recorded, checked to lie inside the case store: no request names a file;
- request bodies are validated (pydantic) and ctbot errors become JSON
  ``{"error": "...", "kind": "..."}``, the status chosen by the error's type: 400
  (``InputError``: bad input), 404 (``NotFoundError``), 409 (``StateError``: not allowed now,
  changed meanwhile), 422 (``UnreachableError``), 503 (``RobotFault``: the robot or its link).

API (all JSON): ``GET /api/health``, ``GET /api/status``, ``GET|POST /api/cases``,
``GET /api/cases/{id}``, ``GET /api/cases/{id}/events``, ``GET /api/cases/{id}/export``,
``POST /api/cases/{id}/plan``, ``POST /api/cases/{id}/displacement`` (``{"tip", "target"}``: the
point-and-click move, a plan like any other), ``POST /api/cases/{id}/draft`` (a window changed its picks:
every confirmation of the case is void), ``POST /api/cases/{id}/confirm`` (``{"digest",
"epoch"}``: the plan and the confirmation epoch the window was shown),
``POST /api/cases/{id}/keep-registration`` (after a failed newer registration scan),
``POST /api/cases/{id}/registration-offer`` (use the joint registration offered while planning),
``POST /api/cases/{id}/event/{event}``, ``POST /api/estop``, ``POST /api/robot/release``,
``GET /api/instances/{uid}`` (geometry + overlay), ``GET /api/instances/{uid}/pixels``
(float32 little-endian, rows × cols), ``WS /ws``.
"""

import asyncio
import json
import logging
import math
import secrets
from pathlib import Path
from typing import Any

import numpy as np

from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field
from starlette.middleware.trustedhost import TrustedHostMiddleware

from ctbot.transforms import check_point
from ctbot.errors import CtbotError, InputError, NotFoundError, RobotFault, StateError, UnreachableError
from ctbot.workflow.store import check_case_id, check_uid

__all__ = ["create_app", "estop_refusal", "foreign_origin", "STATIC_DIR", "ESTOP_HEADER", "WS_AUTH_TIMEOUT_S",
           "WS_POLICY_VIOLATION"]

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).parent / "static"

#: the header a browser page must send with ``POST /api/estop`` (value ``1``): a custom header
#: makes a cross-origin request "non-simple", so the browser asks first (CORS preflight), and
#: the server never says yes
ESTOP_HEADER = "X-Ctbot-Estop"
#: seconds a WebSocket may stay open without its ``auth`` message
WS_AUTH_TIMEOUT_S = 5.0
#: RFC 6455 close code for an unauthenticated or misbehaving socket
WS_POLICY_VIOLATION = 1008

#: request headers only browsers send: a request with one of them is held to the browser rules
_BROWSER_HEADERS = ("origin", "referer", "sec-fetch-site", "sec-fetch-mode")


def foreign_origin(headers) -> str | None:
    """The ``Origin`` of a request sent by another site's page, or None (same origin, or no browser).

    Same origin: the page's host:port is the ``Host`` the request was sent to (the scheme may
    differ behind a TLS-terminating proxy: one port is one server, so a page on this
    host:port was served by ctbot). ``Origin: null`` (sandboxed frames, files) is foreign.

    >>> foreign_origin({"Host": "127.0.0.1:8000", "Origin": "http://127.0.0.1:8000"}) is None
    True
    >>> foreign_origin({"Host": "127.0.0.1:8000", "Origin": "http://127.0.0.1:9000"})
    'http://127.0.0.1:9000'
    """
    h = {k.lower(): v for k, v in headers.items()}
    origin = h.get("origin")
    if origin is None or origin.partition("://")[2] == h.get("host", "").lower():
        return None
    return origin[:100]


def estop_refusal(headers) -> str | None:
    """Why an unauthenticated ``POST /api/estop`` looks forged by another site's page, or None to stop.

    The rule (threat model in ``docs/safety.md``, H29): a request that carries none of the
    headers browsers add (``Origin``, ``Referer``, ``Sec-Fetch-*``) and no browser
    ``User-Agent`` comes from a program (``ctbot estop``, a foot-switch script, ``curl``)
    and stops the robot, whatever else it carries. A browser's request stops it only if it
    is same-origin (``Origin`` naming the ``Host`` it was sent to, ``Sec-Fetch-Site``
    ``same-origin`` when sent) and carries ``X-Ctbot-Estop: 1``. (A request with the operator
    token is not asked: ctbot's window sends it, so its stop holds behind any proxy.)

    Parameters
    ----------
    headers : mapping
        The request headers (any case of keys).

    Examples
    --------
    >>> estop_refusal({}) is None
    True
    >>> estop_refusal({"host": "127.0.0.1:8000", "origin": "http://127.0.0.1:8000",
    ...                "x-ctbot-estop": "1"}) is None
    True
    >>> estop_refusal({"host": "127.0.0.1:8000", "origin": "http://evil.example"})
    "a cross-origin emergency stop (from 'http://evil.example') is refused: another site's page cannot stop the robot"
    """
    h = {k.lower(): v for k, v in headers.items()}
    browser = any(k in h for k in _BROWSER_HEADERS) or h.get("user-agent", "").startswith("Mozilla/")
    if not browser:
        return None
    origin = foreign_origin(h)
    if origin is not None:
        return f"a cross-origin emergency stop (from {origin!r}) is refused: another site's page cannot stop the robot"
    site = h.get("sec-fetch-site")
    if site is not None and site not in ("same-origin", "none"):
        return f"an emergency stop sent by a {site[:20]} page is refused: use ctbot's own window"
    if h.get(ESTOP_HEADER.lower()) != "1":
        return (f"an emergency stop from a browser needs the header {ESTOP_HEADER}: 1 (ctbot's own window sends it; "
                "a program without browser headers needs nothing)")
    return None


def _jsonable(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, np.ndarray):
        return _jsonable(o.tolist())
    if isinstance(o, np.generic):
        return _jsonable(o.item())
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


# ---------------------------------------------------------------------- request bodies

class Point(BaseModel):
    patient: list[float] | None = Field(default=None, min_length=3, max_length=3)
    sop_instance_uid: str | None = None
    frame: int = Field(default=0, ge=0, le=100000)
    row: float | None = None
    col: float | None = None

class PlanBody(BaseModel):
    entry: Point
    target: Point
    version: int | None = None

class DisplacementBody(BaseModel):
    tip: Point
    target: Point
    version: int | None = None

class ConfirmBody(BaseModel):
    digest: str = Field(min_length=64, max_length=64, pattern="^[0-9a-f]{64}$")
    epoch: int


class KeepRegistrationBody(BaseModel):
    sop_instance_uid: str = Field(min_length=1, max_length=64)

class CaseBody(BaseModel):
    label: str = Field(default="", max_length=200)

class EventBody(BaseModel):
    version: int | None = None
    note: str | None = Field(default=None, max_length=500)


def create_app(nav, *, token: str, allowed_hosts=("127.0.0.1", "localhost"), scp_info: dict | None = None):
    """Build the FastAPI application around a started :class:`~ctbot.workflow.navigator.Navigator`.

    Parameters
    ----------
    nav : Navigator
    token : str
        The operator token (at least 16 characters).
    allowed_hosts : sequence of str
        Values accepted in the ``Host`` header (``"*"`` accepts any).
    scp_info : dict, optional
        Shown by ``/api/status`` (AE title, port).
    """
    if not isinstance(token, str) or len(token) < 16:
        raise InputError("the operator token must be a string of at least 16 characters")
    # the API description is served to the operator only (with the token, below); no /docs or /redoc pages
    app = FastAPI(title="ctbot navigation", version="1", docs_url=None, redoc_url=None, openapi_url=None)
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=list(allowed_hosts))
    app.state.nav = nav

    # ------------------------------------------------------------------ errors

    status_of = ((NotFoundError, 404), (StateError, 409), (UnreachableError, 422), (RobotFault, 503),
                 (InputError, 400))

    @app.exception_handler(RequestValidationError)
    async def _invalid_request(request: Request, exc: RequestValidationError):
        # the default answer echoes the input, which may hold values JSON cannot carry (1e400, NaN): never a 500
        detail = json.loads(json.dumps(_jsonable(exc.errors()), default=str))
        return JSONResponse({"error": "invalid request: " + "; ".join(
            f"{'.'.join(str(x) for x in e.get('loc', ()))}: {e.get('msg')}" for e in detail), "detail": detail},
            status_code=422)

    @app.exception_handler(CtbotError)
    async def _ctbot_error(request: Request, exc: CtbotError):
        code = next((c for t, c in status_of if isinstance(exc, t)), 500)
        if code == 500:
            log.error("unclassified ctbot error on %s: %s", request.url.path, exc)
        return JSONResponse({"error": str(exc), "kind": type(exc).__name__}, status_code=code)

    # ------------------------------------------------------------------ auth

    def token_ok(given) -> bool:
        return isinstance(given, str) and bool(given) and secrets.compare_digest(given.encode(), token.encode())

    def given_token(authorization: str | None, x_ctbot_token: str | None) -> str | None:
        if authorization and authorization.lower().startswith("bearer "):
            return authorization[7:].strip()
        return x_ctbot_token

    def operator(request: Request, authorization: str | None = Header(default=None),
                 x_ctbot_token: str | None = Header(default=None)) -> str:
        if not token_ok(given_token(authorization, x_ctbot_token)):
            raise HTTPException(status_code=401, detail="operator token missing or wrong",
                                headers={"WWW-Authenticate": "Bearer"})
        host = request.client.host if request.client else "?"
        return f"operator@{host}"

    def to_patient(p: Point) -> list[float]:
        if p.patient is not None:
            return check_point(p.patient, "`patient`", unit="mm, LPS").tolist()
        if p.sop_instance_uid is None or p.row is None or p.col is None:
            raise InputError("a point is either {'patient': [x, y, z]} or {'sop_instance_uid', 'row', 'col'}")
        return nav.rc_to_patient(check_uid(p.sop_instance_uid, "sop_instance_uid"), p.frame, p.row, p.col)

    # ------------------------------------------------------------------ routes

    @app.get("/", include_in_schema=False)
    def index():
        return FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

    @app.get("/favicon.ico", include_in_schema=False)
    def favicon():
        return Response(status_code=204)

    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/api/health")
    def health():
        return {"ok": True}

    @app.get("/api/openapi.json", include_in_schema=False)
    def openapi(who: str = Depends(operator)):
        return app.openapi()

    @app.get("/api/status")
    def status(who: str = Depends(operator)):
        case = nav.active_case()
        return _jsonable({"active_case": case["id"] if case else None, "robot": nav.robot_status(),
                          "scp": scp_info or {}, "design": nav.design.name})

    @app.get("/api/cases")
    def cases(who: str = Depends(operator)):
        return _jsonable(nav.store.cases())

    @app.post("/api/cases")
    def new_case(body: CaseBody, who: str = Depends(operator)):
        return _jsonable(nav.new_case(body.label, actor=who))

    @app.get("/api/cases/{case_id}")
    def case(case_id: str, who: str = Depends(operator)):
        return _jsonable(nav.case_view(check_case_id(case_id)))

    @app.get("/api/cases/{case_id}/events")
    def events(case_id: str, after: int = Query(default=0, ge=0), who: str = Depends(operator)):
        return _jsonable(nav.store.events(check_case_id(case_id), after=after))

    @app.get("/api/cases/{case_id}/export")
    def export(case_id: str, who: str = Depends(operator)):
        cid = check_case_id(case_id)
        nav.store.append_event(cid, "case_exported", {"by": who}, who)
        return JSONResponse(_jsonable(nav.store.export_case(cid)),
                            headers={"Content-Disposition": f'attachment; filename="{cid}.json"'})

    @app.post("/api/cases/{case_id}/plan")
    def plan(case_id: str, body: PlanBody, who: str = Depends(operator)):
        cid = check_case_id(case_id)
        return _jsonable(nav.plan(cid, to_patient(body.entry), to_patient(body.target), actor=who,
                                  expected_version=body.version))

    @app.post("/api/cases/{case_id}/displacement")
    def displacement(case_id: str, body: DisplacementBody, who: str = Depends(operator)):
        cid = check_case_id(case_id)
        return _jsonable(nav.plan_displacement(cid, to_patient(body.tip), to_patient(body.target), actor=who,
                                               expected_version=body.version))

    @app.post("/api/cases/{case_id}/draft")
    def draft(case_id: str, discard: bool = Query(default=False), who: str = Depends(operator)):
        return {"ok": True, "epoch": nav.draft(check_case_id(case_id), actor=who, discard=discard)}

    @app.post("/api/cases/{case_id}/confirm")
    def confirm(case_id: str, body: ConfirmBody, who: str = Depends(operator)):
        nav.confirm_move(check_case_id(case_id), body.digest, body.epoch, actor=who)
        return {"ok": True, "phase": "positioning"}

    @app.post("/api/cases/{case_id}/keep-registration")
    def keep_registration(case_id: str, body: KeepRegistrationBody, who: str = Depends(operator)):
        case = nav.keep_registration(check_case_id(case_id), check_uid(body.sop_instance_uid, "sop_instance_uid"),
                                     actor=who)
        return _jsonable({"ok": True, "phase": case["phase"], "version": case["version"]})

    @app.post("/api/cases/{case_id}/registration-offer")
    def accept_registration_offer(case_id: str, who: str = Depends(operator)):
        case = nav.accept_registration_offer(check_case_id(case_id), actor=who)
        return _jsonable({"ok": True, "phase": case["phase"], "version": case["version"]})

    @app.post("/api/robot/release")
    def release(case_id: str | None = Query(default=None), who: str = Depends(operator)):
        return _jsonable(nav.release_robot(actor=who, case_id=check_case_id(case_id) if case_id else None))

    @app.post("/api/cases/{case_id}/event/{event}")
    def operator_event(case_id: str, event: str, body: EventBody | None = None, who: str = Depends(operator)):
        body = body or EventBody()
        case = nav.operator_event(check_case_id(case_id), event, actor=who,
                                  payload={"note": body.note} if body.note else None, expected_version=body.version)
        return _jsonable({"ok": True, "phase": case["phase"], "version": case["version"]})

    @app.post("/api/estop")
    def estop(request: Request, case_id: str | None = Query(default=None),
              authorization: str | None = Header(default=None), x_ctbot_token: str | None = Header(default=None)):
        # nothing about the operator's request may prevent the stop: a bad case id is reported in the answer,
        # not refused; only a request forged by another site's page is (the operator's token always stops)
        host = request.client.host if request.client else "?"
        if not token_ok(given_token(authorization, x_ctbot_token)):
            why = estop_refusal(request.headers)
            if why is not None:
                log.warning("emergency stop from %s refused: %s", host, why)
                return JSONResponse({"error": why, "kind": "ForgedRequest"}, status_code=403)
        return _jsonable(nav.emergency_stop(case_id or None, actor=f"estop@{host}"))

    @app.get("/api/instances/{sop_uid}")
    def instance(sop_uid: str, frame: int = Query(default=0, ge=0, le=100000), who: str = Depends(operator)):
        uid = check_uid(sop_uid, "sop_instance_uid")
        inst = nav.store.instance(uid)
        slc, n_frames = nav.slice_and_frame_count(uid, frame)
        reg = nav.store.registration(uid) or {}
        out = {"instance": inst, "frame": frame, "n_frames": n_frames, "rows": slc.shape[0], "cols": slc.shape[1],
               "pixel_spacing": list(slc.pixel_spacing), "patient_T_slice": slc.patient_T_slice,
               "modality": slc.modality, "is_hu": slc.is_hu, "registration": None, "control": reg.get("control"),
               # the instance's processing outcome, with its reason when it has no per-frame result (internal error)
               "processing": {"status": reg.get("status"), "reason": reg.get("reason")} if reg else None}
        frames = reg.get("frames") or []
        if reg.get("provisional"):  # opened by the operator: re-measured now, its final result follows
            out["processing"]["provisional"] = True
            out["processing"]["remeasure"] = nav.remeasure(uid)
        if frame < len(frames):
            fr = frames[frame]
            ov = {k: fr.get(k) for k in ("status", "reason", "n_rods", "rods_expected", "rms_residual_mm",
                                         "rms_residual_px", "predicted_tre_mm", "matches", "unmatched_spots")}
            ov["provisional"] = bool(fr.get("provisional"))
            ov["predicted"] = []
            if fr.get("fid_T_slice") is not None:
                xy, inside, _ = nav.design.intersect_plane(np.asarray(fr["fid_T_slice"], float))
                sp = slc.pixel_spacing
                for rod, (x, y), ins in zip(nav.design.ids, xy, inside):
                    if np.all(np.isfinite([x, y])):
                        ov["predicted"].append({"rod": rod, "row": y / sp[0], "col": x / sp[1], "inside": bool(ins)})
            out["registration"] = ov
        return _jsonable(out)

    @app.get("/api/instances/{sop_uid}/pixels")
    def pixels(sop_uid: str, frame: int = Query(default=0, ge=0, le=100000), who: str = Depends(operator)):
        slc = nav.slice_of(check_uid(sop_uid, "sop_instance_uid"), frame)
        data = np.ascontiguousarray(slc.pixels, dtype="<f4").tobytes()
        return Response(data, media_type="application/octet-stream",
                        headers={"X-Rows": str(slc.shape[0]), "X-Cols": str(slc.shape[1]),
                                 "Cache-Control": "private, max-age=3600"})

    # ------------------------------------------------------------------ live updates

    async def ws_authenticate(websocket: WebSocket) -> bool:
        """Accept, then wait for ``{"type": "auth", "token": ...}``; close 1008 with the reason otherwise."""
        await websocket.accept()
        why = None
        if (origin := foreign_origin(websocket.headers)) is not None:  # browsers let any page open a socket
            why = f"a WebSocket from another site's page ({origin}) is refused"
        elif "token" in websocket.query_params:
            why = "the token does not go in the URL: send {\"type\": \"auth\", \"token\": ...} as the first message"
        else:
            try:
                first = await asyncio.wait_for(websocket.receive_text(), timeout=app.state.ws_auth_timeout_s)
                msg = json.loads(first)
            except asyncio.TimeoutError:
                why = f"not authenticated within {app.state.ws_auth_timeout_s:g} s"
            except (ValueError, KeyError):  # not JSON; a binary frame
                msg = None
            except (WebSocketDisconnect, RuntimeError):
                return False
            if why is None and not (isinstance(msg, dict) and msg.get("type") == "auth"):
                why = "the first message must be {\"type\": \"auth\", \"token\": ...}"
            elif why is None and not token_ok(msg.get("token")):
                why = "operator token wrong"
        if why is None:
            return True
        host = websocket.client.host if websocket.client else "?"
        log.warning("WebSocket from %s refused: %s", host, why)
        try:
            await websocket.close(code=WS_POLICY_VIOLATION, reason=why)
        except RuntimeError:  # the client went first
            pass
        return False

    app.state.ws_auth_timeout_s = WS_AUTH_TIMEOUT_S

    @app.websocket("/ws")
    async def ws(websocket: WebSocket):
        if not await ws_authenticate(websocket):
            return
        loop = asyncio.get_running_loop()
        q: asyncio.Queue = asyncio.Queue(maxsize=1000)

        def push(msg: dict) -> None:
            def put() -> None:
                if q.full():
                    q.get_nowait()  # drop the oldest: the GUI reloads state on each message anyway
                q.put_nowait(msg)

            loop.call_soon_threadsafe(put)

        off = nav.listen(push)
        # the server shutting down (an asyncio.Event set by `ctbot serve`) ends the loop: uvicorn
        # waits for this handler to return before it exits
        shutdown = getattr(app.state, "shutdown", None)
        stopping = asyncio.ensure_future(shutdown.wait()) if shutdown is not None else None
        get = None
        try:
            case = nav.active_case()
            await websocket.send_json(_jsonable({"type": "hello", "active_case": case["id"] if case else None,
                                                 "robot": nav.robot_status()}))
            while True:
                get = asyncio.ensure_future(q.get())
                if stopping is not None:
                    await asyncio.wait({get, stopping}, return_when=asyncio.FIRST_COMPLETED)
                    if stopping.done():
                        await websocket.close(code=1001)  # going away
                        break
                await websocket.send_json(_jsonable(await get))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            off()
            for t in (get, stopping):
                if t is not None:
                    t.cancel()

    return app
