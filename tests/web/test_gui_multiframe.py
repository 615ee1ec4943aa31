"""An Enhanced CT multi-frame image in the GUI (real Chromium, real servers, dcmtk storescu).

Every frame is registered by the server; the viewer steps through the frames of the
instance, shows each frame's own registration, and a point picked on a frame is placed
with that frame's geometry (the plan the server computes uses it too).
"""

import os
import shutil

import numpy as np
import pytest
from pydicom.sequence import Sequence

from ..imaging.test_dicom import _item, enhanced_ct_header
from .conftest import CHROMIUM

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(not os.path.exists(CHROMIUM), reason="Debian chromium not installed"),
              pytest.mark.skipif(shutil.which("storescu") is None, reason="dcmtk not installed")]


def enhanced_ct(slices, path):
    """Write CTSlices (same size, spacing and orientation) as one Enhanced CT Image Storage file."""
    first = slices[0]
    ds = enhanced_ct_header()
    ds.PatientID, ds.PatientName, ds.Modality, ds.InstanceNumber = "CTBOT-MF", "CTBOT^MULTIFRAME", "CT", 1
    ds.NumberOfFrames = len(slices)
    ds.Rows, ds.Columns = first.shape
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 12, 11, 0
    ds.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL", "NONE"]
    T = first.patient_T_slice
    iop = np.concatenate([T[:3, 0], T[:3, 1]])
    ds.SharedFunctionalGroupsSequence = Sequence([_item(
        PixelMeasuresSequence=Sequence([_item(PixelSpacing=[f"{v:.10g}" for v in first.pixel_spacing],
                                              SliceThickness=f"{first.slice_thickness:.6g}")]),
        PlaneOrientationSequence=Sequence([_item(ImageOrientationPatient=[f"{v:.12g}" for v in iop])]),
        PixelValueTransformationSequence=Sequence([_item(RescaleSlope="1", RescaleIntercept="-1024",
                                                         RescaleType="HU")]))])
    ds.PerFrameFunctionalGroupsSequence = Sequence([_item(
        PlanePositionSequence=Sequence([_item(ImagePositionPatient=[f"{v:.10g}" for v in s.patient_T_slice[:3, 3]])]),
        FrameContentSequence=Sequence([_item(InStackPositionNumber=k + 1)])) for k, s in enumerate(slices)])
    stored = np.stack([np.clip(np.rint(s.pixels + 1024), 0, 4095) for s in slices]).astype(np.uint16)
    ds.PixelData = stored.tobytes()
    ds.save_as(path, enforce_file_format=True)
    return path


def test_gui_steps_through_the_frames_of_an_enhanced_image(servers, browser, tmp_path):
    from ctbot.cli.demo import SCAN, scene
    from ctbot.imaging.dicom import read_slices
    from ctbot.imaging.simulate import simulate_series
    from ctbot.net.dicom_scp import send_files

    sc = scene(4)
    vol = simulate_series(sc["design"], sc["patient_T_fid"], n_slices=3, spacing_mm=2.5, seed=4, n_blobs=2,
                          supersample=2, patient_T_slice=sc["patient_T_slice"], **SCAN)
    path = enhanced_ct([ct for ct, _ in vol], tmp_path / "enhanced.dcm")
    frames = read_slices(path)
    assert len(frames) == 3
    assert send_files([path], servers["dicom_host"], servers["dicom_port"]) == [0]

    page = browser.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(servers["gui"])
    try:
        page.wait_for_function("document.getElementById('reg-status').textContent.includes('Robot registered')",
                               timeout=60000)
    except Exception:
        pytest.fail(f"no registration shown; page errors: {errors}; status: {page.text_content('#reg-status')}")
    reg_frame = page.evaluate("window.ctbot.state.view.case.data.registration.frame")
    assert reg_frame in (0, 1, 2)
    # the viewer opens the registered frame, with that frame's overlay
    try:
        page.wait_for_function(f"document.getElementById('slice-info').textContent.includes('frame {reg_frame + 1}/3')")
    except Exception:
        pytest.fail(f"registered frame {reg_frame} not shown: {page.text_content('#slice-info')!r}; errors {errors}")
    info = page.text_content("#slice-info")
    assert " ok (" in info and "rods)" in info

    def shown():
        return page.evaluate("(() => { const s = window.ctbot.state; const it = s.cache.get("
                             "s.series[s.idx].sop_uid + '#' + s.frame); return [s.frame, it.meta.frame, "
                             "it.meta.patient_T_slice[2][3], it.meta.registration && it.meta.registration.status]; })()")

    # step to the first frame, then through all three: each is its own slice, at its own z
    page.evaluate("window.ctbot.show(0, 0)")
    page.wait_for_function("document.getElementById('slice-info').textContent.includes('frame 1/3')")
    seen = []
    for k in range(3):
        f, meta_frame, z, status = shown()
        assert f == meta_frame == k
        assert z == pytest.approx(frames[k].patient_T_slice[2, 3], abs=1e-6)
        assert status == "ok"  # every frame cuts the fiducial and was registered
        seen.append(z)
        if k < 2:
            page.keyboard.press("ArrowDown")
            page.wait_for_function(f"document.getElementById('slice-info').textContent.includes('frame {k + 2}/3')")
    assert np.all(np.diff(seen) != 0)
    page.keyboard.press("ArrowDown")  # past the last frame of the last image: stays
    page.wait_for_timeout(200)
    assert shown()[0] == 2
    page.keyboard.press("ArrowUp")
    page.wait_for_function("document.getElementById('slice-info').textContent.includes('frame 2/3')")

    # a pick on frame 3 is placed with frame 3's geometry, by the GUI and by the server
    page.evaluate("window.ctbot.show(0, 2)")
    page.wait_for_function("document.getElementById('slice-info').textContent.includes('frame 3/3')")
    page.check("input[name=pick][value=entry]")
    x, y = page.evaluate("window.ctbot.rcToClient(100.0, 120.0)")
    page.mouse.click(x, y)
    pick = page.evaluate("window.ctbot.state.picks.entry")
    assert pick["frame"] == 2
    np.testing.assert_allclose(pick["patient"], frames[2].rc_to_patient([[pick["row"], pick["col"]]])[0], atol=1e-6)
    # the server places it with the same frame: plan from it (entry on frame 3, target on frame 1)
    plan = page.evaluate(
        "(async (b) => { const s = window.ctbot.state; const r = await fetch(`/api/cases/${s.caseId}/plan`, {method: 'POST',"
        " headers: {'Authorization': 'Bearer ' + s.token, 'Content-Type': 'application/json'}, body: JSON.stringify(b)});"
        " return await r.json(); })",
        {"entry": {"sop_instance_uid": pick["sop_instance_uid"], "frame": 2, "row": pick["row"], "col": pick["col"]},
         "target": {"sop_instance_uid": pick["sop_instance_uid"], "frame": 0, "row": 160.0, "col": 160.0}})
    assert errors == []
    np.testing.assert_allclose(plan["entry_patient"], pick["patient"], atol=1e-3)  # the plan keeps 0.1 µm
    np.testing.assert_allclose(plan["target_patient"], frames[0].rc_to_patient([[160.0, 160.0]])[0], atol=1e-3)
    assert abs(plan["entry_patient"][2] - plan["target_patient"][2]) == pytest.approx(5.0, abs=1e-3)  # 2 frames apart
