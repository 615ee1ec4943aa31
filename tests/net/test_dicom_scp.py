"""The DICOM Storage SCP against a real DICOM peer (dcmtk's storescu / echoscu) and pynetdicom.

A 300-slice simulated series goes through storescu: every slice acknowledged is stored
(file bytes hashed as received), every one is registered, none is lost.
"""

import hashlib
import shutil
import subprocess
import time

import pytest

from ctbot.fiducial import builtin_design
from ctbot.net.dicom_scp import send_files

pytestmark = pytest.mark.skipif(shutil.which("storescu") is None, reason="dcmtk (storescu) not installed")


@pytest.fixture(scope="module")
def series300(tmp_path_factory):
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series

    d = tmp_path_factory.mktemp("series")
    vol = simulate_series(builtin_design(), n_slices=300, spacing_mm=0.5, seed=11, shape=(192, 192), supersample=2)
    paths = write_series([v[0] for v in vol], d, sidecar=False)
    n_cut = sum(len(t.spots) >= 5 for _, t in vol)
    return paths, n_cut


@pytest.fixture
def server(tmp_path):
    from ctbot.web.stack import NavigationStack

    with NavigationStack.open(tmp_path / "store", builtin_design(), scp={"port": 0}) as s:
        yield s.store, s.nav, s.scp


