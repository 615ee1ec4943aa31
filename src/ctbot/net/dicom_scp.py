"""DICOM Storage SCP (pynetdicom): receive CT/MR images from the scanner, store them durably.

What it accepts:

- associations whose *calling* AE title is in the configured list (others are rejected
  at association time: A-ASSOCIATE-RJ, "calling AE title not recognised") and whose
  *called* AE title is this SCP's;
- C-STORE of CT Image, Enhanced CT, Legacy Converted Enhanced CT, MR Image, Enhanced
  MR and Legacy Converted Enhanced MR Storage, in uncompressed or lossless transfer
  syntaxes only (a lossy image must not be used to measure sub-millimetre positions);
  any other SOP class or syntax is refused in the presentation-context negotiation;
- C-ECHO (Verification).

Each C-STORE is answered only after the instance is on disk (file and directory
``fsync`` ed, index row and audit event committed: see
:meth:`ctbot.workflow.store.CaseStore.put_instance`). Failure statuses carry an Error
Comment: 0xA700 out of resources (disk, database), 0xA900 data set does not match
the request (SOP Instance/Class UID differ from the command's), 0xC000 cannot
understand (bad UIDs, an instance already stored with other content). Registration is
not done here: the :class:`~ctbot.workflow.navigator.Navigator` queues it for its
worker, so the SCP answers as fast as the disk allows.

References: DICOM PS3.4 Annex B (Storage Service Class, status codes B.2.3), PS3.7
9.1.1 (C-STORE), PS3.8 (association negotiation); pynetdicom's ``AE.require_calling_aet``
and ``Event.encoded_dataset()`` (the bytes as received, written without re-encoding).
"""

from __future__ import annotations

import logging
import re
import threading
from typing import Callable

from ctbot.errors import CtbotError, InputError

__all__ = ["StorageSCP", "STORAGE_SOP_CLASSES", "TRANSFER_SYNTAXES"]

log = logging.getLogger(__name__)

STORAGE_SOP_CLASSES = {
    "1.2.840.10008.5.1.4.1.1.2": "CT Image Storage",
    "1.2.840.10008.5.1.4.1.1.2.1": "Enhanced CT Image Storage",
    "1.2.840.10008.5.1.4.1.1.2.2": "Legacy Converted Enhanced CT Image Storage",
    "1.2.840.10008.5.1.4.1.1.4": "MR Image Storage",
    "1.2.840.10008.5.1.4.1.1.4.1": "Enhanced MR Image Storage",
    "1.2.840.10008.5.1.4.1.1.4.4": "Legacy Converted Enhanced MR Image Storage",
}

TRANSFER_SYNTAXES = [
    "1.2.840.10008.1.2.1",  # Explicit VR Little Endian
    "1.2.840.10008.1.2",  # Implicit VR Little Endian
    "1.2.840.10008.1.2.1.99",  # Deflated Explicit VR Little Endian
    "1.2.840.10008.1.2.2",  # Explicit VR Big Endian (retired, still sent by old scanners)
    "1.2.840.10008.1.2.4.70",  # JPEG Lossless SV1
    "1.2.840.10008.1.2.4.57",  # JPEG Lossless (process 14)
    "1.2.840.10008.1.2.4.80",  # JPEG-LS Lossless
    "1.2.840.10008.1.2.4.90",  # JPEG 2000 Lossless
    "1.2.840.10008.1.2.5",  # RLE Lossless
]

#: The Maximum Length this SCP offers for P-DATA PDUs (PS3.8 D.1): what a peer cuts its data
#: sets into (capped by its own maximum send size). pynetdicom's default, 16 382 bytes, cuts a
#: 512² CT slice (525 kB) into 33 PDUs, each read in its own turn of pynetdicom's reactor (a
#: 1 ms sleep included): 300 slices into a bare pynetdicom SCP took 3.3-3.6 s, 2.2-2.7 s at
#: 1 MiB, which holds a slice in one PDU. (pynetdicom does not refuse a longer PDU from a peer;
#: this is what is offered, not a limit enforced on receipt.)
MAX_PDU_BYTES = 1 << 20

_AE_OK = set(" !\"#$%&'()*+,-./0123456789:;<=>?@ABCDEFGHIJKLMNOPQRSTUVWXYZ[]^_`abcdefghijklmnopqrstuvwxyz{|}~")


