"""The case store: durable instances, append-only hash-chained audit log, path safety, validation."""

import json
import sqlite3

import pytest

from ctbot.errors import InputError
from ctbot.workflow.store import CaseStore, ConflictError, check_case_id, check_uid

CT = "1.2.840.10008.5.1.4.1.1.2"


def _bytes(tag: int) -> bytes:
    return b"\0" * 128 + b"DICM" + bytes([tag]) * 200


@pytest.fixture
def store(tmp_path):
    s = CaseStore(tmp_path / "store")
    yield s
    s.close()


def test_instance_is_stored_indexed_and_audited(store):
    case = store.create_case("c1")
    inst, new = store.put_instance(case["id"], _bytes(1), sop_uid="1.2.3.4", sop_class_uid=CT, series_uid="1.2.3",
                                   instance_number=7, calling_ae="SCANNER")
    assert new
    p = store.instance_path("1.2.3.4")
    assert p.read_bytes() == _bytes(1)
    assert p.parent == store.root / "cases" / case["id"]
    ev = store.events(case["id"])[-1]
    assert ev["kind"] == "image_received"
    assert ev["payload"]["sop_instance_uid"] == "1.2.3.4"
    import hashlib
    assert ev["payload"]["sha256"] == hashlib.sha256(_bytes(1)).hexdigest() == inst["sha256"]
    assert [i["sop_uid"] for i in store.instances(case["id"])] == ["1.2.3.4"]
    assert not list(p.parent.glob(".tmp-*"))


def test_duplicate_same_bytes_is_idempotent_other_bytes_refused(store):
    case = store.create_case()
    store.put_instance(case["id"], _bytes(1), sop_uid="1.2.3.4", sop_class_uid=CT)
    _, new = store.put_instance(case["id"], _bytes(1), sop_uid="1.2.3.4", sop_class_uid=CT)
    assert not new
    with pytest.raises(ConflictError, match="already stored with other content"):
        store.put_instance(case["id"], _bytes(2), sop_uid="1.2.3.4", sop_class_uid=CT)
    assert store.instance_path("1.2.3.4").read_bytes() == _bytes(1)
    kinds = [e["kind"] for e in store.events(case["id"])]
    assert kinds.count("image_received") == 1 and "image_duplicate" in kinds and "image_conflict" in kinds


@pytest.mark.parametrize("bad", ["../../etc/passwd", "1.2.03", "1..2", "", "1.2.3/4", "a.b", "1" * 65])
def test_uids_from_the_network_are_validated(store, bad):
    case = store.create_case()
    with pytest.raises(InputError, match="must be a DICOM UID"):
        store.put_instance(case["id"], _bytes(1), sop_uid=bad, sop_class_uid=CT)
    assert not any((store.root / "cases" / case["id"]).iterdir())
    with pytest.raises(InputError, match="DICOM UID"):
        check_uid(bad)


def test_case_ids_are_checked():
    with pytest.raises(InputError, match="case id must look like"):
        check_case_id("../x")


def test_audit_log_is_append_only_and_tamper_evident(store):
    case = store.create_case()
    for i in range(5):
        store.append_event(case["id"], "note", {"i": i}, "operator")
    assert store.verify_audit() == (True, None)
    db = sqlite3.connect(store.db_path)
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        db.execute("UPDATE events SET payload='{}' WHERE seq=3")
    with pytest.raises(sqlite3.DatabaseError, match="append-only"):
        db.execute("DELETE FROM events WHERE seq=3")
    # someone drops the triggers and edits a row behind the store's back: the chain says so
    db.execute("DROP TRIGGER events_no_update")
    db.execute("UPDATE events SET payload=? WHERE seq=3", (json.dumps({"i": 99}),))
    db.commit()
    db.close()
    ok, why = store.verify_audit()
    assert not ok and "event 3" in why


def test_state_survives_reopening(tmp_path):
    s = CaseStore(tmp_path / "st")
    case = s.create_case("x")
    s.update_case(case["id"], expected_version=case["version"], phase="planning", data={"a": 1},
                  event=("transition", {"to": "planning"}, "t"))
    s.put_instance(case["id"], _bytes(3), sop_uid="1.5", sop_class_uid=CT)
    s.close()
    s2 = CaseStore(tmp_path / "st")
    c2 = s2.case(case["id"])
    assert c2["phase"] == "planning" and c2["data"] == {"a": 1} and c2["version"] == 1
    assert s2.unregistered()[0]["sop_uid"] == "1.5"
    assert s2.verify_audit() == (True, None)
    assert s2._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert s2._db.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    s2.close()


