"""The case store: DICOM files on disk, an index and an append-only audit log in SQLite.

Layout under the store root::

    <root>/ctbot.sqlite3                      index, workflow state, audit log (WAL)
    <root>/cases/<case_id>/<sop_uid>.dcm      one file per received SOP instance

Durability contract (what "acknowledged" means):

- :meth:`CaseStore.put_instance` writes the file to a temporary name and renames it into
  place, commits the index row, its ``image_received`` audit event and its mark in table
  ``unconfirmed`` in one SQLite transaction, then ``fsync`` s the file, its directory and
  SQLite's write-ahead log *at the same time* (each ``fsync`` waits for a flush of the disk:
  one after the other they cost one each), and returns when all three are done. Only after
  that does the DICOM SCP answer *Success*. SQLite runs in WAL mode with
  ``synchronous=FULL`` (a commit is on disk when it returns) but for this one (flushed by
  the WAL's ``fsync``) and the registration results (:meth:`CaseStore.put_registration`).
  A crash at any point before leaves either nothing, an orphan temporary file (removed at
  the next start), a file without an index row (not stored: nothing reads it, and the
  scanner's next copy of the unacknowledged slice replaces it) or — a power loss only —
  an unconfirmed row whose file is incomplete or missing: the next start checks every
  unconfirmed row's file against its SHA-256 and drops those rows (``image_dropped``; the
  slice was never acknowledged, its next copy is stored). Never an acknowledged slice that
  is missing. A row leaves ``unconfirmed`` with the next write after its flushes (or at
  :meth:`CaseStore.close`), so the start checks only the last few.
- The audit log (table ``events``) is append-only: SQLite triggers abort any
  ``UPDATE`` or ``DELETE``; each row carries the SHA-256 of the previous row's hash and
  its own content, so an edit made behind the store's back is found by
  :meth:`CaseStore.verify_audit`.

File names come from network input (SOP Instance UIDs) and are accepted only when they
are valid DICOM UIDs (digits and dots, at most 64 characters); case ids are generated
here and checked against their pattern. :meth:`CaseStore.instance_path` resolves a path
and refuses anything outside the store root.

Examples
--------
>>> import tempfile
>>> store = CaseStore(tempfile.mkdtemp())
>>> case = store.create_case(label="demo")
>>> ev = store.append_event(case["id"], "note", {"text": "hello"}, actor="operator")
>>> [e["kind"] for e in store.events(case["id"])]
['case_created', 'note']
>>> store.verify_audit()
(True, None)
>>> store.close()
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import secrets
import sqlite3
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

from ctbot.errors import CtbotError, InputError, NotFoundError, StateError

__all__ = ["CaseStore", "StoreError", "ConflictError", "UID_RE", "CASE_ID_RE", "check_uid", "check_case_id",
           "fsync_dir"]

log = logging.getLogger(__name__)

UID_RE = re.compile(r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$")
CASE_ID_RE = re.compile(r"^c[0-9]{8}-[0-9]{6}-[0-9a-f]{6}$")
_GENESIS = "0" * 64
SCHEMA_VERSION = 1

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta(key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS cases(
    id TEXT PRIMARY KEY,
    created_at REAL NOT NULL,
    label TEXT NOT NULL DEFAULT '',
    study_uid TEXT,
    phase TEXT NOT NULL,
    version INTEGER NOT NULL DEFAULT 0,
    data TEXT NOT NULL DEFAULT '{}',
    closed INTEGER NOT NULL DEFAULT 0);
CREATE TABLE IF NOT EXISTS instances(
    sop_uid TEXT PRIMARY KEY,
    case_id TEXT NOT NULL REFERENCES cases(id),
    seq INTEGER NOT NULL,
    sop_class_uid TEXT NOT NULL,
    study_uid TEXT, series_uid TEXT, instance_number INTEGER,
    path TEXT NOT NULL, sha256 TEXT NOT NULL, size INTEGER NOT NULL,
    received_at REAL NOT NULL, calling_ae TEXT, role TEXT NOT NULL DEFAULT 'registration');
CREATE INDEX IF NOT EXISTS instances_case ON instances(case_id, seq);
CREATE TABLE IF NOT EXISTS unconfirmed(
    sop_uid TEXT PRIMARY KEY,
    since REAL NOT NULL);
CREATE TABLE IF NOT EXISTS registrations(
    sop_uid TEXT NOT NULL REFERENCES instances(sop_uid),
    case_id TEXT NOT NULL,
    status TEXT NOT NULL,
    result TEXT NOT NULL,
    created_at REAL NOT NULL,
    PRIMARY KEY(sop_uid));
CREATE TABLE IF NOT EXISTS events(
    seq INTEGER PRIMARY KEY AUTOINCREMENT,
    case_id TEXT,
    ts REAL NOT NULL,
    kind TEXT NOT NULL,
    actor TEXT NOT NULL,
    payload TEXT NOT NULL,
    prev_hash TEXT NOT NULL,
    hash TEXT NOT NULL);
CREATE INDEX IF NOT EXISTS events_case ON events(case_id, seq);
CREATE TRIGGER IF NOT EXISTS events_no_update BEFORE UPDATE ON events
    BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
CREATE TRIGGER IF NOT EXISTS events_no_delete BEFORE DELETE ON events
    BEGIN SELECT RAISE(ABORT, 'the audit log is append-only'); END;
"""