def _check_ae(title: str, what: str) -> str:
    t = str(title).strip()
    if not 1 <= len(t) <= 16 or any(ch not in _AE_OK or ch == "\\" for ch in t):
        raise InputError(f"{what} must be 1-16 printable ASCII characters without backslash, got {title!r}")
    return t


class StorageSCP:
    """The scanner-facing DICOM server.

    Parameters
    ----------
    receive : callable
        ``receive(data: bytes, *, sop_uid, sop_class_uid, study_uid, series_uid,
        instance_number, calling_ae) -> dict``; must return only once the instance is
        durable (e.g. :meth:`ctbot.workflow.navigator.Navigator.receive_instance`).
        :class:`~ctbot.errors.InputError` → 0xC000, any other error → 0xA700.
    ae_title : str
        This SCP's AE title (the called AE title peers must use).
    allowed_calling_aets : list of str
        Calling AE titles accepted; empty is refused (an SCP open to anyone on the
        network is not a default).
    host, port : str, int
        Bind address (default 127.0.0.1) and port (0 picks a free one; see :attr:`port`).
    on_event : callable(kind, payload), optional
        Receives ``association_rejected`` / ``association_accepted`` / ``echo``, for
        the audit log.
    ssl_context : ssl.SSLContext, optional
        Serve DICOM over TLS (PS3.15 Annex B) with this server context
        (:func:`ctbot.net.tls.server_context`; with a CA, peers must present a certificate
        it signed). None (the default): plain TCP. A TLS port refuses plain-TCP peers.
    describe : callable(dataset) -> dict, optional
        More keyword arguments for ``receive``, from the data set as decoded here (what the
        receiver would otherwise read from the stored file again); an error in it is logged
        and the slice received without them.
    """

    def __init__(self, receive: Callable, *, ae_title: str = "CTBOT", allowed_calling_aets=("SCANNER",),
                 host: str = "127.0.0.1", port: int = 11112, on_event: Callable[[str, dict], None] | None = None,
                 max_associations: int = 8, ssl_context=None, describe: Callable | None = None):
        from pynetdicom import AE

        self._receive = receive
        self._describe = describe
        self.ae_title = _check_ae(ae_title, "`ae_title`")
        allowed = [_check_ae(a, "a calling AE title") for a in allowed_calling_aets]
        if not allowed:
            raise InputError("`allowed_calling_aets` is empty: name the scanner(s) allowed to send images")
        self.allowed = allowed
        if not isinstance(port, int) or not 0 <= port <= 65535:
            raise InputError(f"`port` must be an integer in 0..65535, got {port!r}")
        self.host, self._port = str(host), port
        self._on_event = on_event or (lambda kind, payload: None)
        ae = AE(ae_title=self.ae_title)
        ae.require_calling_aet = allowed
        ae.require_called_aet = True
        ae.maximum_associations = int(max_associations)
        ae.maximum_pdu_size = MAX_PDU_BYTES
        ae.network_timeout = 60
        ae.acse_timeout = 30
        ae.dimse_timeout = 60
        for uid in STORAGE_SOP_CLASSES:
            ae.add_supported_context(uid, TRANSFER_SYNTAXES)
        ae.add_supported_context("1.2.840.10008.1.1", ["1.2.840.10008.1.2.1", "1.2.840.10008.1.2"])
        self._ae = ae
        self.ssl_context = ssl_context
        if ssl_context is not None and hasattr(ssl_context, "on_refused"):  # a peer refused at the TLS handshake
            ssl_context.on_refused = lambda peer, why: self._safe_event(
                "association_rejected", {"address": peer, "reason": f"TLS handshake failed: {why}"})
        self._server = None
        self.n_stored = 0
        self.n_failed = 0
        self._count_lock = threading.Lock()

    @property
    def port(self) -> int:
        """The port actually bound (after :meth:`start`)."""
        if self._server is not None:
            return int(self._server.server_address[1])
        return self._port

    def start(self) -> "StorageSCP":
        from pynetdicom import evt

        handlers = [(evt.EVT_C_STORE, self._on_store), (evt.EVT_C_ECHO, self._on_echo),
                    (evt.EVT_REJECTED, self._on_rejected), (evt.EVT_ACCEPTED, self._on_accepted)]
        self._server = self._ae.start_server((self.host, self._port), block=False, evt_handlers=handlers,
                                             ssl_context=self.ssl_context)
        log.info("DICOM SCP %s listening on %s:%d%s (calling AE titles accepted: %s)", self.ae_title, self.host,
                 self.port, " over TLS" if self.ssl_context is not None else "", ", ".join(self.allowed))
        return self

    def close(self) -> None:
        """Stop accepting associations, then abort those still open (a C-STORE not answered yet
        is not acknowledged: the scanner sends it again). Idempotent."""
        if self._server is not None:
            self._server.shutdown()
            self._server = None
            for assoc in self._ae.active_associations:
                try:
                    assoc.abort()
                except Exception:  # noqa: BLE001 - best effort at shutdown
                    log.exception("aborting an association at shutdown")

    def __enter__(self) -> "StorageSCP":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ handlers

    @staticmethod
    def _peer(event) -> dict:
        a = event.assoc
        return {"calling_ae": str(a.requestor.ae_title).strip(), "address": a.requestor.address,
                "port": a.requestor.port}

    def _on_rejected(self, event) -> None:
        info = self._peer(event)
        rq = getattr(event.assoc.requestor, "primitive", None)
        called = str(getattr(rq, "called_ae_title", "") or "").strip()
        ours = str(event.assoc.acceptor.ae_title).strip()
        allowed = [str(a).strip() for a in (event.assoc.ae.require_calling_aet or [])]
        if allowed and info["calling_ae"] not in allowed:
            why = f"calling AE title {info['calling_ae']!r} not allowed"
        elif called and called != ours:
            why = f"called AE title {called!r} is not this SCP's ({ours!r})"
        else:
            why = "association refused"
        log.warning("association from %s (%s) rejected: %s", info["calling_ae"], info["address"], why)
        self._safe_event("association_rejected", {**info, "called_ae": called or None, "reason": why})

    def _on_accepted(self, event) -> None:
        info = self._peer(event)
        self._safe_event("association_accepted", info)
        refused = []
        for cx in getattr(event.assoc, "rejected_contexts", []) or []:
            if str(cx.abstract_syntax) not in STORAGE_SOP_CLASSES:
                continue  # peers propose many SOP classes; an image ctbot would store is what matters
            proposed = [str(t) for t in (cx.transfer_syntax or [])]
            refused.append({"abstract_syntax": str(cx.abstract_syntax), "transfer_syntaxes": proposed,
                            "reason": "lossy (or unsupported) transfer syntaxes only: ctbot stores images exactly "
                                      "as scanned, lossless"})
        if refused:  # the peer sees a refused presentation context; ctbot's side keeps a trace too
            log.warning("association from %s: %d presentation context(s) refused: %s", info["calling_ae"],
                        len(refused), "; ".join(f"{r['abstract_syntax']} ({r['reason']})" for r in refused))
            self._safe_event("contexts_refused", {**info, "contexts": refused})

    def _on_echo(self, event) -> int:
        self._safe_event("echo", self._peer(event))
        return 0x0000

    def _safe_event(self, kind: str, payload: dict) -> None:
        try:
            self._on_event(kind, payload)
        except Exception:  # noqa: BLE001 - auditing must not break the association
            log.exception("cannot record %s", kind)

    def _fail(self, status: int, comment: str):
        from pydicom.dataset import Dataset

        with self._count_lock:
            self.n_failed += 1
        log.warning("C-STORE refused (0x%04X): %s", status, comment)
        ds = Dataset()
        ds.Status = status
        ds.ErrorComment = error_comment(comment)
        return ds

    def _on_store(self, event):
        calling = str(event.assoc.requestor.ae_title).strip()
        req = event.request
        req_sop = str(req.AffectedSOPInstanceUID or "")
        req_cls = str(req.AffectedSOPClassUID or "")
        try:
            ds = event.dataset
            sop = str(ds.get("SOPInstanceUID", ""))
            cls = str(ds.get("SOPClassUID", ""))
            study = ds.get("StudyInstanceUID")
            series = ds.get("SeriesInstanceUID")
            inst_no = ds.get("InstanceNumber")
        except Exception as e:  # noqa: BLE001 - a data set pydicom cannot decode
            return self._fail(0xC000, f"cannot decode the data set: {e}")
        if sop != req_sop or cls != req_cls:
            return self._fail(0xA900, f"data set UIDs ({sop}, {cls}) differ from the request ({req_sop}, {req_cls})")
        if cls not in STORAGE_SOP_CLASSES:
            return self._fail(0xA900, f"SOP class {cls} is not a CT/MR image storage class")
        try:
            inst_no = int(inst_no) if inst_no not in (None, "") else None
        except (TypeError, ValueError):
            inst_no = None
        extra = {}
        if self._describe is not None:
            try:
                extra = dict(self._describe(ds))
            except Exception:  # noqa: BLE001 - only an optimisation: the receiver reads the file instead
                log.exception("describing %s failed", sop)
        try:
            data = event.encoded_dataset(include_meta=True)
            self._receive(data, sop_uid=sop, sop_class_uid=cls, study_uid=str(study) if study else None,
                          series_uid=str(series) if series else None, instance_number=inst_no, calling_ae=calling,
                          **extra)
        except InputError as e:
            return self._fail(0xC000, str(e))
        except (CtbotError, OSError, Exception) as e:  # noqa: BLE001 - disk full, database locked...
            log.exception("storing %s failed", sop)
            return self._fail(0xA700, f"cannot store the instance: {type(e).__name__}: {e}")
        with self._count_lock:
            self.n_stored += 1
        return 0x0000


