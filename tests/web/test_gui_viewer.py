"""The viewer as a radiologist used to a scanner console and 3D Slicer uses it (issue 14, items 13-17),
in real headless Chromium (Playwright driving /usr/bin/chromium) against real ``ctbot serve`` and
``ctbot robot-sim`` processes; the images reach the server over DICOM C-STORE.

- 13: zoom goes about the cursor (the pixel under the mouse stays under it); the canvas's backing
  store is its CSS size × devicePixelRatio; clicks pick the pixel they land on, before and after zooming;
- 14: slice position in mm, orientation letters, patient name and ID in the header (or "anonymous"),
  images grouped by series and sorted by position;
- 15: the ruler, the HU probe, undo and clear of a pick (Delete, Esc) that never brings back a
  confirmation, overlay layers with their own switches, rod labels that do not overlap;
- 16: a window ≤ 0 refused, "custom" after a manual W/L change, history numbers shown whole,
  "new case" with the server down says so;
- 17: robot and network errors in the operator's words (the technical text in a details line); a new
  study from the scanner is announced in the open tabs, not switched to.

Screenshots go to test-artifacts/ (gitignored).
"""

import os
import shutil
from pathlib import Path

import numpy as np
import pytest

from ctbot.cli.demo import Api

from .conftest import CHROMIUM, joint_decided, js_text, open_case_tab

ARTIFACTS = Path(__file__).resolve().parents[2] / "test-artifacts"

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium not installed"),
              pytest.mark.skipif(shutil.which("storescu") is None, reason="dcmtk not installed")]


def _series(servers, name, *, seed, n_slices=5, spacing=2.5, **header):
    """Simulated registration slices of the demo's scene, written as DICOM with ``header`` (patient
    name and ID, series number, UIDs) under ``name``; returns (paths, volume). Not sent."""
    from ctbot.cli.demo import SCAN, scene
    from ctbot.imaging.dicom_write import write_series
    from ctbot.imaging.simulate import simulate_series

    sc = scene(seed)
    vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=n_slices, spacing_mm=spacing, seed=seed,
                          n_blobs=2, supersample=2, patient_T_slice=sc["patient_T_slice"], **SCAN)
    return write_series(vol, servers["files"] / name, **header), vol


def _send(servers, paths):
    from ctbot.net.dicom_scp import send_files

    assert all(s == 0 for s in send_files([str(p) for p in paths], servers["dicom_host"], servers["dicom_port"]))


def _case_of(servers, study_uid, timeout_s=30.0):
    """The id of the case the server opened for ``study_uid`` once all its images are processed."""
    import time

    from ctbot.cli.demo import Api

    api = Api(servers["web"], servers["token"])
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        for c in api("GET", "/api/cases"):
            if c["study_uid"] == study_uid:
                v = api("GET", f"/api/cases/{c['id']}")
                if v["n_instances"] and v["n_registered"] == v["n_instances"]:
                    return c["id"]
        time.sleep(0.2)
    raise AssertionError(f"no processed case for study {study_uid}")


def _header(path):
    import pydicom

    return pydicom.dcmread(str(path), stop_before_pixels=True)


def _position(path):
    """ImagePositionPatient along the slice normal (mm), computed here from the file."""
    ds = _header(path)
    iop = np.asarray(ds.ImageOrientationPatient, float)
    return float(np.asarray(ds.ImagePositionPatient, float) @ np.cross(iop[:3], iop[3:]))


def _show(page, k):
    page.evaluate(f"window.ctbot.show({k})")
    page.wait_for_function(f"window.ctbot.state.idx == {k} && window.ctbot.state.frame == 0 "
                           f"&& document.getElementById('slice').value == {k}")
    page.evaluate("window.scrollTo(0, 0)")


def _xy_rc(page, rc):
    """At zoom 1 (fit, square image and view): the whole client pixel nearest to image pixel ``rc`` (a mouse
    position is whole pixels) and the image point (row, col) it lands on, by simple arithmetic."""
    box = page.locator("#view").bounding_box()
    n = page.evaluate("(() => { const s = window.ctbot.state, it = s.cache.get(s.series[s.idx].sop_uid + '#' + s.frame);"
                      " return [it.meta.rows, it.meta.cols, s.zoom, s.panX, s.panY]; })()")
    assert n[0] == n[1] and n[2:] == [1, 0, 0], n
    k = box["width"] / n[1]
    x, y = round(box["x"] + (rc[1] + 0.5) * k), round(box["y"] + (rc[0] + 0.5) * k)
    return (x, y), ((y - box["y"]) / k - 0.5, (x - box["x"]) / k - 0.5)