class StoreError(CtbotError):
    """The case store cannot do what was asked (disk, database, integrity)."""


def _check_phase(phase: str) -> None:
    from ctbot.workflow.machine import PHASES

    if phase not in PHASES:
        raise InputError(f"unknown phase {phase!r}: the store keeps only {', '.join(PHASES)}")


class ConflictError(StateError):
    """A write conflicts with what is stored (same SOP Instance UID, other content; stale version)."""


def check_uid(uid: Any, what: str = "UID") -> str:
    """Return ``uid`` as a str if it is a valid DICOM UID, else raise :class:`InputError`.

    >>> check_uid("1.2.840.10008.1.1")
    '1.2.840.10008.1.1'
    >>> check_uid("../../etc/passwd")
    Traceback (most recent call last):
    ...
    ctbot.errors.InputError: `UID` must be a DICOM UID (digits and dots, at most 64 characters), got '../../etc/passwd'
    """
    s = str(uid).strip().rstrip("\x00") if uid is not None else ""
    if not s or len(s) > 64 or not UID_RE.match(s):
        raise InputError(f"`{what}` must be a DICOM UID (digits and dots, at most 64 characters), got {str(uid)[:80]!r}")
    return s


def check_case_id(case_id: Any) -> str:
    """Return ``case_id`` if it has the store's pattern (``cYYYYMMDD-HHMMSS-xxxxxx``), else raise."""
    s = str(case_id)
    if not CASE_ID_RE.match(s):
        raise InputError(f"case id must look like 'c20240131-142501-a1b2c3', got {s[:80]!r}")
    return s


