"""3D Slicer over OpenIGTLink: the registration and the plan as messages, sent over TCP.

The registration as a TRANSFORM message and the plan as a POINT message (entry, target),
in RAS — Slicer's OpenIGTLinkIF reads them so — with the one conversion every ctbot edge
uses (:func:`ctbot.transforms.patient_to_wire`: ``ras_T_fid = F @ lps_T_fid``, so a model
in ``fid`` coordinates under the transform node lands on the rods, exactly as the robot
link's ``CLB_``/``TGT_`` do), over a real TCP socket with the project's codec
(:mod:`ctbot.net.igtl`). Files for Slicer (``.tfm``, ``.mrk.json``) are in
:mod:`ctbot.planning.slicer`; this module is the network side, above planning.
"""

from __future__ import annotations

import logging
import socket

import numpy as np

from ctbot.errors import InputError
from ctbot.net import igtl
from ctbot.transforms import LPS_TO_RAS, as_rigid, patient_to_wire

__all__ = ["igtl_messages_for_plan", "send_igtl"]

log = logging.getLogger(__name__)


def igtl_messages_for_plan(patient_T_fid, plan=None, *, device_prefix: str = "ctbot") -> list:
    """OpenIGTLink messages for Slicer: the registration (TRANSFORM) and the plan (POINT), in RAS.

    The TRANSFORM ``<prefix>_Registration`` carries ``patient_T_fid`` in RAS (its "to
    parent" transform in Slicer); with a plan, TRANSFORM ``<prefix>_Guide`` carries
    ``patient_T_guide`` and POINT ``<prefix>_Plan`` the entry and the target.
    """
    T = as_rigid(patient_T_fid, "patient_T_fid")
    msgs = [igtl.TransformMessage(device_name=f"{device_prefix}_Registration", matrix=patient_to_wire(T, "RAS"))]
    if plan is not None:
        if np.all(np.isfinite(plan.patient_T_guide)):
            msgs.append(igtl.TransformMessage(device_name=f"{device_prefix}_Guide",
                                              matrix=patient_to_wire(plan.patient_T_guide, "RAS")))
        ras = lambda p: tuple(float(v) for v in (LPS_TO_RAS[:3, :3] @ p))  # noqa: E731
        els = [igtl.PointElement(name="entry", group="ctbot", rgba=(50, 230, 50, 255), position=ras(plan.entry_patient),
                                 diameter=3.0, owner=f"{device_prefix}_Registration"),
               igtl.PointElement(name="target", group="ctbot", rgba=(230, 50, 50, 255),
                                 position=ras(plan.target_patient), diameter=3.0,
                                 owner=f"{device_prefix}_Registration")]
        msgs.append(igtl.PointMessage(device_name=f"{device_prefix}_Plan", points=els))
    return msgs


def send_igtl(host: str, port: int, messages, *, timeout_s: float = 5.0) -> int:
    """Send OpenIGTLink messages to a server (e.g. Slicer's OpenIGTLinkIF) over TCP.

    Returns the number of bytes sent. Raises :class:`~ctbot.errors.InputError` on a bad
    port and :class:`ctbot.net.igtl.ConnectionClosed` (a ``ConnectionError``) when the
    connection cannot be made or breaks.
    """
    if not (isinstance(port, int) and 0 < port < 65536):
        raise InputError(f"`port` must be an integer in 1..65535, got {port!r}")
    data = b"".join(igtl.encode(m) for m in messages)
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.sendall(data)
    except OSError as e:
        raise igtl.ConnectionClosed(f"cannot send OpenIGTLink messages to {host}:{port}: {e}") from None
    return len(data)