def _ctrl_wheel(page, x, y, dy, times):
    """Ctrl + mouse wheel at client (x, y), each notch awaited (the zoom changes)."""
    page.mouse.move(x, y)
    for _ in range(times):
        z = page.evaluate("window.ctbot.state.zoom")
        page.keyboard.down("Control")
        page.mouse.wheel(0, dy)
        page.keyboard.up("Control")
        page.wait_for_function(f"window.ctbot.state.zoom != {z}")


# ---------------------------------------------------------------------- 13


def test_zoom_about_the_cursor_on_a_sharp_canvas(servers, browser):
    from ctbot.cli.demo import SCAN

    paths, _ = _series(servers, "v13", seed=13, n_slices=3, patient_name="ZOOM^Test", patient_id="Z-13")
    _send(servers, paths)
    cid = _case_of(servers, str(_header(paths[0]).StudyInstanceUID))
    page = open_case_tab(browser, servers, cid, device_scale_factor=2)
    page.wait_for_function("window.ctbot.state.series.length == 3 && window.ctbot.state.cache.size > 0")
    # the backing store is the CSS size × devicePixelRatio (2 here): drawn at that resolution, not stretched
    css_w, css_h, w, h, dpr = page.evaluate("(() => { const c = document.getElementById('view'), r = c.getBoundingClientRect();"
                                            " return [r.width, r.height, c.width, c.height, window.devicePixelRatio]; })()")
    assert dpr == 2 and css_w > 700
    assert (w, h) == (round(css_w * 2), round(css_h * 2))
    # at zoom 1 the square image fills the square view: pixel (r, c) is where simple arithmetic says
    box = page.locator("#view").bounding_box()
    rows, cols = SCAN["shape"]
    assert rows == cols

    def client(rc):  # a mouse position is whole CSS pixels: the nearest one, and the pixel it lands on
        x, y = round(box["x"] + (rc[1] + 0.5) * box["width"] / cols), round(box["y"] + (rc[0] + 0.5) * box["height"] / rows)
        return (x, y), ((y - box["y"]) * rows / box["height"] - 0.5, (x - box["x"]) * cols / box["width"] - 0.5)

    def picked():
        return np.array(page.evaluate("(() => { const e = window.ctbot.state.picks.entry; return [e.row, e.col]; })()"))

    def pick_at(xy):
        n = page.evaluate("window.ctbot.state.pickSeq || 0")
        page.check("input[name=pick][value=entry]")
        page.mouse.click(*xy)
        page.wait_for_function(f"(window.ctbot.state.pickSeq || 0) > {n}")
        return picked()

    xy0, rc0 = client((0.27 * rows, 0.78 * cols))
    np.testing.assert_allclose(pick_at(xy0), rc0, atol=0.02)
    # zoom in at a point far from the centre: the pixel under the mouse stays under it
    xy1, rc1 = client((0.19 * rows, 0.84 * cols))
    _ctrl_wheel(page, *xy1, -120, 6)
    assert page.evaluate("window.ctbot.state.zoom") > 2
    np.testing.assert_allclose(pick_at(xy1), rc1, atol=0.02)
    # and back out at another point: still the pixel under the mouse
    xy2 = (xy1[0] - 150, xy1[1] + 110)
    assert box["x"] < xy2[0] < box["x"] + box["width"] and box["y"] < xy2[1] < box["y"] + box["height"]
    rc2 = pick_at(xy2)
    _ctrl_wheel(page, *xy2, 120, 3)
    assert page.evaluate("window.ctbot.state.zoom") < 2
    np.testing.assert_allclose(pick_at(xy2), rc2, atol=0.02)
    # the window moved to a screen of ratio 1.5: redrawn at that resolution, by itself
    vp = page.viewport_size
    page.context.new_cdp_session(page).send("Emulation.setDeviceMetricsOverride", {
        "width": vp["width"], "height": vp["height"], "deviceScaleFactor": 1.5, "mobile": False})
    page.wait_for_function("(() => { const c = document.getElementById('view'), r = c.getBoundingClientRect();"
                           " return window.devicePixelRatio == 1.5 && c.width == Math.round(r.width * 1.5); })()")
    assert page.errors == []
    page.close()


# ---------------------------------------------------------------------- 14