def test_stale_version_is_refused(store):
    case = store.create_case()
    store.update_case(case["id"], expected_version=0, data={"k": 1})
    with pytest.raises(ConflictError, match="changed meanwhile"):
        store.update_case(case["id"], expected_version=0, data={"k": 2})
    assert store.case(case["id"])["data"]["k"] == 1


def test_registration_and_case_update_are_one_transaction(store):
    case = store.create_case()
    store.put_instance(case["id"], _bytes(1), sop_uid="1.9", sop_class_uid=CT)
    with pytest.raises(ConflictError):
        store.put_registration("1.9", {"status": "ok"}, case_update=dict(expected_version=42, phase="planning"))
    assert store.registration("1.9") is None  # rolled back with the case update
    assert store.case(case["id"])["phase"] == "setup"
    store.put_registration("1.9", {"status": "ok"}, case_update=dict(expected_version=0, phase="planning"))
    assert store.registration("1.9") == {"status": "ok"} and store.case(case["id"])["phase"] == "planning"


def test_export_case_is_json(store):
    case = store.create_case()
    store.put_instance(case["id"], _bytes(1), sop_uid="1.9", sop_class_uid=CT)
    store.put_registration("1.9", {"status": "failed", "reason": "no rods"})
    ex = json.loads(json.dumps(store.export_case(case["id"])))
    assert ex["case"]["id"] == case["id"] and ex["registrations"]["1.9"]["reason"] == "no rods"
    assert [e["kind"] for e in ex["events"]] == ["case_created", "image_received", "registration"]
    assert ex["audit_chain"]["ok"]


def test_orphan_temporaries_are_removed_at_start(tmp_path):
    s = CaseStore(tmp_path / "st")
    case = s.create_case()
    orphan = s.root / "cases" / case["id"] / ".tmp-1.2-abcd"
    orphan.write_bytes(b"partial")
    s.close()
    CaseStore(tmp_path / "st").close()
    assert not orphan.exists()


def test_a_file_without_an_index_row_is_not_stored_and_the_next_copy_replaces_it(store):
    # a crash after the rename, before the commit, leaves the name (maybe with part of the bytes)
    case = store.create_case()
    left = store.root / "cases" / case["id"] / "1.2.3.4.dcm"
    left.write_bytes(_bytes(9)[:150])
    assert store.instance("1.2.3.4", missing_ok=True) is None and store.unregistered() == []
    inst, new = store.put_instance(case["id"], _bytes(1), sop_uid="1.2.3.4", sop_class_uid=CT)
    assert new and store.instance_path("1.2.3.4").read_bytes() == _bytes(1)
    import hashlib
    assert inst["sha256"] == hashlib.sha256(_bytes(1)).hexdigest()


def test_put_instance_returns_only_once_file_directory_and_index_are_flushed(store, monkeypatch):
    """One durable step: the row is committed (listed as unconfirmed) before the file, its
    directory and the index's WAL are flushed, all three at once; put_instance (and so the
    SCP's acknowledgement) returns only after all three. Once flushed, the row leaves the
    unconfirmed list with the next write."""
    import os

    import ctbot.workflow.store as store_mod

    case = store.create_case()
    cdir = store.root / "cases" / case["id"]
    final = cdir / "1.2.3.4.dcm"
    seen = []

    def state(uid="1.2.3.4"):  # what a crash now would leave: the committed rows, read by another connection
        db = sqlite3.connect(store.db_path)
        try:
            return (db.execute("SELECT COUNT(*) FROM instances WHERE sop_uid=?", (uid,)).fetchone()[0],
                    db.execute("SELECT COUNT(*) FROM unconfirmed WHERE sop_uid=?", (uid,)).fetchone()[0])
        finally:
            db.close()

    real_fsync, real_dir = os.fsync, store_mod.fsync_dir

    def fsync(fd):
        target = os.readlink(f"/proc/self/fd/{fd}")
        if target == str(final):
            assert final.read_bytes() == _bytes(1)  # in place and complete before it is flushed
            seen.append(("file", state()))
        elif target == f"{store.db_path}-wal":
            seen.append(("wal", state()))
        real_fsync(fd)

    def fsync_dir(path):
        if path == cdir:
            seen.append(("dir", state()))
        real_dir(path)

    monkeypatch.setattr(store_mod.os, "fsync", fsync)
    monkeypatch.setattr(store_mod, "fsync_dir", fsync_dir)
    store.put_instance(case["id"], _bytes(1), sop_uid="1.2.3.4", sop_class_uid=CT)
    # each flush after the row (and its unconfirmed mark) was committed; none after put_instance returned
    assert sorted(seen) == [("dir", (1, 1)), ("file", (1, 1)), ("wal", (1, 1))]
    assert state() == (1, 1)
    store.put_instance(case["id"], _bytes(2), sop_uid="1.2.3.5", sop_class_uid=CT)
    assert state() == (1, 0) and state("1.2.3.5") == (1, 1)  # flushed: confirmed with the next row
    monkeypatch.undo()
    store.close()
    with sqlite3.connect(store.db_path) as db:  # a clean stop confirms the last one
        assert db.execute("SELECT COUNT(*) FROM unconfirmed").fetchone()[0] == 0