def _storescu(port, paths, aet="SCANNER"):
    return subprocess.run(["storescu", "-aet", aet, "-aec", "CTBOT", "127.0.0.1", str(port), *map(str, paths)],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_storescu_300_slices_all_stored_and_registered(server, series300):
    store, nav, scp = server
    paths, n_cut = series300
    r = _storescu(scp.port, paths)
    assert r.returncode == 0, r.stderr[-2000:]
    assert scp.n_stored == 300 and scp.n_failed == 0
    assert nav.wait_idle(120)
    case = nav.active_case()
    insts = store.instances(case["id"])
    assert len(insts) == 300
    from pydicom import dcmread
    sent = {str(dcmread(p, stop_before_pixels=True).SOPInstanceUID) for p in paths}
    assert {i["sop_uid"] for i in insts} == sent
    for i in insts[::37]:  # the stored bytes are the bytes received, and their hash is logged
        assert hashlib.sha256(store.instance_path(i["sop_uid"]).read_bytes()).hexdigest() == i["sha256"]
    regs = store.registrations(case["id"])
    assert len(regs) == 300  # every slice registered (most do not cut the fiducial: failed, with a reason)
    n_ok = sum(s == "ok" for s in regs.values())
    assert n_ok >= 0.8 * n_cut and n_ok > 20
    reg = case["data"]["registration"]
    # the series is registered jointly: the 24 slices that matched the most rods, all 6 rods each
    assert case["phase"] == "planning" and reg["joint"]["status"] == "ok", reg
    assert reg["joint"]["n_series"] == 300 and reg["joint"]["n_inputs"] == 24 and reg["n_rods"] >= 6 * 20
    kinds = [e["kind"] for e in store.events(case["id"])]
    assert kinds.count("image_received") == 300 and kinds.count("registration") == 300
    assert store.verify_audit() == (True, None)


def _audited(store, kind: str, n: int = 1, timeout_s: float = 10.0) -> list:
    """The payloads of the audit events of ``kind``, once there are ``n`` (or the timeout): the
    SCP's thread writes an association's audit, and the peer may see the answer (and exit) first."""
    end = time.monotonic() + timeout_s
    while True:
        found = [e["payload"] for e in store.events() if e["kind"] == kind]
        if len(found) >= n or time.monotonic() > end:
            return found
        time.sleep(0.05)


def test_echoscu_answers(server):
    store, _, scp = server
    r = subprocess.run(["echoscu", "-aet", "SCANNER", "-aec", "CTBOT", "127.0.0.1", str(scp.port)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, r.stderr
    assert "echo" in [e["kind"] for e in store.events()]


def test_unknown_calling_ae_is_refused_and_logged(server, series300):
    store, _, scp = server
    r = _storescu(scp.port, series300[0][:2], aet="INTRUDER")
    assert r.returncode != 0
    assert "Calling AE Title Not Recognized" in r.stderr
    r = subprocess.run(["echoscu", "-aet", "INTRUDER", "-aec", "CTBOT", "127.0.0.1", str(scp.port)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode != 0
    assert store.cases() == [] and scp.n_stored == 0
    rej = _audited(store, "association_rejected", 2)
    assert len(rej) == 2 and rej[0]["calling_ae"] == "INTRUDER"


def test_wrong_called_ae_is_refused(server, series300):
    store, _, scp = server
    r = subprocess.run(["echoscu", "-aet", "SCANNER", "-aec", "NOTCTBOT", "127.0.0.1", str(scp.port)],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode != 0 and "Called AE Title Not Recognized" in r.stderr
    # issue 14.3: logged for what it was (it used to say "calling AE title not allowed", called_ae CTBOT)
    rej = _audited(store, "association_rejected")
    assert len(rej) == 1 and rej[0]["called_ae"] == "NOTCTBOT" and rej[0]["calling_ae"] == "SCANNER"
    assert "called AE title 'NOTCTBOT' is not this SCP's" in rej[0]["reason"]


def test_non_image_sop_class_is_not_negotiated(server, tmp_path):
    _, _, scp = server
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    ds = Dataset()
    ds.SOPClassUID = "1.2.840.10008.5.1.4.1.1.7"  # Secondary Capture
    ds.SOPInstanceUID = generate_uid()
    ds.file_meta = FileMetaDataset()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta.MediaStorageSOPClassUID = ds.SOPClassUID
    ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    p = tmp_path / "sc.dcm"
    ds.save_as(p, enforce_file_format=True)
    r = _storescu(scp.port, [p])
    assert r.returncode != 0 or "No presentation context" in r.stderr or "no acceptable" in r.stderr.lower()
    assert scp.n_stored == 0


def test_resending_the_same_instance_is_acknowledged_once_stored(server, series300):
    store, nav, scp = server
    p = series300[0][150]
    assert send_files([p], "127.0.0.1", scp.port) == [0]
    assert send_files([p], "127.0.0.1", scp.port) == [0]
    nav.wait_idle(30)
    case = nav.active_case()
    assert len(store.instances(case["id"])) == 1


@pytest.mark.skipif(shutil.which("dcmodify") is None, reason="dcmtk (dcmodify) not installed")
def test_a_refused_image_opens_no_case_and_rebinds_none(server, series300, tmp_path):
    """Issue 14.1: an image whose UIDs are not DICOM UIDs is refused before it is routed —
    it neither opens a case nor binds the active case to its (corrupted) Study UID."""
    store, nav, scp = server
    case = nav.new_case("waiting for the scanner")  # an open case, not yet bound to a study
    bad = tmp_path / "evil.dcm"
    shutil.copy(series300[0][0], bad)
    r = subprocess.run(["dcmodify", "-nb", "-m", "(0020,000d)=../../../evil", "-m", "(0008,0018)=1.2.3.4.5.6.7",
                        str(bad)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = _storescu(scp.port, [bad])
    assert "0xc000" in (r.stdout + r.stderr).lower() or r.returncode != 0
    cases = store.cases()
    assert [c["id"] for c in cases] == [case["id"]]  # no new case
    assert store.case(case["id"])["study_uid"] in (None, "")  # the open case is not bound to it
    assert not any("evil" in str(e["payload"]) for e in store.events(case["id"]) if e["kind"] == "study_bound")
    assert store.instances(case["id"]) == []
    # a good image afterwards is routed to the open case as usual
    r = _storescu(scp.port, series300[0][:1])
    assert r.returncode == 0, r.stderr
    assert len(store.instances(case["id"])) == 1


@pytest.mark.skipif(shutil.which("dcmodify") is None, reason="dcmtk (dcmodify) not installed")
def test_the_scanner_reads_why_an_image_was_refused(server, series300, tmp_path):
    """Issue 14.4: the Error Comment (64 characters) says why, first; it used to begin with the
    UID and was cut before the reason. Checked on what dcmtk's storescu prints."""
    store, nav, scp = server
    p = series300[0][0]
    assert _storescu(scp.port, [p]).returncode == 0
    other = tmp_path / "same-uid-other-content.dcm"
    shutil.copy(p, other)
    r = subprocess.run(["dcmodify", "-nb", "-m", "(0020,0013)=999", str(other)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(["storescu", "-d", "-aet", "SCANNER", "-aec", "CTBOT", "127.0.0.1", str(scp.port), str(other)],
                       capture_output=True, text=True, timeout=60)
    out = r.stdout + r.stderr
    assert "already stored with other content; the first copy is kept" in out, out[-1500:]
    from ctbot.net.dicom_scp import error_comment

    for reason in ("`StudyInstanceUID` must be a DICOM UID (digits and dots, at most 64 characters), got 'x'",
                   "cannot store the instance: OSError: [Errno 28] No space left on device: '/srv/ctbot/store/c1/x.dcm'"):
        c = error_comment(reason)
        assert len(c) <= 64 and "/srv" not in c and c.split()[0] in reason


@pytest.mark.skipif(shutil.which("dcmcjpeg") is None, reason="dcmtk (dcmcjpeg) not installed")
def test_a_lossy_image_refused_at_association_leaves_a_trace(server, series300, tmp_path):
    """Issue 14.5: a peer that offers only a lossy transfer syntax is refused the context (the
    peer sees it) and ctbot's audit says so; nothing is stored."""
    store, nav, scp = server
    lossy = tmp_path / "lossy.dcm"
    r = subprocess.run(["dcmcjpeg", "+eb", str(series300[0][0]), str(lossy)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    # propose the lossy transfer syntax only, as a scanner set to send JPEG would
    r = subprocess.run(["storescu", "-xy", "-aet", "SCANNER", "-aec", "CTBOT", "127.0.0.1", str(scp.port),
                        str(lossy)], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0
    ev = _audited(store, "contexts_refused")
    assert ev and ev[0]["calling_ae"] == "SCANNER"
    cx = ev[0]["contexts"][0]
    assert cx["transfer_syntaxes"] == ["1.2.840.10008.1.2.4.50"] and "lossless" in cx["reason"]
    assert scp.n_stored == 0


def test_failure_reasons_name_the_image_not_the_store_path(server, series300, tmp_path):
    """Issue 14.5: a reason shown to the operator does not carry the server's absolute store path
    (a CT marked lossy-compressed in an uncompressed transfer syntax is refused by the reader)."""
    store, nav, scp = server
    marked = tmp_path / "marked-lossy.dcm"
    shutil.copy(series300[0][0], marked)
    r = subprocess.run(["dcmodify", "-nb", "-i", "(0028,2110)=01", str(marked)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert _storescu(scp.port, [marked]).returncode == 0
    assert nav.wait_idle(30)
    case = nav.active_case()
    results = [store.registration(uid) for uid in store.registrations(case["id"])]
    reasons = [fr.get("reason") or "" for r in results for fr in (r.get("frames") or [r])]
    assert len(reasons) == 1 and "lossy-compressed" in reasons[0], reasons
    assert str(store.root) not in reasons[0] and reasons[0].startswith("image "), reasons


@pytest.mark.skipif(shutil.which("dcmcrle") is None, reason="dcmtk (dcmcrle) not installed")
def test_a_lossless_resend_in_another_transfer_syntax_is_the_same_image(server, series300, tmp_path):
    """Issue 14.4: the same instance sent again RLE-compressed is acknowledged as already
    stored (decoded pixels and header compared, not bytes); other content is still refused."""
    store, nav, scp = server
    p = series300[0][3]
    assert _storescu(scp.port, [p]).returncode == 0
    rle = tmp_path / "rle.dcm"
    r = subprocess.run(["dcmcrle", str(p), str(rle)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    r = subprocess.run(["storescu", "-xr", "-aet", "SCANNER", "-aec", "CTBOT", "127.0.0.1", str(scp.port), str(rle)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    nav.wait_idle(30)
    case = nav.active_case()
    assert len(store.instances(case["id"])) == 1
    dup = [e["payload"] for e in store.events(case["id"]) if e["kind"] == "image_duplicate"]
    assert dup and dup[-1]["note"] == "the same image in another transfer syntax"


def test_describe_hands_header_values_to_the_receiver_and_cannot_fail_a_store(tmp_path, series300):
    """``describe(ds)`` adds keyword arguments for ``receive`` from the data set the SCP decoded
    (ctbot's stack: the series order); when it raises, the slice is stored all the same."""
    from ctbot.net.dicom_scp import StorageSCP

    got = []

    def receive(data, **kw):
        got.append(kw)
        return {}

    def describe(ds):
        if str(ds.SOPInstanceUID) == uids[1]:
            raise ValueError("boom")
        return {"rows": int(ds.Rows)}

    from pydicom import dcmread
    uids = [str(dcmread(p, stop_before_pixels=True).SOPInstanceUID) for p in series300[0][:2]]
    with StorageSCP(receive, port=0, describe=describe) as scp:
        assert send_files(series300[0][:2], "127.0.0.1", scp.port) == [0, 0]
    assert got[0]["rows"] == 192 and "rows" not in got[1]
    assert [g["sop_uid"] for g in got] == uids