def test_zoom_while_the_slice_loads_still_goes_about_the_cursor(servers, browser):
    """A zoom that comes while the slice shown is still loading (a new slice of the series or
    the registration's slice became current) keeps the point under the cursor: it was zoomed
    about the view's centre then (a CI run of the test above caught it)."""
    paths, _ = _series(servers, "v13b", seed=31, n_slices=2)
    _send(servers, paths)
    cid = _case_of(servers, str(_header(paths[0]).StudyInstanceUID))
    page = open_case_tab(browser, servers, cid)
    page.wait_for_function("window.ctbot.state.series.length == 2 && window.ctbot.state.cache.size > 0"
                           " && window.ctbot.rcToClient(0, 0) !== null")
    # the view is drawn at the canvas's CSS size, whatever filled in beside it since (ResizeObserver)
    page.wait_for_function("(() => { const r = document.getElementById('view').getBoundingClientRect();"
                           " return Math.abs(r.width - window.ctbot.view.w) < 0.5; })()")
    box = page.locator("#view").bounding_box()
    from ctbot.cli.demo import SCAN

    r, c = 0.19 * SCAN["shape"][0], 0.84 * SCAN["shape"][1]  # far from the view's centre
    x, y = page.evaluate(f"window.ctbot.rcToClient({r}, {c})")
    assert box["x"] < x < box["x"] + box["width"] and box["y"] < y < box["y"] + box["height"]
    # the slice shown is "loading": out of the cache (kept aside), its view black
    page.evaluate("window.__kept = new Map(window.ctbot.state.cache); window.ctbot.state.cache.clear();"
                  " window.ctbot.draw()")
    _ctrl_wheel(page, round(x), round(y), -120, 4)
    page.evaluate("window.__kept.forEach((v, k) => window.ctbot.state.cache.set(k, v)); window.ctbot.draw()")
    assert page.evaluate("window.ctbot.state.zoom") > 1.5
    x1, y1 = page.evaluate(f"window.ctbot.rcToClient({r}, {c})")
    assert abs(x1 - round(x)) < 1.0 and abs(y1 - round(y)) < 1.0, ((x, y), (x1, y1))
    assert page.errors == []
    page.close()


def test_position_orientation_patient_and_series_order(servers, browser):
    from pydicom.uid import generate_uid

    study = generate_uid()
    a, _ = _series(servers, "v14a", seed=14, n_slices=5, spacing=2.5, study_uid=study, series_uid=generate_uid(),
                   series_number=3, series_description="reg A", patient_name="DOE^Jane", patient_id="PID-0042")
    b, _ = _series(servers, "v14b", seed=15, n_slices=4, spacing=1.5, study_uid=study, series_uid=generate_uid(),
                   series_number=2, series_description="reg B", patient_name="DOE^Jane", patient_id="PID-0042")
    # the scanner sends them interleaved and out of order: B's first, then a shuffle of the rest
    rng = np.random.default_rng(14)
    rest = [*a, *b[1:]]
    order = [b[0], *[rest[i] for i in rng.permutation(len(rest))]]
    _send(servers, order)
    cid = _case_of(servers, study)
    # the registration settled: a re-measured slice or the joint registration may still replace
    # it, and the viewer then shows the new registration's slice, not the one asked for below
    joint_decided(Api(servers["web"], servers["token"]), cid)
    page = open_case_tab(browser, servers, cid)
    page.wait_for_function("window.ctbot.state.series.length == 9")
    # the patient, not the Study UID, in the header
    page.wait_for_function(f"{js_text('case-title')}.includes('DOE, Jane')")
    title = page.text_content("#case-title")
    assert "ID PID-0042" in title and study not in title
    # grouped by series in the order they arrived (B first), each sorted by position along the normal
    got = page.evaluate("window.ctbot.state.series.map(i => [i.sop_uid, i.series_number])")
    want = [(str(_header(p).SOPInstanceUID), 2) for p in sorted(b, key=_position)] + \
           [(str(_header(p).SOPInstanceUID), 3) for p in sorted(a, key=_position)]
    assert [tuple(x) for x in got] == want
    opts = page.evaluate("[...document.getElementById('series-select').options].map(o => o.textContent)")
    assert len(opts) == 2 and opts[0].startswith("Se 2 reg B") and "4 img" in opts[0] and opts[1].startswith("Se 3 reg A")
    # the slice position in mm (ImagePositionPatient along the normal) and the orientation letters
    pos = {str(_header(p).SOPInstanceUID): _position(p) for p in [*a, *b]}
    for k in (0, 3, 6):
        _show(page, k)
        z = pos[want[k][0]]
        # (the annotation is drawn with the slice's image: wait for that slice's, not the one before)
        page.wait_for_function("([uid, z]) => { const s = window.ctbot.state, m = "
                               f"{js_text('ann-br')}.split('\\n')[0].match(/^z (-?[0-9.]+) mm$/); "
                               "return s.series[s.idx].sop_uid == uid && m && Math.abs(parseFloat(m[1]) - z) <= 0.0500001; }",
                               arg=[want[k][0], z], timeout=10000)
        shown = page.text_content("#ann-br").split("\n")[0]
        assert shown.endswith(" mm") and abs(float(shown.split()[1]) - z) <= 0.05 + 1e-9, (shown, z)
        assert f"· {shown} ·" in page.text_content("#slice-info")
    iop = np.asarray(_header(a[0]).ImageOrientationPatient, float)
    assert np.allclose(iop, [1, 0, 0, 0, 1, 0])  # axial: as a console shows it
    letters = page.evaluate("['left', 'right', 'top', 'bottom'].map(k => document.getElementById('ori-' + k).textContent)")
    assert letters == ["R", "L", "A", "P"]
    assert page.text_content("#ann-tl").startswith("DOE, Jane\nID PID-0042\nSe 3 reg A")
    page.screenshot(path=str(ARTIFACTS / "gui-viewer-series.png"))
    page.close()
    # a study without a patient name or ID: "anonymous"
    c, _ = _series(servers, "v14c", seed=16, n_slices=2, patient_name="", patient_id="")
    _send(servers, c)
    cid2 = _case_of(servers, str(_header(c[0]).StudyInstanceUID))
    page = open_case_tab(browser, servers, cid2)
    page.wait_for_function(f"{js_text('case-title')}.startsWith('anonymous · ID —')")
    assert page.errors == []
    page.close()


