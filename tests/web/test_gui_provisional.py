"""The lazy re-measurement in the GUI (issue 14): a slice whose result is provisional is shown
as such, and opening it has it re-measured; its final result then replaces it on screen."""

import os

import pytest

from tests.web.conftest import CHROMIUM, open_case_tab

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium not installed")]


def _provisional_slices(servers, tmp_path, seed):
    """A case registered jointly from 3 slices of a series, then 2 more slices of that series:
    those cannot beat the joint registration, so they are not re-measured (provisional)."""
    from pydicom import dcmread
    from pydicom.uid import generate_uid

    from ctbot.cli.demo import SCAN, Api, scene
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series
    from ctbot.net.dicom_scp import send_files

    sc = scene(seed)  # (a seed of its own per test: the simulated slices' SOP UIDs come from it)
    vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=5, spacing_mm=1.0, seed=seed, supersample=2,
                          patient_T_slice=sc["patient_T_slice"], **SCAN)
    study = generate_uid()
    paths = write_series(vol, tmp_path / "prov", sidecar=False, study_uid=study, series_uid=generate_uid())
    api = Api(servers["web"], servers["token"])
    assert all(s == 0 for s in send_files([str(p) for p in paths[:3]], servers["dicom_host"], servers["dicom_port"]))

    def case_id():
        return next((c["id"] for c in api("GET", "/api/cases") if c["study_uid"] == study), None)

    cid = api.wait(case_id, "the case")

    def joint_applied():
        reg = api("GET", f"/api/cases/{cid}")["case"]["data"].get("registration") or {}
        return bool(reg.get("joint"))

    api.wait(joint_applied, "the joint registration")
    assert all(s == 0 for s in send_files([str(p) for p in paths[3:]], servers["dicom_host"], servers["dicom_port"]))
    late = {str(dcmread(str(p), stop_before_pixels=True).SOPInstanceUID) for p in paths[3:]}

    def stored():
        v = api("GET", f"/api/cases/{cid}")
        got = {i["sop_uid"]: i for i in v["instances"] if i["sop_uid"] in late and i["reg_status"]}
        return got if len(got) == len(late) else None

    return cid, api.wait(stored, "the late slices' results")


def servers_api(servers):
    from ctbot.cli.demo import Api

    return Api(servers["web"], servers["token"])


def test_a_provisional_slice_is_marked_and_remeasured_when_opened(servers, browser, tmp_path):
    cid, late = _provisional_slices(servers, tmp_path, 21)
    assert all(i["reg_provisional"] for i in late.values()), late  # not re-measured: they cannot win
    page = open_case_tab(browser, servers, cid, registered=True)
    # not the slice the tab opened on (the latest: opening it had it re-measured already)
    page.wait_for_function("window.ctbot.state.series.length >= 5 && window.ctbot.state.idx >= 0")
    opened = page.evaluate("window.ctbot.state.series[window.ctbot.state.idx].sop_uid")
    uid = next(u for u in sorted(late) if u != opened)
    view = {i["sop_uid"]: i for i in servers_api(servers)("GET", f"/api/cases/{cid}")["instances"]}
    assert view[uid]["reg_provisional"]  # still provisional: nothing has opened it
    # every text the slice line shows, from before the slice is opened
    page.evaluate("""window.__texts = []; new MutationObserver(() => window.__texts.push(
        document.getElementById('slice-info').textContent)).observe(document.getElementById('slice-info'),
        {childList: true, characterData: true, subtree: true});""")
    k = page.evaluate(f"window.ctbot.state.series.findIndex(i => i.sop_uid == '{uid}')")
    assert k >= 0
    # opened as the GUI opens a slice (its pixels, then its metadata: that request has the server
    # re-measure it), shown at once from what the server said: the provisional result is on
    # screen before the final one can follow (a fast re-measurement could otherwise replace the
    # slice's first drawing before it is made, and the line would never show the provisional state)
    said = page.evaluate("""async ([uid, k]) => { const S = window.ctbot.state, h = {Authorization: 'Bearer ' + S.token};
        const buf = await (await fetch(`/api/instances/${uid}/pixels?frame=0`, {headers: h})).arrayBuffer();
        const meta = await (await fetch(`/api/instances/${uid}?frame=0`, {headers: h})).json();
        S.cache.set(`${uid}#0`, {meta, px: new Float32Array(buf)});
        window.ctbot.show(k);
        return [meta.registration.provisional, meta.processing.remeasure]; }""", [uid, k])
    assert said == [True, "now"]
    page.wait_for_function("window.__texts.some(t => t.includes('provisional — being re-measured'))")
    # the server re-measured it on opening: the final result replaces the provisional one on screen
    page.wait_for_function(f"window.ctbot.state.view.instances.some(i => i.sop_uid == '{uid}' && !i.reg_provisional)")
    page.wait_for_function("(() => { const t = document.getElementById('slice-info').textContent;"
                           " return t.includes('ok') && !t.includes('provisional'); })()")
    # the case's registration is never shown as provisional
    assert "provisional" not in page.text_content("#reg-status")
    assert page.errors == []
    page.close()


def test_the_instance_api_says_provisional_and_remeasures(servers, tmp_path):
    from ctbot.cli.demo import Api

    cid, late = _provisional_slices(servers, tmp_path, 22)
    api = Api(servers["web"], servers["token"])
    uid = sorted(late)[1]
    assert late[uid]["reg_provisional"]
    m = api("GET", f"/api/instances/{uid}")
    assert m["registration"]["provisional"] is True
    assert m["processing"]["provisional"] is True and m["processing"]["remeasure"] == "now"
    api.wait(lambda: not api("GET", f"/api/instances/{uid}")["registration"]["provisional"], "the final result")
    reg = api("GET", f"/api/cases/{cid}")["case"]["data"]["registration"]
    assert reg.get("joint") and not reg.get("provisional")