def test_a_row_whose_file_was_not_flushed_is_dropped_at_start_and_the_next_copy_is_stored(tmp_path):
    """A power loss before put_instance's flushes returned may leave a committed row whose file
    is incomplete or missing (the slice was not acknowledged). The start checks the unconfirmed
    rows: an intact file is kept, a torn or missing one's row is removed (image_dropped, audit
    chain intact) and the scanner's next copy is stored as new."""
    import hashlib

    s = CaseStore(tmp_path / "st")
    case = s.create_case()
    for k, uid in enumerate(("1.2.3.1", "1.2.3.2", "1.2.3.3"), start=1):
        s.put_instance(case["id"], _bytes(k), sop_uid=uid, sop_class_uid=CT)
    path2, path3 = s.instance_path("1.2.3.2"), s.instance_path("1.2.3.3")
    s.close()
    # what the power loss left: the three rows committed and unconfirmed, file 2 torn, file 3 gone
    with sqlite3.connect(tmp_path / "st" / "ctbot.sqlite3") as db:
        db.executemany("INSERT INTO unconfirmed(sop_uid, since) VALUES(?, 0)", [("1.2.3.1",), ("1.2.3.2",),
                                                                             ("1.2.3.3",), ("1.2.9.9",)])
    path2.write_bytes(_bytes(2)[:150])
    path3.unlink()
    s = CaseStore(tmp_path / "st")
    assert s.instance("1.2.3.1")["sha256"] == hashlib.sha256(_bytes(1)).hexdigest()
    assert s.instance_path("1.2.3.1").read_bytes() == _bytes(1)
    assert s.instance("1.2.3.2", missing_ok=True) is None and s.instance("1.2.3.3", missing_ok=True) is None
    assert not path2.exists()
    dropped = {e["payload"]["sop_instance_uid"]: e["payload"]["reason"] for e in s.events(case["id"])
               if e["kind"] == "image_dropped"}
    assert sorted(dropped) == ["1.2.3.2", "1.2.3.3"]
    assert "incomplete" in dropped["1.2.3.2"] and "missing" in dropped["1.2.3.3"]
    assert s.verify_audit() == (True, None)
    assert s._db.execute("SELECT COUNT(*) FROM unconfirmed").fetchone()[0] == 0
    inst, new = s.put_instance(case["id"], _bytes(2), sop_uid="1.2.3.2", sop_class_uid=CT)  # the scanner re-sends
    assert new and s.instance_path("1.2.3.2").read_bytes() == _bytes(2)
    assert [i["sop_uid"] for i in s.instances(case["id"])] == ["1.2.3.1", "1.2.3.2"]
    s.close()


def test_a_torn_row_with_a_registration_is_kept(tmp_path):
    """A registration is only computed after the flushes returned: a row that has one is never
    dropped at the start, whatever its file looks like (it is logged instead)."""
    s = CaseStore(tmp_path / "st")
    case = s.create_case()
    s.put_instance(case["id"], _bytes(1), sop_uid="1.2.3.1", sop_class_uid=CT)
    s.put_registration("1.2.3.1", {"status": "ok", "frames": []})
    p = s.instance_path("1.2.3.1")
    s.close()
    with sqlite3.connect(tmp_path / "st" / "ctbot.sqlite3") as db:
        db.execute("INSERT INTO unconfirmed(sop_uid, since) VALUES('1.2.3.1', 0)")
    p.write_bytes(b"x")
    s = CaseStore(tmp_path / "st")
    assert s.instance("1.2.3.1") is not None and s.registration("1.2.3.1")["status"] == "ok"
    s.close()