def test_orientation_letters_of_an_oblique_and_a_sagittal_slice(servers, browser):
    """The letters follow ImageOrientationPatient: a sagittal slice shows A/P and S/I, an oblique one two letters."""
    from ctbot.cli.demo import SCAN, scene
    from ctbot.imaging.dicom_write import write_dicom
    from ctbot.imaging.simulate import simulate_slice

    sc = scene(6)
    from pydicom.uid import generate_uid

    d = servers["files"] / "v14o"
    d.mkdir()
    study = generate_uid()
    sag = np.eye(4)
    sag[:3, 0], sag[:3, 1] = [0, 1, 0], [0, 0, -1]  # columns run posterior, rows inferior
    sag[:3, 2] = np.cross(sag[:3, 0], sag[:3, 1])
    c, s = np.cos(np.radians(35)), np.sin(np.radians(35))
    obl = np.eye(4)
    obl[:3, 0], obl[:3, 1] = [c, 0, s], [0, 1, 0]  # the column direction tilted 35° from L towards S
    obl[:3, 2] = np.cross(obl[:3, 0], obl[:3, 1])
    paths = []
    for k, T in enumerate((sag, obl)):
        T[:3, 3] = [-128, -128, 0]
        ct, _ = simulate_slice(sc["design"], sc["patient_T_fid"], patient_T_slice=T, seed=101 + k,
                               shape=SCAN["shape"], pixel_spacing=SCAN["pixel_spacing"])
        paths.append(write_dicom(ct, d / f"o{k}.dcm", study_uid=study, series_uid=generate_uid(), series_number=k + 1,
                                 instance_number=1, clip=True))
    _send(servers, paths)
    cid = _case_of(servers, study)
    page = open_case_tab(browser, servers, cid)
    page.wait_for_function("window.ctbot.state.series.length == 2")
    expect = {1: ["A", "P", "S", "I"], 2: ["RI", "LS", "A", "P"]}
    for k in range(2):
        _show(page, k)
        n = page.evaluate(f"window.ctbot.state.series[{k}].series_number")
        page.wait_for_function("(e) => ['left', 'right', 'top', 'bottom'].map(k => document.getElementById('ori-' + k)"
                               ".textContent).join() == e.join()", arg=expect[n], timeout=5000)
    page.close()


# ---------------------------------------------------------------------- 15


def _registered_case(servers, seed):
    from .test_gui import _scan_to_target

    vol, entry, target = _scan_to_target(servers, seed=seed)
    from ctbot.cli.demo import Api

    api = Api(servers["web"], servers["token"])
    cid = api("GET", "/api/status")["active_case"]
    _case_of(servers, api("GET", f"/api/cases/{cid}")["case"]["study_uid"])
    return cid, vol, entry, target


def _count(page, test):
    """Pixels of the canvas for which the JS condition on (r, g, b) holds."""
    return page.evaluate(f"""(() => {{ const c = document.getElementById('view'), d = c.getContext('2d')
        .getImageData(0, 0, c.width, c.height).data; let n = 0;
        for (let i = 0; i < d.length; i += 4) {{ const r = d[i], g = d[i+1], b = d[i+2]; if ({test}) n++; }} return n; }})()""")


