"""3D Slicer interop: .tfm against SimpleITK, markups against the schema's fields, IGTL over a socket."""

import json
import socket
import threading

import numpy as np
import pytest

from ctbot.errors import InputError
from ctbot.net import igtl
from ctbot.net.slicer_igtl import igtl_messages_for_plan, send_igtl
from ctbot.planning.slicer import (LPS_TO_RAS, MARKUPS_SCHEMA, plan_markups, read_itk_transform, spots_markups,
                                   write_itk_transform, write_markups)
from ctbot.planning.trajectory import plan_trajectory

sitk = pytest.importorskip("SimpleITK")


def _pose(rigid):
    return rigid(np.random.default_rng(2), 80.0)


def test_tfm_is_itk_resampling_convention_lps(tmp_path, rigid):
    P_F = _pose(rigid)
    path = tmp_path / "reg.tfm"
    write_itk_transform(path, P_F)
    tx = sitk.ReadTransform(str(path))
    # ITK maps fixed (patient) points to moving (fid) points: the inverse of patient_T_fid
    p_fid = np.array([12.0, -7.0, 33.0])
    p_patient = (P_F @ np.r_[p_fid, 1])[:3]
    np.testing.assert_allclose(tx.TransformPoint(p_patient.tolist()), p_fid, atol=1e-9)
    np.testing.assert_allclose(read_itk_transform(path), P_F, atol=1e-12)


def test_reader_accepts_simpleitk_files_with_a_centre(tmp_path, rigid):
    P_F = _pose(rigid)
    inv = np.linalg.inv(P_F)
    a = sitk.AffineTransform(3)
    centre = np.array([5.0, -3.0, 9.0])
    a.SetCenter(centre.tolist())
    a.SetMatrix(inv[:3, :3].reshape(-1).tolist())
    # with a centre c, x -> A (x - c) + c + t; choose t so that the map is inv
    a.SetTranslation((inv[:3, 3] - centre + inv[:3, :3] @ centre).tolist())
    path = tmp_path / "sitk.tfm"
    sitk.WriteTransform(a, str(path))
    np.testing.assert_allclose(read_itk_transform(path), P_F, atol=1e-9)


def test_tfm_validation(tmp_path):
    with pytest.raises(InputError, match=r"`patient_T_fid` must be a rigid transform"):
        write_itk_transform(tmp_path / "x.tfm", np.diag([2.0, 1, 1, 1]))
    bad = tmp_path / "bad.tfm"
    bad.write_text("#Insight Transform File V1.0\nTransform: BSplineTransform_double_3_3\nParameters: 1\n")
    with pytest.raises(InputError, match=r"expected an AffineTransform_double_3_3"):
        read_itk_transform(bad)


def _check_markup_against_schema(doc):
    # the fields and enumerations of Slicer's markups-schema-v1.0.3.json
    assert set(doc) >= {"@schema", "markups"} and doc["@schema"] == MARKUPS_SCHEMA
    for m in doc["markups"]:
        assert m["type"] in {"Fiducial", "Line", "Angle", "Curve", "ClosedCurve", "Plane", "ROI"}
        assert m["coordinateSystem"] in {"LPS", "RAS"} and m["coordinateUnits"] in {"mm", "um"}
        assert isinstance(m["name"], str) and isinstance(m["locked"], bool)
        for cp in m["controlPoints"]:
            assert isinstance(cp["id"], str) and isinstance(cp["label"], str)
            assert len(cp["position"]) == 3 and all(isinstance(v, float) for v in cp["position"])
            assert len(cp["orientation"]) == 9
            assert cp["positionStatus"] in {"undefined", "preview", "defined"}
            for k in ("selected", "locked", "visibility"):
                assert isinstance(cp[k], bool)


def test_plan_and_spots_markups(tmp_path):
    cov = np.diag([1e-6] * 3 + [0.01] * 3)
    plan = plan_trajectory([0.0, 0, 0], [5.0, 3, 80], np.eye(4), cov, base_T_fid=np.eye(4))
    path = tmp_path / "plan.mrk.json"
    write_markups(path, plan_markups(plan) + spots_markups([[1.0, 2, 3], [4.0, 5, 6]], ["a", "b"]))
    doc = json.loads(path.read_text())
    _check_markup_against_schema(doc)
    kinds = [m["type"] for m in doc["markups"]]
    assert kinds == ["Fiducial", "Line", "Fiducial"]
    line = doc["markups"][1]
    assert line["coordinateSystem"] == "LPS"
    np.testing.assert_allclose([cp["position"] for cp in line["controlPoints"]], [[0, 0, 0], [5, 3, 80]])
    assert [cp["label"] for cp in doc["markups"][2]["controlPoints"]] == ["a", "b"]
    with pytest.raises(InputError, match=r"`labels` must have 2 entries, got 1"):
        spots_markups([[1.0, 2, 3], [4.0, 5, 6]], ["a"])


def test_igtl_over_a_real_socket(rigid):
    P_F = _pose(rigid)
    cov = np.diag([1e-6] * 3 + [0.01] * 3)
    plan = plan_trajectory([0.0, 0, 0], [5.0, 3, 80], np.eye(4), cov, base_T_fid=np.eye(4))
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    got = bytearray()

    def serve():
        conn, _ = srv.accept()
        with conn:
            while chunk := conn.recv(65536):
                got.extend(chunk)

    th = threading.Thread(target=serve)
    th.start()
    n = send_igtl("127.0.0.1", srv.getsockname()[1], igtl_messages_for_plan(P_F, plan))
    th.join(5)
    srv.close()
    assert n == len(got)
    msgs = igtl.MessageReader().feed(bytes(got))
    names = [m.device_name for m in msgs]
    assert names == ["ctbot_Registration", "ctbot_Guide", "ctbot_Plan"]
    # CONVENTIONS.md: ras_T_fid = F @ lps_T_fid (as the robot link's CLB_/TGT_): a point of the fiducial
    # lands at the RAS of its patient position (F @ T @ F would not: it mirrors the model)
    np.testing.assert_allclose(msgs[0].matrix, LPS_TO_RAS @ P_F, atol=1e-4)  # float32 on the wire
    p_fid = np.array([10.0, 20.0, 30.0, 1.0])
    np.testing.assert_allclose(msgs[0].matrix @ p_fid, LPS_TO_RAS @ (P_F @ p_fid), atol=1e-3)
    np.testing.assert_allclose(msgs[1].matrix[:3, 3], (LPS_TO_RAS @ plan.patient_T_guide)[:3, 3], atol=1e-3)
    # the robot link (BRP TGT_/CURRENT_POSITION) and `ctbot plan --igtl` put the same pose on the wire
    from ctbot.net import brp

    same = brp.transform_message("ctbot_Guide", plan.patient_T_guide, timestamp=0.0)
    sent = igtl_messages_for_plan(P_F, plan)[1]
    sent.timestamp = 0.0
    assert igtl.encode(same) == igtl.encode(sent)
    pts = {p.name: np.array(p.position) for p in msgs[2].points}
    np.testing.assert_allclose(pts["target"], [-5.0, -3.0, 80.0], atol=1e-5)  # RAS: x, y flipped
    with pytest.raises(igtl.ConnectionClosed, match="cannot send OpenIGTLink messages"):
        send_igtl("127.0.0.1", _free_port(), igtl_messages_for_plan(P_F))


def _free_port():
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p