_UID_IN_TEXT = re.compile(r"\b\d+(?:\.\d+){3,}\b")
_PATH_IN_TEXT = re.compile(r"(?<![\w.])(?:/[^\s'\",;:()]+){2,}")
_PAREN = re.compile(r"\s*\([^()]*\)")


def error_comment(reason: str) -> str:
    """The reason as a C-STORE Error Comment (LO: 64 characters) a scanner's operator can read.

    The reason comes first: UIDs, paths and parenthesised details (hashes) are left out
    (the full sentence is in ctbot's log and audit), and it is cut at a word boundary.

    Examples
    --------
    >>> error_comment("already stored with other content; the first copy is kept "
    ...               "(1.2.826.0.1.3680043.8.498.1: sha256 8007acb1…, received 293a3d05…)")
    'already stored with other content; the first copy is kept'
    >>> error_comment("`StudyInstanceUID` must be a DICOM UID (digits and dots, at most 64 characters), got '../../x'")
    "`StudyInstanceUID` must be a DICOM UID, got '../../x'"
    """
    text = _PAREN.sub("", _PATH_IN_TEXT.sub("", _UID_IN_TEXT.sub("", str(reason))))
    text = re.sub(r"\s+", " ", text).replace(" ;", ";").replace(" ,", ",").strip()
    text = text.encode("ascii", "replace").decode("ascii")
    if len(text) <= 64:
        return text
    cut = text[:63].rsplit(" ", 1)[0].rstrip(",;:")
    return cut + "~"