GREEN = "r < 90 && g > 220 && b < 140"     # matched rods (#39ff6a)
ORANGE = "r > 240 && g > 140 && g < 175 && b < 30"  # the planned trajectory (#ff9d00)


def test_ruler_probe_undo_layers_and_labels(servers, browser):
    from ctbot.imaging.dicom import read_slice

    from .test_gui import _pick

    cid, vol, entry, target = _registered_case(servers, seed=4)
    page = open_case_tab(browser, servers, cid, registered=True)
    reg = page.evaluate("window.ctbot.state.view.case.data.registration")
    k = page.evaluate(f"window.ctbot.state.series.findIndex(i => i.sop_uid == '{reg['sop_instance_uid']}')")
    _show(page, k)
    meta = page.evaluate("window.ctbot.state.cache.get(window.ctbot.state.series[window.ctbot.state.idx].sop_uid + '#0').meta")
    sp, reg = meta["pixel_spacing"], meta["registration"]  # this slice's own overlay: its matched rods
    # the HU probe: the value under the cursor, live, as the DICOM file holds it
    uid = page.evaluate("window.ctbot.state.series[window.ctbot.state.idx].sop_uid")
    files = list((servers["files"] / "gui-series").glob("*.dcm"))
    path = next(p for p in files if str(_header(p).SOPInstanceUID) == uid)
    hu = read_slice(path).pixels
    m = reg["matches"][0]
    for rc in [(round(m["row"]), round(m["col"])), (20, 30), (160, 200)]:
        page.mouse.move(*_xy_rc(page, rc)[0])
        page.wait_for_function(f"{js_text('probe')}.startsWith('HU {hu[rc]:.0f} · r {rc[0]} c {rc[1]}')")
    # the ruler: a drag, then two clicks; the distance in mm
    page.check("input[name=pick][value=measure]")
    (pa, a), (pb, b) = _xy_rc(page, (60, 80)), _xy_rc(page, (140, 250))
    page.mouse.move(*pa)
    page.mouse.down()
    page.mouse.move((pa[0] + pb[0]) / 2, (pa[1] + pb[1]) / 2)
    page.mouse.move(*pb)
    page.mouse.up()
    want = np.hypot((b[0] - a[0]) * sp[0], (b[1] - a[1]) * sp[1])
    page.wait_for_function(f"{js_text('measure-info')}.startsWith('ruler: ')")
    got = float(page.text_content("#measure-info").split()[1])
    assert abs(got - want) < 0.006, (got, want)
    pc, c2 = _xy_rc(page, (300, 290))
    page.mouse.click(*pa)
    assert "click the other end" in page.text_content("#measure-info")
    page.keyboard.press("Escape")  # cancels the ruler being drawn, nothing else
    assert page.evaluate("window.ctbot.state.ruler") is None and len(page.evaluate("window.ctbot.state.measures")) == 1
    page.mouse.click(*pa)
    page.mouse.click(*pc)
    page.wait_for_function(f"{js_text('measure-info')}.includes('2 rulers')")
    want2 = np.hypot((c2[0] - a[0]) * sp[0], (c2[1] - a[1]) * sp[1])
    assert abs(float(page.text_content("#measure-info").split()[1]) - want2) < 0.006
    page.keyboard.press("Delete")  # the last ruler
    page.wait_for_function("window.ctbot.state.measures.length == 1")
    # rod labels never overlap one another or a mark: at zoom 1, and zoomed out where they would crowd
    n_match = len(reg["matches"])

    def labels_ok():
        boxes = page.evaluate("window.ctbot.labelBoxes()")
        rods = [x for x in boxes if x["text"].endswith("µm")]
        assert len(rods) == n_match
        for i in range(len(boxes)):
            for j in range(i):
                p, q = boxes[i]["box"], boxes[j]["box"]
                assert not (p[0] < q[2] and q[0] < p[2] and p[1] < q[3] and q[1] < p[3]), (boxes[i], boxes[j])
        return rods

    labels_ok()
    cx, cy = np.mean([page.evaluate(f"window.ctbot.rcToClient({mm['row']}, {mm['col']})") for mm in reg["matches"]], 0)
    _ctrl_wheel(page, cx, cy, 120, 10)
    assert page.evaluate("window.ctbot.state.zoom") < 0.3
    rods = labels_ok()
    page.locator("#view-box").screenshot(path=str(ARTIFACTS / "gui-viewer-labels.png"))
    # ... where labels beside their circles, as they were drawn before, would overlap
    R = 6
    naive = []
    for mm, lab in zip(reg["matches"], sorted(rods, key=lambda x: x["text"])):
        x, y = page.evaluate(f"window.ctbot.rcToClient({mm['row']}, {mm['col']})")
        w = lab["box"][2] - lab["box"][0]
        naive.append((x + R + 2, y - 12, x + R + 2 + w, y + 1))
    assert any(p[0] < q[2] and q[0] < p[2] and p[1] < q[3] and q[1] < p[3]
               for i, p in enumerate(naive) for q in naive[:i]), "the zoomed-out view does not crowd the labels"
    page.click("#fit")
    # plan, then the layers: each has its own switch; hiding the rods leaves the plan
    page.evaluate("window.ctbot.state.measures = []")
    _pick(page, vol, entry, "entry")
    _pick(page, vol, target, "target")
    page.click("#plan-btn")
    page.wait_for_function(f"{js_text('plan-status')}.includes('Reachable')")
    _show(page, k)
    page.wait_for_function("window.ctbot.state.drawn.mode == 'plan'")
    assert _count(page, GREEN) > 100 and _count(page, ORANGE) > 20
    page.uncheck("#layer-spots")
    assert _count(page, GREEN) == 0 and _count(page, ORANGE) > 20
    assert not any(x["text"].endswith("µm") for x in page.evaluate("window.ctbot.labelBoxes()"))
    page.screenshot(path=str(ARTIFACTS / "gui-viewer-layers.png"))
    # the plan hidden: nothing to check it on, so it cannot be confirmed
    page.uncheck("#layer-plan")
    assert _count(page, ORANGE) == 0
    assert page.is_disabled("#confirm-check") and "plan layer is hidden" in page.text_content("#move-blocked")
    page.check("#layer-plan")
    page.check("#layer-spots")
    page.wait_for_function("!document.getElementById('confirm-check').disabled")
    page.check("#confirm-check")
    page.wait_for_function("!document.getElementById('move-btn').disabled")
    plan = page.evaluate("window.ctbot.state.plan")
    # Delete with nothing unplanned removes nothing of the plan
    page.check("input[name=pick][value=entry]")
    page.keyboard.press("Delete")
    assert page.evaluate("window.ctbot.state.picksDirty") is False
    assert page.evaluate("window.ctbot.state.plan.digest") == plan["digest"] and page.is_checked("#confirm-check")
    # a new pick after planning voids the confirmation (as before); Delete undoes it, and the plan shows again,
    # unconfirmed: undoing a pick never brings a confirmation back
    _pick(page, vol, np.asarray(entry) + [3.0, 0, 0], "entry")
    page.wait_for_function("window.ctbot.state.picksDirty && !document.getElementById('confirm-check').checked")
    assert page.is_disabled("#move-btn")
    _pick(page, vol, np.asarray(target) + [2.0, 0, 0], "target")
    page.keyboard.press("Delete")  # the target pick: the entry pick stays unplanned
    page.wait_for_function("window.ctbot.state.picksDirty && "
                           f"Math.abs(window.ctbot.state.picks.target.patient[0] - {plan['target_patient'][0]}) < 1e-6")
    assert page.is_disabled("#move-btn") and not page.is_checked("#confirm-check")
    page.keyboard.press("Delete")  # the entry pick: no unplanned pick left, the plan is shown
    page.wait_for_function("!window.ctbot.state.picksDirty && window.ctbot.state.drawn.mode == 'plan'")
    assert not page.is_checked("#confirm-check") and page.is_disabled("#move-btn")
    assert page.evaluate("window.ctbot.state.plan.digest") == plan["digest"]
    # Esc clears every unplanned pick at once; the buttons do the same
    _pick(page, vol, np.asarray(entry) + [3.0, 0, 0], "entry")
    _pick(page, vol, np.asarray(target) + [2.0, 0, 0], "target")
    page.wait_for_function("window.ctbot.state.picksDirty && !document.getElementById('clear-picks').disabled")
    page.keyboard.press("Escape")
    page.wait_for_function("!window.ctbot.state.picksDirty && window.ctbot.state.drawn.mode == 'plan'")
    _pick(page, vol, np.asarray(entry) + [3.0, 0, 0], "entry")
    page.wait_for_function("!document.getElementById('undo-pick').disabled")
    page.click("#undo-pick")
    page.wait_for_function("!window.ctbot.state.picksDirty && window.ctbot.state.drawn.mode == 'plan'")
    page.wait_for_function("!document.getElementById('confirm-check').disabled")
    assert page.errors == []
    page.close()