def test_reads_do_not_wait_for_a_write_under_way(tmp_path):
    """The SCP's routing and duplicate check read while the registration worker commits: a read
    uses a connection of its own (WAL), never the writer's lock; and it sees every commit made
    before it, from any thread (no read snapshot left open)."""
    import threading

    store = CaseStore(tmp_path / "s")
    case = store.create_case(label="x")
    out = {}

    def read():
        out["phase"] = store.case(case["id"])["phase"]
        out["n"] = len(store.instances(case["id"]))
        out["events"] = len(store.events(case["id"]))

    with store._lock:  # a write transaction under way in another thread (the lock held across its commit)
        t = threading.Thread(target=read)
        t.start()
        t.join(10.0)
        finished = not t.is_alive()
    t.join()
    assert finished, "a read waited for the writer's lock"
    assert out == {"phase": "setup", "n": 0, "events": 1}
    for phase in ("registration_scan", "planning"):
        store.update_case(case["id"], expected_version=None, phase=phase)
        seen = []
        threading.Thread(target=lambda: seen.append(store.case(case["id"])["phase"])).start()
        while not seen:
            pass
        assert seen == [phase] and store.case(case["id"])["phase"] == phase
    store.close()
    with pytest.raises(Exception, match="closed"):
        store.case(case["id"])


def test_a_registration_commit_leaves_the_store_flushing(tmp_path):
    """put_registration commits without waiting for the disk (synchronous=NORMAL for that one
    transaction): every other write, the SCP's index rows first, must flush again after it,
    whether it committed or failed."""
    store = CaseStore(tmp_path / "s")
    case = store.create_case(label="x")
    inst, _ = store.put_instance(case["id"], b"\0" * 128 + b"DICM" + b"\0" * 64, sop_uid="1.2.3.4",
                                 sop_class_uid="1.2.840.10008.5.1.4.1.1.2")
    sync = lambda: store._db.execute("PRAGMA synchronous").fetchone()[0]  # noqa: E731
    assert sync() == 2
    store.put_registration("1.2.3.4", {"status": "ok", "frames": []},
                           case_update={"expected_version": store.case(case["id"])["version"], "data": {"a": 1}})
    assert sync() == 2 and store.registration("1.2.3.4")["status"] == "ok"
    with pytest.raises(ConflictError):  # a stale version: the transaction is rolled back
        store.put_registration("1.2.3.4", {"status": "failed", "frames": []},
                               case_update={"expected_version": -5, "data": {"a": 2}})
    assert sync() == 2 and store.registration("1.2.3.4")["status"] == "ok"
    assert store.case(case["id"])["data"] == {"a": 1}
    store.close()


def test_case_head_is_what_the_store_holds(tmp_path):
    """The in-memory head the SCP routes with (the phase decides registration or control scan)
    follows every committed change, and only committed ones; a store opened again reads it."""
    s = CaseStore(tmp_path / "st")
    c = s.create_case()

    def same():
        full = s.case(c["id"])
        assert s.case_head(c["id"]) == {k: full[k] for k in ("id", "phase", "closed", "study_uid", "version")}

    same()
    s.update_case(c["id"], expected_version=0, phase="registration_scan", study_uid="1.2.3")
    same()
    with pytest.raises(ConflictError):  # rolled back: the head keeps the committed phase
        s.update_case(c["id"], expected_version=0, phase="insertion")
    same()
    assert s.case_head(c["id"])["phase"] == "registration_scan"
    s.put_instance(c["id"], _bytes(1), sop_uid="1.2.3.4", sop_class_uid=CT)
    s.put_registration("1.2.3.4", {"status": "ok", "frames": []},
                       case_update={"expected_version": 1, "phase": "planning"})
    same()
    with pytest.raises(InputError):  # an unknown phase: nothing committed
        s.update_case(c["id"], expected_version=None, phase="nonsense")
    s.update_case(c["id"], expected_version=None, closed=True)
    same()
    s.close()
    s = CaseStore(tmp_path / "st")
    assert s.case_head(c["id"])["phase"] == "planning" and s.case_head(c["id"])["closed"] is True
    s.close()


def test_a_duplicate_is_acknowledged_only_once_the_stored_copy_is_flushed(store, monkeypatch):
    """The row is visible before its flushes return (another association's copy of the same
    instance, a re-send after a failed flush): acknowledging the duplicate flushes the stored file."""
    import os

    import ctbot.workflow.store as store_mod

    case = store.create_case()
    store.put_instance(case["id"], _bytes(1), sop_uid="1.2.3.4", sop_class_uid=CT)
    final = store.instance_path("1.2.3.4")
    flushed = []
    real = os.fsync

    def fsync(fd):
        flushed.append(os.readlink(f"/proc/self/fd/{fd}"))
        real(fd)

    monkeypatch.setattr(store_mod.os, "fsync", fsync)
    _, new = store.put_instance(case["id"], _bytes(1), sop_uid="1.2.3.4", sop_class_uid=CT)
    assert not new and str(final) in flushed