def fsync_dir(path: Path) -> None:
    """``fsync`` a directory so that a rename or create inside it survives a power loss."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _finite(obj: Any) -> Any:
    """NaN and infinities become None (JSON has no such numbers); numpy becomes Python."""
    if isinstance(obj, dict):
        return {str(k): _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):
        return _finite(obj.tolist())
    if isinstance(obj, float) and (obj != obj or obj in (float("inf"), float("-inf"))):
        return None
    return obj


def _canonical(obj: Any) -> str:
    return json.dumps(_finite(obj), sort_keys=True, separators=(",", ":"), allow_nan=False, default=_json_default)


def _json_default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.ndarray):
            return o.tolist()
        if isinstance(o, np.generic):
            return o.item()
    except ImportError:  # pragma: no cover
        pass
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def _event_hash(prev_hash: str, seq: int, case_id: str | None, ts: float, kind: str, actor: str, payload: str) -> str:
    h = hashlib.sha256()
    h.update(_canonical([prev_hash, seq, case_id, repr(float(ts)), kind, actor, payload]).encode())
    return h.hexdigest()


class CaseStore:
    """Cases, their DICOM instances, registrations, workflow state and the audit log.

    Thread-safe: writes go through one SQLite connection guarded by a lock (they are
    serialised, which is what SQLite does anyway); reads use connections of their own (a
    small pool), which in WAL mode see the last committed state and never wait for a write
    under way: the DICOM SCP's routing and duplicate check do not wait for the registration
    worker's commits.

    Parameters
    ----------
    root : path
        Store directory (created if missing).
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "cases").mkdir(exist_ok=True)
        self.db_path = self.root / "ctbot.sqlite3"
        self._lock = threading.RLock()
        self._readers: list[sqlite3.Connection] = []  # idle read connections (see _read)
        self._all_readers: list[sqlite3.Connection] = []
        self._readers_lock = threading.Lock()
        self._closed = False
        self._heads: dict[str, dict] = {}  # case id -> its phase, closed, study UID, version (see case_head)
        self._after_commit: list = []  # what _tx applies once its transaction has committed
        self._confirmed: list[str] = []  # instances flushed whose rows are still listed as unconfirmed
        self._confirmed_lock = threading.Lock()
        self._fsync_pool: ThreadPoolExecutor | None = None
        self._db = sqlite3.connect(self.db_path, check_same_thread=False, isolation_level=None, timeout=30.0)
        self._db.row_factory = sqlite3.Row
        mode = self._db.execute("PRAGMA journal_mode=WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            raise StoreError(f"{self.db_path}: cannot switch SQLite to WAL mode (got {mode!r})")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)
        row = self._db.execute("SELECT value FROM meta WHERE key='schema'").fetchone()
        if row is None:
            self._db.execute("INSERT INTO meta(key, value) VALUES('schema', ?)", (str(SCHEMA_VERSION),))
        elif int(row[0]) != SCHEMA_VERSION:
            raise StoreError(f"{self.db_path}: schema version {row[0]}, this ctbot reads {SCHEMA_VERSION}")
        self._clean_temporaries()
        self._reconcile_unconfirmed()

    # ------------------------------------------------------------------ plumbing

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            with self._confirmed_lock:
                confirmed, self._confirmed = self._confirmed, []
            if confirmed:  # a clean stop leaves nothing for the next start to check
                try:
                    with self._tx() as db:
                        db.executemany("DELETE FROM unconfirmed WHERE sop_uid=?", [(u,) for u in confirmed])
                except sqlite3.Error:  # pragma: no cover - checked (and kept) at the next start instead
                    log.warning("cannot confirm %d stored instance(s) at close", len(confirmed), exc_info=True)
            self._closed = True
            self._db.close()
            with self._readers_lock:
                readers, self._all_readers, self._readers = self._all_readers, [], []
            for r in readers:
                r.close()
            pool, self._fsync_pool = self._fsync_pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    def _dir_syncer(self) -> ThreadPoolExecutor:
        """The threads that fsync a case directory and the index's WAL while the caller fsyncs
        the file written in it."""
        pool = self._fsync_pool
        if pool is not None:  # without the lock: a writer committing meanwhile is not waited for
            return pool
        with self._lock:
            if self._fsync_pool is None:
                self._fsync_pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="store-fsync")
            return self._fsync_pool

    def _flush_file(self, path: Path) -> None:
        """``fsync`` a stored file and its directory (at the same time)."""
        dir_synced = self._dir_syncer().submit(fsync_dir, path.parent)
        try:
            fd = os.open(path, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        finally:
            dir_synced.result()

    def _fsync_wal(self) -> None:
        """Flush the index's write-ahead log (what a ``synchronous=FULL`` commit flushes): every
        transaction committed before, with or without a flush, is then on disk."""
        fd = os.open(f"{self.db_path}-wal", os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _reconcile_unconfirmed(self) -> None:
        """At start: check the files of the instances whose flush was not known to be complete
        (the last ones stored before the previous run ended, see :meth:`put_instance`).

        A file that is there and hashes to its row's SHA-256 is stored (its row is confirmed).
        One that is missing or incomplete can only be left by a power loss before its flush
        returned, so the slice was never acknowledged: its row is removed (logged
        ``image_dropped``, with the reason) and the file too; the scanner's next copy of it is
        stored as new. A row with a registration is never removed (its flush had returned).
        """
        rows = self._db.execute(
            "SELECT u.sop_uid AS sop_uid, i.case_id AS case_id, i.path AS path, i.sha256 AS sha256, "
            "(SELECT COUNT(*) FROM registrations r WHERE r.sop_uid=u.sop_uid) AS n_reg "
            "FROM unconfirmed u LEFT JOIN instances i ON i.sop_uid=u.sop_uid").fetchall()
        if not rows:
            return
        dropped = []
        for r in rows:
            if r["path"] is None:
                continue  # no row (it was never committed): nothing to check
            p = (self.root / r["path"]).resolve()
            try:
                h = hashlib.sha256()
                with open(p, "rb") as f:
                    for chunk in iter(lambda: f.read(1 << 20), b""):
                        h.update(chunk)
                ok = h.hexdigest() == r["sha256"]
                why = None if ok else "its file is incomplete (a crash before its flush returned)"
            except FileNotFoundError:
                ok, why = False, "its file is missing (a crash before its flush returned)"
            if not ok and r["n_reg"]:
                log.error("stored instance %s does not match its index row (%s) but has a registration: kept",
                          r["sop_uid"], why)
                continue
            if not ok and p.is_relative_to(self.root / "cases"):
                dropped.append((r, why, p))
        with self._tx() as db:
            for r, why, p in dropped:
                db.execute("DELETE FROM instances WHERE sop_uid=?", (r["sop_uid"],))
                self._append_event_tx(db, r["case_id"], "image_dropped",
                                      {"sop_instance_uid": r["sop_uid"], "sha256": r["sha256"],
                                       "reason": f"{why}: it had not been acknowledged; the scanner's next copy "
                                                 f"is stored"}, "system")
            db.execute("DELETE FROM unconfirmed")
        for r, why, p in dropped:
            log.warning("instance %s dropped from the index: %s; it was never acknowledged", r["sop_uid"], why)
            try:
                p.unlink()
            except FileNotFoundError:
                pass
        if dropped:
            fsync_dir(self.root / "cases")

    def __enter__(self) -> "CaseStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _read(self, sql: str, args=()) -> list[sqlite3.Row]:
        """Run one SELECT on a read connection of the pool and return all its rows.

        A read connection in WAL mode reads the last committed state without waiting for a
        write transaction under way (the writer keeps the lock across its commit). Every
        write commits before its method returns, so a read made after it, in any thread,
        sees it. All rows are fetched and the cursor closed: a statement left open would keep
        its read snapshot, and later reads on that connection would see the past.
        """
        with self._readers_lock:
            if self._closed:
                raise sqlite3.ProgrammingError("Cannot operate on a closed database.")
            db = self._readers.pop() if self._readers else None
        if db is None:
            db = sqlite3.connect(self.db_path, check_same_thread=False, isolation_level=None, timeout=30.0)
            db.row_factory = sqlite3.Row
            db.execute("PRAGMA query_only=ON")
            with self._readers_lock:
                self._all_readers.append(db)
        try:
            cur = db.execute(sql, args)
            try:
                return cur.fetchall()
            finally:
                cur.close()
        finally:
            with self._readers_lock:
                if self._closed:
                    db.close()
                else:
                    self._readers.append(db)

    @contextmanager
    def _tx(self, *, flush: bool = True) -> Iterator[sqlite3.Connection]:
        """One write transaction (BEGIN IMMEDIATE ... COMMIT), serialised by the lock.

        ``flush=False``: the commit does not wait for the disk (``synchronous=NORMAL`` for it:
        the WAL is written, not ``fsync`` ed). It survives a crash of the process at once (the
        data is the kernel's) and a power loss once any later commit flushes the WAL, which
        flushes everything written before it; only what can be computed again may be written
        so (see :meth:`put_registration`).
        """
        with self._lock:
            if not flush:
                self._db.execute("PRAGMA synchronous=NORMAL")
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._after_commit = []
                try:
                    yield self._db
                except BaseException:
                    self._db.execute("ROLLBACK")
                    self._after_commit = []
                    raise
                else:
                    self._db.execute("COMMIT")
                    done, self._after_commit = self._after_commit, []
                    for fn in done:  # still under the lock: no other write in between
                        fn()
            finally:
                if not flush:
                    self._db.execute("PRAGMA synchronous=FULL")

    def _clean_temporaries(self) -> None:
        for p in (self.root / "cases").glob("*/.tmp-*"):
            log.warning("removing an unfinished write left by a crash: %s", p)
            try:
                p.unlink()
            except OSError as e:  # pragma: no cover
                log.error("cannot remove %s: %s", p, e)

    def _append_event_tx(self, db: sqlite3.Connection, case_id: str | None, kind: str, payload: Any,
                         actor: str) -> dict:
        if not isinstance(kind, str) or not re.match(r"^[a-z][a-z0-9_]{0,63}$", kind):
            raise InputError(f"event kind must be a lower-case identifier, got {kind!r}")
        body = _canonical(payload if payload is not None else {})
        last = db.execute("SELECT seq, hash FROM events ORDER BY seq DESC LIMIT 1").fetchone()
        seq = (last["seq"] + 1) if last else 1
        prev = last["hash"] if last else _GENESIS
        ts = time.time()
        h = _event_hash(prev, seq, case_id, ts, kind, str(actor), body)
        db.execute("INSERT INTO events(seq, case_id, ts, kind, actor, payload, prev_hash, hash) VALUES(?,?,?,?,?,?,?,?)",
                   (seq, case_id, ts, kind, str(actor), body, prev, h))
        return {"seq": seq, "case_id": case_id, "ts": ts, "kind": kind, "actor": str(actor),
                "payload": json.loads(body), "hash": h}

    # ------------------------------------------------------------------ cases

    def create_case(self, label: str = "", phase: str = "setup", actor: str = "system") -> dict:
        """Create a case in ``phase`` and log ``case_created``; returns the case row."""
        _check_phase(phase)
        label = str(label)[:200]
        now = time.time()
        cid = "c" + time.strftime("%Y%m%d-%H%M%S", time.gmtime(now)) + "-" + secrets.token_hex(3)
        with self._tx() as db:
            db.execute("INSERT INTO cases(id, created_at, label, phase, version, data) VALUES(?,?,?,?,0,'{}')",
                       (cid, now, label, phase))
            self._append_event_tx(db, cid, "case_created", {"label": label, "phase": phase}, actor)
            self._head_tx(db, cid)
        (self.root / "cases" / cid).mkdir(exist_ok=True)
        fsync_dir(self.root / "cases")
        return self.case(cid)

    def _head_tx(self, db: sqlite3.Connection, case_id: str) -> None:
        """Read the case's head in the write transaction; it replaces the one in memory once the
        transaction has committed (under the lock, before the writer returns)."""
        row = db.execute("SELECT id, phase, closed, study_uid, version FROM cases WHERE id=?", (case_id,)).fetchone()
        head = {"id": row["id"], "phase": row["phase"], "closed": bool(row["closed"]), "study_uid": row["study_uid"],
                "version": row["version"]}
        self._after_commit.append(lambda: self._heads.__setitem__(case_id, head))

    def case_head(self, case_id: str) -> dict:
        """The case's ``id``, ``phase``, ``closed``, ``study_uid`` and ``version``, from memory.

        Exactly what the store holds: the copy in memory is replaced in the same critical
        section as the commit that changes it (every change of a case goes through this
        object: one :class:`CaseStore` writes a store directory, ``ctbot serve``'s), and read
        from the index under the writer's lock the first time. What the
        DICOM SCP routes a slice with (a registration or a control scan: the phase decides),
        without a query per slice.

        Parameters
        ----------
        case_id : str

        Examples
        --------
        >>> import tempfile
        >>> store = CaseStore(tempfile.mkdtemp())
        >>> c = store.create_case()
        >>> store.case_head(c["id"])["phase"]
        'setup'
        >>> _ = store.update_case(c["id"], expected_version=None, phase="registration_scan")
        >>> store.case_head(c["id"])["phase"], store.case_head(c["id"])["version"]
        ('registration_scan', 1)
        >>> store.close()
        """
        head = self._heads.get(case_id)
        if head is None:
            check_case_id(case_id)
            with self._lock:
                head = self._heads.get(case_id)
                if head is None:
                    if self._closed:
                        raise sqlite3.ProgrammingError("Cannot operate on a closed database.")
                    row = self._db.execute("SELECT id, phase, closed, study_uid, version FROM cases WHERE id=?",
                                           (case_id,)).fetchone()
                    if row is None:
                        raise NotFoundError(f"no case {case_id!r} in the store")
                    head = {"id": row["id"], "phase": row["phase"], "closed": bool(row["closed"]),
                            "study_uid": row["study_uid"], "version": row["version"]}
                    self._heads[case_id] = head
        return dict(head)

    def case(self, case_id: str) -> dict:
        """The case row as a dict (``data`` decoded); :class:`InputError` if unknown."""
        check_case_id(case_id)
        rows = self._read("SELECT * FROM cases WHERE id=?", (case_id,))
        row = rows[0] if rows else None
        if row is None:
            raise NotFoundError(f"no case {case_id!r} in the store")
        d = dict(row)
        d["data"] = json.loads(d["data"])
        d["closed"] = bool(d["closed"])
        return d

    def cases(self) -> list[dict]:
        """All cases, newest first, with their instance counts."""
        rows = self._read("SELECT c.*, (SELECT COUNT(*) FROM instances i WHERE i.case_id=c.id) AS n_instances "
                          "FROM cases c ORDER BY c.created_at DESC")
        out = []
        for r in rows:
            d = dict(r)
            d["data"] = json.loads(d["data"])
            d["closed"] = bool(d["closed"])
            out.append(d)
        return out

    def update_case(self, case_id: str, *, expected_version: int | None, phase: str | None = None,
                    data: dict | None = None, study_uid: str | None = None, closed: bool | None = None,
                    event: tuple[str, Any, str] | None = None) -> tuple[dict, dict | None]:
        """Change a case's phase/data and log ``event = (kind, payload, actor)``, atomically.

        ``expected_version`` (optimistic concurrency) must equal the stored version, or
        :class:`ConflictError`; ``None`` skips the check. Returns ``(case, event_row)``.
        """
        check_case_id(case_id)
        with self._tx() as db:
            ev = self._update_case_tx(db, case_id, expected_version=expected_version, phase=phase, data=data,
                                      study_uid=study_uid, closed=closed, event=event)
        return self.case(case_id), ev

    def _update_case_tx(self, db, case_id, *, expected_version, phase=None, data=None, study_uid=None,
                        closed=None, event=None):
        row = db.execute("SELECT version, data FROM cases WHERE id=?", (case_id,)).fetchone()
        if row is None:
            raise NotFoundError(f"no case {case_id!r} in the store")
        if expected_version is not None and int(expected_version) != row["version"]:
            raise ConflictError(f"case {case_id} changed meanwhile (version {row['version']}, "
                                f"the request was made at version {expected_version}); reload and retry")
        sets, vals = ["version=version+1"], []
        if phase is not None:
            _check_phase(phase)
            sets.append("phase=?")
            vals.append(phase)
        if data is not None:
            merged = json.loads(row["data"])
            merged.update(data)
            sets.append("data=?")
            vals.append(_canonical(merged))
        if study_uid is not None:
            sets.append("study_uid=?")
            vals.append(study_uid)
        if closed is not None:
            sets.append("closed=?")
            vals.append(int(bool(closed)))
        db.execute(f"UPDATE cases SET {', '.join(sets)} WHERE id=?", (*vals, case_id))
        self._head_tx(db, case_id)
        return self._append_event_tx(db, case_id, *event) if event else None

    # ------------------------------------------------------------------ instances

    def case_dir(self, case_id: str) -> Path:
        return self.root / "cases" / check_case_id(case_id)

    def put_instance(self, case_id: str, data: bytes, *, sop_uid: str, sop_class_uid: str,
                     study_uid: str | None = None, series_uid: str | None = None,
                     instance_number: int | None = None, calling_ae: str | None = None,
                     role: str = "registration", same_content=None) -> tuple[dict, bool]:
        """Store one DICOM instance durably; return ``(instance_row, is_new)``.

        ``data`` is the whole file (preamble, file meta, data set). Returns only once
        the file, its directory entry, the index row and the ``image_received`` audit
        event are on disk. The same SOP Instance UID with the same bytes is accepted
        again (``is_new`` False, logged as ``image_duplicate``); with different bytes it
        is refused (:class:`ConflictError`), the first copy is kept — unless
        ``same_content(data, stored_path)`` says it is the same image (a lossless re-send in
        another transfer syntax: :func:`ctbot.imaging.dicom.same_image`). ``role`` is
        ``"registration"`` or ``"control"`` (what the slice is for, decided on arrival).
        """
        if role not in ("registration", "control"):
            raise InputError(f"`role` must be 'registration' or 'control', got {role!r}")
        sop_uid = check_uid(sop_uid, "SOPInstanceUID")
        sop_class_uid = check_uid(sop_class_uid, "SOPClassUID")
        study_uid = check_uid(study_uid, "StudyInstanceUID") if study_uid else None
        series_uid = check_uid(series_uid, "SeriesInstanceUID") if series_uid else None
        if not isinstance(data, (bytes, bytearray, memoryview)) or len(data) < 132:
            raise InputError(f"instance {sop_uid}: expected the bytes of a DICOM file, got {type(data).__name__} "
                             f"of {len(data) if hasattr(data, '__len__') else '?'} bytes")
        if not isinstance(data, bytes):
            data = bytes(data)  # hashed in another thread while it is written: not to change meanwhile
        # the SHA-256 in the fsync pool (hashlib lets go of the interpreter lock) while this thread
        # checks for a stored copy and writes the file
        hashed = self._dir_syncer().submit(_sha256_hex, data)
        existing = self.instance(sop_uid, missing_ok=True)
        if existing is not None:
            digest = hashed.result()
            # the stored copy is acknowledged again: flushed first (its row is visible before its own
            # flushes return, and they may have failed); the event's commit flushes the index
            self._flush_file(self.instance_path(sop_uid))
            if existing["sha256"] == digest:
                self.append_event(existing["case_id"], "image_duplicate",
                                  {"sop_instance_uid": sop_uid, "sha256": digest, "calling_ae": calling_ae}, "scp")
                return existing, False
            if same_content is not None and same_content(data, self.instance_path(sop_uid)):
                self.append_event(existing["case_id"], "image_duplicate",
                                  {"sop_instance_uid": sop_uid, "sha256": digest, "stored_sha256": existing["sha256"],
                                   "calling_ae": calling_ae, "note": "the same image in another transfer syntax"},
                                  "scp")
                return existing, False
            self.append_event(existing["case_id"], "image_conflict",
                              {"sop_instance_uid": sop_uid, "sha256": digest, "stored_sha256": existing["sha256"],
                               "calling_ae": calling_ae}, "scp")
            raise ConflictError(f"already stored with other content; the first copy is kept "
                                f"({sop_uid}: sha256 {existing['sha256'][:12]}…, received {digest[:12]}…)")
        cdir = self.case_dir(case_id)
        cdir.mkdir(parents=True, exist_ok=True)
        final = cdir / f"{sop_uid}.dcm"
        tmp = cdir / f".tmp-{sop_uid}-{secrets.token_hex(4)}"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o640)
        try:
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            # One durable step (see "Durability contract"): renamed into place and indexed (the
            # row listed as unconfirmed) before anything is flushed, then the file, its directory
            # and the index's WAL flushed at the same time: one wait for the disk, not two in a
            # row. Until the three return, a power loss may leave a row whose file is
            # incomplete or missing; the slice was not acknowledged then, and the check at the
            # next start (_reconcile_unconfirmed) drops such a row, so the scanner's next copy
            # is stored.
            os.replace(tmp, final)
            digest = hashed.result()
            rel = final.relative_to(self.root).as_posix()
            now = time.time()
            with self._confirmed_lock:
                confirmed, self._confirmed = self._confirmed, []
            try:
                with self._tx(flush=False) as db:
                    if confirmed:  # flushed since: no longer checked at a start
                        db.executemany("DELETE FROM unconfirmed WHERE sop_uid=?", [(u,) for u in confirmed])
                    seq = db.execute("SELECT COALESCE(MAX(seq), 0) + 1 FROM instances WHERE case_id=?",
                                     (case_id,)).fetchone()[0]
                    db.execute("INSERT INTO instances(sop_uid, case_id, seq, sop_class_uid, study_uid, series_uid, "
                               "instance_number, path, sha256, size, received_at, calling_ae, role) "
                               "VALUES(?,?,?,?,?,?,?,?,?,?,?,?,?)",
                               (sop_uid, case_id, seq, sop_class_uid, study_uid, series_uid, instance_number, rel,
                                digest, len(data), now, calling_ae, role))
                    db.execute("INSERT OR REPLACE INTO unconfirmed(sop_uid, since) VALUES(?,?)", (sop_uid, now))
                    self._append_event_tx(db, case_id, "image_received",
                                          {"sop_instance_uid": sop_uid, "sop_class_uid": sop_class_uid,
                                           "series_instance_uid": series_uid, "instance_number": instance_number,
                                           "sha256": digest, "size": len(data), "calling_ae": calling_ae,
                                           "role": role}, "scp")
            except BaseException as e:
                with self._confirmed_lock:
                    self._confirmed[:0] = confirmed  # still to delete, with the next row
                if isinstance(e, sqlite3.IntegrityError):
                    raise ConflictError(f"SOP instance {sop_uid}: {e}") from None
                raise
            syncer = self._dir_syncer()
            flushed = [syncer.submit(fsync_dir, cdir), syncer.submit(self._fsync_wal)]
            try:
                os.fsync(fd)
            finally:
                for f in flushed:
                    f.result()  # raises what the flush raised: the slice is not acknowledged
        finally:
            os.close(fd)
        with self._confirmed_lock:
            self._confirmed.append(sop_uid)
        if not (instance_number is None or type(instance_number) is int) or not (
                calling_ae is None or isinstance(calling_ae, str)):
            return self.instance(sop_uid), True  # as SQLite's column affinity stored it
        # the row as written (what instance() would read back, in the table's column order)
        return {"sop_uid": sop_uid, "case_id": case_id, "seq": seq, "sop_class_uid": sop_class_uid,
                "study_uid": study_uid, "series_uid": series_uid, "instance_number": instance_number, "path": rel,
                "sha256": digest, "size": len(data), "received_at": now, "calling_ae": calling_ae, "role": role}, True

    def instance(self, sop_uid: str, *, missing_ok: bool = False) -> dict | None:
        sop_uid = check_uid(sop_uid, "SOPInstanceUID")
        rows = self._read("SELECT * FROM instances WHERE sop_uid=?", (sop_uid,))
        row = rows[0] if rows else None
        if row is None:
            if missing_ok:
                return None
            raise NotFoundError(f"no instance {sop_uid} in the store")
        return dict(row)

    def instances(self, case_id: str) -> list[dict]:
        """Instances of a case in arrival order, each with its registration status (or None) and
        ``reg_provisional`` (its result is provisional: stored before the spot re-measurement)."""
        check_case_id(case_id)
        rows = self._read(
            "SELECT i.*, r.status AS reg_status, json_extract(r.result, '$.provisional') AS reg_provisional "
            "FROM instances i LEFT JOIN registrations r "
            "ON r.sop_uid=i.sop_uid WHERE i.case_id=? ORDER BY i.seq", (case_id,))
        out = [dict(r) for r in rows]
        for r in out:  # a result stored before the re-measurement (``"provisional": true``)
            r["reg_provisional"] = bool(r["reg_provisional"])
        return out

    def instance_path(self, sop_uid: str) -> Path:
        """Absolute path of an instance's file, guaranteed inside the store root."""
        inst = self.instance(sop_uid)
        p = (self.root / inst["path"]).resolve()
        if not p.is_relative_to(self.root / "cases"):
            raise InputError(f"instance {sop_uid}: stored path {inst['path']!r} lies outside the case store")
        return p

    def unregistered(self) -> list[dict]:
        """Instances with no registration row yet (to be registered after a restart)."""
        rows = self._read("SELECT i.* FROM instances i LEFT JOIN registrations r ON r.sop_uid=i.sop_uid "
                          "WHERE r.sop_uid IS NULL ORDER BY i.received_at, i.seq")
        return [dict(r) for r in rows]

    # ------------------------------------------------------------------ registrations

    def put_registration(self, sop_uid: str, result: dict, *, summary: dict | None = None,
                         case_update: dict | None = None) -> dict:
        """Store the registration result of an instance and log ``registration``, atomically.

        ``case_update`` (keyword arguments of :meth:`update_case`, ``expected_version``
        required) is applied in the same transaction, so that a crash can never leave a
        slice registered but its consequence for the workflow unapplied.

        The commit does not wait for the disk flush (the DICOM SCP's acknowledgements, which
        wait for theirs, no longer wait behind it): it survives a crash of the process at once
        and a power loss with the next commit that flushes (the next slice stored, any
        operator action — so nothing the operator did on a result can outlive it). A result
        lost in a power loss before that is computed again at the next start, with its
        consequence: the slice is then stored without a result (:meth:`unregistered`) or with
        its provisional one, and is registered (re-measured) again.
        """
        inst = self.instance(sop_uid)
        status = str(result.get("status"))
        body = _canonical(result)
        with self._tx(flush=False) as db:
            db.execute("INSERT OR REPLACE INTO registrations(sop_uid, case_id, status, result, created_at) "
                       "VALUES(?,?,?,?,?)", (inst["sop_uid"], inst["case_id"], status, body, time.time()))
            ev = self._append_event_tx(db, inst["case_id"], "registration",
                                       summary if summary is not None else
                                       {"sop_instance_uid": inst["sop_uid"], "status": status}, "registration")
            if case_update is not None:
                self._update_case_tx(db, inst["case_id"], **case_update)
        return ev

    def registration(self, sop_uid: str) -> dict | None:
        sop_uid = check_uid(sop_uid, "SOPInstanceUID")
        rows = self._read("SELECT result FROM registrations WHERE sop_uid=?", (sop_uid,))
        return json.loads(rows[0][0]) if rows else None

    def registrations(self, case_id: str) -> dict[str, str]:
        """``{sop_uid: status}`` of a case's registered instances."""
        check_case_id(case_id)
        rows = self._read("SELECT sop_uid, status FROM registrations WHERE case_id=?", (case_id,))
        return {r[0]: r[1] for r in rows}

    # ------------------------------------------------------------------ audit log

    def append_event(self, case_id: str | None, kind: str, payload: Any = None, actor: str = "system") -> dict:
        """Append one event to the audit log (durable when this returns)."""
        if case_id is not None:
            check_case_id(case_id)
        with self._tx() as db:
            return self._append_event_tx(db, case_id, kind, payload, actor)

    def events(self, case_id: str | None = None, *, after: int = 0, limit: int | None = None) -> list[dict]:
        """Audit events (of one case, or all), in order, with ``seq`` > ``after``."""
        q, args = "SELECT * FROM events WHERE seq > ?", [int(after)]
        if case_id is not None:
            check_case_id(case_id)
            q += " AND case_id=?"
            args.append(case_id)
        q += " ORDER BY seq"
        if limit is not None:
            q += " LIMIT ?"
            args.append(int(limit))
        rows = self._read(q, args)
        out = []
        for r in rows:
            d = dict(r)
            d["payload"] = json.loads(d["payload"])
            out.append(d)
        return out

    def verify_audit(self) -> tuple[bool, str | None]:
        """Check the hash chain of the whole audit log: ``(True, None)`` or ``(False, reason)``."""
        prev = _GENESIS
        rows = self._read("SELECT * FROM events ORDER BY seq")
        expected_seq = None
        for r in rows:
            if expected_seq is not None and r["seq"] != expected_seq:
                return False, f"event {expected_seq} is missing (next is {r['seq']})"
            if r["prev_hash"] != prev:
                return False, f"event {r['seq']}: previous-hash link broken"
            h = _event_hash(prev, r["seq"], r["case_id"], r["ts"], r["kind"], r["actor"], r["payload"])
            if h != r["hash"]:
                return False, f"event {r['seq']} ({r['kind']}): content does not match its hash"
            prev = r["hash"]
            expected_seq = r["seq"] + 1
        return True, None

    def export_case(self, case_id: str) -> dict:
        """Everything about a case as one JSON-able dict: case, instances, registrations, audit events."""
        case = self.case(case_id)
        insts = self.instances(case_id)
        regs = {i["sop_uid"]: self.registration(i["sop_uid"]) for i in insts if i.get("reg_status")}
        ok, reason = self.verify_audit()
        return {"format": "ctbot-case-export", "version": 1, "exported_at": time.time(), "case": case,
                "instances": insts, "registrations": regs, "events": self.events(case_id),
                "audit_chain": {"ok": ok, "reason": reason}}