# ---------------------------------------------------------------------- 16


def test_window_level_presets_and_history_numbers(servers, browser):
    cid, *_ = _registered_case(servers, seed=7)
    page = open_case_tab(browser, servers, cid, registered=True)
    assert page.input_value("#preset") == "2000,300"  # the values are a preset's: its name is shown
    # a window of 0 or below is refused, clamped to 1, and said
    page.fill("#ww", "-400")
    page.wait_for_function(f"!document.getElementById('wl-msg').hidden && {js_text('wl-msg')}.includes('refused')")
    assert page.evaluate("window.ctbot.state.ww") == 1 and page.input_value("#ww") == "1"
    # not inverted: air (-1000 HU) stays black, the bright rods white
    img = page.evaluate("""(() => { const c = document.getElementById('view'), d = c.getContext('2d')
        .getImageData(0, 0, c.width, c.height).data; let w = 0, b = 0;
        for (let i = 0; i < d.length; i += 4) { if (d[i] == 255) w++; else if (d[i] == 0) b++; } return [w, b]; })()""")
    assert img[1] > 10 * img[0] > 0
    page.fill("#ww", "0")
    page.wait_for_function(f"{js_text('wl-msg')}.includes('Window 0 refused')")
    page.select_option("#preset", "400,40")
    page.wait_for_function("document.getElementById('wl-msg').hidden && window.ctbot.state.ww == 400")
    assert page.evaluate("document.getElementById('preset').selectedOptions[0].textContent") == "soft tissue"
    # a manual change: the preset's name goes, "custom" shows
    page.fill("#wl", "55")
    page.wait_for_function("document.getElementById('preset').selectedOptions[0].textContent == 'custom'")
    page.select_option("#preset", "1500,-600")
    box = page.locator("#view").bounding_box()
    page.mouse.move(box["x"] + 200, box["y"] + 200)
    page.mouse.down(button="right")
    page.mouse.move(box["x"] + 260, box["y"] + 230)
    page.mouse.up(button="right")
    page.wait_for_function("document.getElementById('preset').selectedOptions[0].textContent == 'custom'")
    # history numbers: 10, 11, ... shown whole, inside the list
    page.wait_for_function("document.querySelectorAll('#history li').length >= 12")
    nums = page.evaluate("""[...document.querySelectorAll('#history li .n')].map(s => {
        const r = s.getBoundingClientRect(), o = document.getElementById('history').getBoundingClientRect();
        return [s.textContent, s.scrollWidth <= s.clientWidth, r.left >= o.left - 0.5, r.width]; })""")
    n = len(page.evaluate("[...document.querySelectorAll('#history li')]"))
    assert [x[0] for x in nums] == [f"{i}." for i in range(n, 0, -1)]
    assert all(x[1] and x[2] and x[3] > 0 for x in nums), nums
    page.locator("#history-panel").screenshot(path=str(ARTIFACTS / "gui-viewer-history.png"))
    assert page.errors == []
    page.close()