def send_files(paths, host: str, port: int, *, calling_ae: str = "SCANNER", called_ae: str = "CTBOT",
               timeout_s: float = 30.0, ssl_context=None) -> list[int]:
    """C-STORE DICOM files to an SCP on one association (a simulated scanner); returns the statuses.

    ``ssl_context``: a client context (:func:`ctbot.net.tls.client_context`) for an SCP over TLS.
    Raises :class:`~ctbot.errors.CtbotError` when the association is rejected or aborted.
    """
    from pydicom import dcmread
    from pynetdicom import AE

    ae = AE(ae_title=_check_ae(calling_ae, "`calling_ae`"))
    ae.acse_timeout = ae.dimse_timeout = ae.network_timeout = timeout_s
    datasets = [dcmread(p) for p in paths]
    for uid in sorted({str(ds.SOPClassUID) for ds in datasets}):
        ae.add_requested_context(uid, sorted({str(ds.file_meta.TransferSyntaxUID) for ds in datasets}))
    assoc = ae.associate(host, int(port), ae_title=_check_ae(called_ae, "`called_ae`"),
                         tls_args=None if ssl_context is None else (ssl_context, host))
    if not assoc.is_established:
        raise CtbotError(f"association to {called_ae}@{host}:{port} as {calling_ae} was rejected or failed")
    out = []
    try:
        for ds in datasets:
            st = assoc.send_c_store(ds)
            out.append(int(st.Status) if st else -1)
    finally:
        assoc.release()
    return out