# ---------------------------------------------------------------------- 16, 17: failures in plain words


@pytest.fixture()
def own_servers(tmp_path):
    """Servers of this test alone (it stops them)."""
    from ctbot.cli.demo import start_servers

    sim, srv, info = start_servers(tmp_path / "store", port=0)
    info["files"] = tmp_path
    info["sim"], info["srv"] = sim, srv
    yield info
    srv.stop()
    sim.stop()


def test_robot_and_server_failures_in_operator_words(own_servers, browser):
    info = own_servers
    paths, _ = _series(info, "v17", seed=4, n_slices=3)
    _send(info, paths)
    cid = _case_of(info, str(_header(paths[0]).StudyInstanceUID))
    page = open_case_tab(browser, info, cid, registered=True)
    page.wait_for_function(f"{js_text('link')} == 'robot connected'", timeout=15000)
    main = "(id) => { const b = document.getElementById(id); return b.firstChild ? b.firstChild.textContent : ''; }"
    details = "(id) => { const d = document.querySelector('#' + id + ' .details'); return d ? d.textContent : ''; }"
    # the emergency stop: the robot's own words ("send START_UP to reset") are not what the operator is told
    page.click("#estop")
    page.wait_for_function("document.getElementById('phase').dataset.phase == 'emergency_stop'", timeout=10000)
    page.wait_for_function(f"({details})('robot-status').includes('START_UP')", timeout=10000)
    said = page.evaluate(f"({main})('robot-status')")
    assert "START_UP" not in said and "robot answered: emergency stop" in said and "the operator releases it" in said
    page.click("#reset-btn")  # the operator's release: back to the phase the stop interrupted
    page.wait_for_function("document.getElementById('phase').dataset.phase == 'planning'", timeout=10000)
    page.wait_for_function("!window.ctbot.state.robot.estop_latched && window.ctbot.state.robot.state != 'latched'",
                           timeout=10000)
    # the robot controller gone: what to check, not "[Errno 111]"
    info["sim"].stop()
    page.wait_for_function(f"({main})('robot-status').includes('refuses the connection')", timeout=20000)
    said = page.evaluate(f"({main})('robot-status')")
    assert "Errno" not in said and "check that it is switched on" in said
    assert "Errno 111" in page.evaluate(f"({details})('robot-status')")
    page.wait_for_function(f"{js_text('history')}.includes('robot link down')")
    assert "Errno" not in page.text_content("#history")
    page.evaluate("window.scrollTo(0, 0)")
    page.screenshot(path=str(ARTIFACTS / "gui-viewer-robot-down.png"))
    # every robot text the simulator and the link produce, as the window says it (one mapping for all)
    raw = ["emergency stop: motion halted and latched; send START_UP to reset",
           "the robot is not started: send START_UP first",
           "emergency stop is latched: only START_UP (the operator's reset) releases it",
           "watchdog: motion halted and latched: send START_UP",
           "cannot connect to 127.0.0.1:5: [Errno 111] Connect call failed ('127.0.0.1', 5)",
           "link to the robot lost: connection closed by peer ('127.0.0.1', 5)",
           "[Errno 110] Connection timed out", "[Errno 113] No route to host", "[Errno 104] Connection reset by peer",
           "[Errno 5] Input/output error", "request failed: Failed to fetch — use the hardware stop"]
    for t, p in zip(raw, page.evaluate("(raw) => raw.map(plain)", raw)):
        assert not any(w in p["text"] for w in ("START_UP", "Errno", "Failed to fetch")), (t, p)
        assert p["detail"] and all(w in t for w in p["detail"].split(" · ")), (t, p)
    assert page.evaluate("plain('Robot registered: 6 of 6 rods')") == {"text": "Robot registered: 6 of 6 rods"}
    # the server gone: "new case" says so, nothing uncaught
    info["srv"].stop()
    page.wait_for_function("document.body.dataset.ws == 'closed'", timeout=15000)
    page.click("#new-case")
    page.wait_for_function(f"{js_text('plan-msg')}.includes('server unreachable — check that ctbot serve is running')")
    assert "Failed to fetch" not in page.evaluate(f"({main})('plan-msg')")
    page.click("#export")
    page.wait_for_function(f"({main})('plan-msg').includes('server unreachable')")
    assert page.errors == []
    page.close()


def test_a_new_study_is_announced_in_the_open_tabs(servers, browser):
    first, _ = _series(servers, "v17a", seed=17, n_slices=2, patient_name="FIRST^Case")
    _send(servers, first)
    cid = _case_of(servers, str(_header(first[0]).StudyInstanceUID))
    pages = [open_case_tab(browser, servers, cid) for _ in range(2)]
    for page in pages:  # each tab has looked at the cases once: what comes after is new to it
        page.wait_for_function(f"window.ctbot.state.knownCases && window.ctbot.state.knownCases.has('{cid}')")
    second, _ = _series(servers, "v17b", seed=18, n_slices=2, patient_name="SECOND^Case")
    _send(servers, second)
    cid2 = _case_of(servers, str(_header(second[0]).StudyInstanceUID))
    for page in pages:
        page.wait_for_function(f"!document.getElementById('notice').hidden && "
                               f"{js_text('notice-text')}.includes('New study from the scanner: case {cid2}')",
                               timeout=15000)
        # not switched: the tab still shows its case
        assert page.evaluate("window.ctbot.state.view.case.id") == cid
        assert "FIRST, Case" in page.text_content("#case-title")
    pages[0].screenshot(path=str(ARTIFACTS / "gui-viewer-new-study.png"))
    pages[0].click("#notice-open")
    pages[0].wait_for_function(f"window.ctbot.state.view && window.ctbot.state.view.case.id == '{cid2}'")
    pages[0].wait_for_function(f"{js_text('case-title')}.includes('SECOND, Case')")
    assert pages[0].is_hidden("#notice")
    pages[1].click("#notice-dismiss")
    assert pages[1].is_hidden("#notice") and pages[1].evaluate("window.ctbot.state.view.case.id") == cid
    for page in pages:
        assert page.errors == []
        page.close()
