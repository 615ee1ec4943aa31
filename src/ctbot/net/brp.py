"""The BRP robot protocol over OpenIGTLink, as ctbot speaks it (both sides).

BRP is the workphase protocol of the Brigham-and-Women's prostate robot modules of 3D Slicer
(ProstateBRP / SmartTemplate robot simulators). ``docs/robot-protocol.md`` has the message
tables and sequence diagrams; this module holds the names, codes and message builders
that both :mod:`ctbot.net.robot_sim` (robot side) and :mod:`ctbot.net.robot_client`
(navigation side) use, so that the two cannot drift apart.

**Frames on the wire.** Every TRANSFORM whose target is the patient (``CLB_``, ``TGT_``,
``CURRENT_POSITION``, ``REACHABLE_TARGET``) is sent in **RAS**, as 3D Slicer's OpenIGTLinkIF
reads it: ``ras_T_x = F @ lps_T_x``, ``F = diag(-1, -1, 1, 1)``. ctbot computes in LPS
(the DICOM patient frame) and converts only here, in :func:`transform_message` and
:func:`patient_transform`. ``wire_frame="LPS"`` is the documented option; such messages are
sent with header version 2 and the metadata ``coordinate_frame: LPS``, and a received
message carrying that key is read in the frame it names, whatever the default.

Navigation -> robot:

- STRING ``CMD_<id>`` with a workphase name (:class:`Command`) as the text;
- TRANSFORM ``CLB_<id>``: the registration ``patient_T_base`` (in CALIBRATION);
- TRANSFORM ``TGT_<id>``: the target ``patient_T_target`` (in TARGETING): origin at the
  point the needle tip must reach, z along the needle direction;
- GET_STATUS / GET_TRANS queries (device name = what is asked), STT_/STP_TRANS.

Robot -> navigation:

- STRING ``ACK_<id>`` echoing the command text; TRANSFORM ``ACK_<id>`` echoing a matrix;
- STATUS with the workphase name (or ``TARGET``) as device name, per phase: code 1 ok,
  13 not ready, 10 configuration error, 8 cannot be reached, 6 busy, 12 unknown command,
  14 manual mode, 2 interrupted (subcode says why), 3 emergency latched, 7 link timeout;
- TRANSFORM ``REACHABLE_TARGET`` (the target as the robot will reach it),
  TRANSFORM ``CURRENT_POSITION`` (``patient_T_guide``) and STRING ``JOINT_STATE`` (JSON)
  streamed while moving.

Examples
--------
>>> m = command_message("0007", Command.START_UP, timestamp=0.0)
>>> m.device_name, m.text
('CMD_0007', 'START_UP')
>>> parse_command(m)
('0007', <Command.START_UP: 'START_UP'>)
"""

from __future__ import annotations

import json
from enum import Enum, IntEnum

import numpy as np

from ctbot.errors import InputError
from ctbot.net.igtl import Message, QueryMessage, StatusMessage, StringMessage, TransformMessage
from ctbot.transforms import check_wire_frame, patient_to_wire, rigid_problem, wire_to_patient

__all__ = [
    "Command", "Code", "Sub", "CMD", "ACK", "CLB", "TGT",
    "CURRENT_POSITION", "REACHABLE_TARGET", "CURRENT_STATUS", "JOINT_STATE", "TARGET", "CALIBRATION_STATUS",
    "command_message", "ack_message", "status_message", "transform_message", "patient_transform", "no_data_status",
    "FRAME_KEY", "parse_command",
    "prefixed_id", "rigid_error", "joint_state_message", "parse_joint_state", "get_status", "get_transform",
]

CMD, ACK, CLB, TGT = "CMD_", "ACK_", "CLB_", "TGT_"
CURRENT_POSITION = "CURRENT_POSITION"
REACHABLE_TARGET = "REACHABLE_TARGET"
CURRENT_STATUS = "CURRENT_STATUS"
JOINT_STATE = "JOINT_STATE"
TARGET = "TARGET"  #: device name of the STATUS answering a TGT_ transform
CALIBRATION_STATUS = "CALIBRATION"


class Command(str, Enum):
    """Workphases / commands sent as the text of STRING ``CMD_<id>``."""

    START_UP = "START_UP"
    PLANNING = "PLANNING"
    CALIBRATION = "CALIBRATION"
    TARGETING = "TARGETING"
    MOVE_TO_TARGET = "MOVE_TO_TARGET"
    MANUAL = "MANUAL"
    STOP = "STOP"
    EMERGENCY = "EMERGENCY"
    RETRACT_NEEDLE = "RETRACT_NEEDLE"


class Code(IntEnum):
    """OpenIGTLink STATUS codes (``Documents/Protocol/status.md``)."""

    INVALID = 0
    OK = 1
    UNKNOWN_ERROR = 2  #: generic error: ctbot uses it for "interrupted", the subcode says why
    PANIC = 3  #: emergency
    NOT_FOUND = 4
    ACCESS_DENIED = 5
    BUSY = 6
    TIME_OUT = 7  #: time out / connection lost
    OVERFLOW = 8  #: overflow / cannot be reached
    CHECKSUM_ERROR = 9
    CONFIG_ERROR = 10
    RESOURCE_ERROR = 11
    UNKNOWN_INSTRUCTION = 12
    NOT_READY = 13
    MANUAL_MODE = 14
    DISABLED = 15
    NOT_PRESENT = 16
    UNKNOWN_VERSION = 17
    HARDWARE_FAILURE = 18
    SHUTTING_DOWN = 19


class Sub(IntEnum):
    """ctbot's device-specific STATUS subcodes."""

    NONE = 0
    NOT_STARTED = 1
    NOT_CALIBRATED = 2
    NO_TARGET = 3
    NEEDLE_INSERTED = 4
    LATCHED = 5  #: an emergency stop or fault is latched until START_UP
    UNREACHABLE = 6
    PATH = 7  #: the motion path would cross a limit or a singularity
    BAD_MATRIX = 8
    WRONG_PHASE = 9
    STOPPED = 10  #: motion interrupted by STOP
    EMERGENCY = 11  #: ... by EMERGENCY
    WATCHDOG = 12  #: ... because navigation fell silent
    LINK_LOST = 13  #: ... because the TCP connection dropped
    FAULT = 14  #: ... by a robot fault


def command_message(query_id: str, command: Command | str, **kw) -> StringMessage:
    """STRING ``CMD_<id>`` carrying a command name."""
    return StringMessage(device_name=CMD + str(query_id), text=Command(command).value, **kw)


def ack_message(query_id: str, text: str, **kw) -> StringMessage:
    """STRING ``ACK_<id>`` echoing the command text."""
    return StringMessage(device_name=ACK + str(query_id), text=text, **kw)


def status_message(device: str, code: int, message: str = "", *, subcode: int = 0, error_name: str | None = None,
                   **kw) -> StatusMessage:
    """STATUS with a readable message; ``error_name`` defaults to the code's name (<= 20 chars)."""
    name = error_name if error_name is not None else Code(code).name[:20]
    return StatusMessage(device_name=device, code=int(code), subcode=int(subcode), error_name=name,
                         status_string=message, **kw)


FRAME_KEY = "coordinate_frame"  #: header-v2 metadata key naming the frame of a TRANSFORM


def transform_message(device: str, patient_T_x, *, frame: str = "RAS", **kw) -> TransformMessage:
    """TRANSFORM ``device`` carrying ``patient_T_x`` (LPS, mm) in the wire ``frame``.

    >>> T = np.eye(4); T[:3, 3] = [18.0, -70.0, 49.0]
    >>> transform_message(TARGET, T).matrix[:3, 3].tolist()
    [-18.0, 70.0, 49.0]
    >>> m = transform_message(TARGET, T, frame="LPS")
    >>> m.matrix[:3, 3].tolist(), m.header_version, m.metadata
    ([18.0, -70.0, 49.0], 2, {'coordinate_frame': 'LPS'})
    """
    if patient_T_x is None:
        raise InputError("a TRANSFORM needs a matrix: answer 'no data' with a STATUS (code 4), not an empty body")
    frame = check_wire_frame(frame)
    if frame == "LPS":
        kw["header_version"] = 2
        kw["metadata"] = {**kw.get("metadata", {}), FRAME_KEY: "LPS"}
    return TransformMessage(device_name=device, matrix=patient_to_wire(patient_T_x, frame), **kw)


def patient_transform(msg: TransformMessage, frame: str = "RAS") -> np.ndarray | None:
    """The LPS ``patient_T_x`` a TRANSFORM carries; ``frame`` unless its metadata names one.

    None for an empty body (another peer's "no data").
    """
    if msg.matrix is None:
        return None
    named = (msg.metadata or {}).get(FRAME_KEY)
    return wire_to_patient(msg.matrix, check_wire_frame(named) if named else check_wire_frame(frame))


def no_data_status(device: str, why: str, **kw) -> StatusMessage:
    """STATUS ``device`` code 4 (not found): the answer to a query with nothing to report."""
    return status_message(device, Code.NOT_FOUND, why, **kw)


def get_status(device: str = CURRENT_STATUS, **kw) -> QueryMessage:
    """GET_STATUS query."""
    return QueryMessage(prefix="GET_", data_type="STATUS", device_name=device, **kw)


def get_transform(device: str = CURRENT_POSITION, **kw) -> QueryMessage:
    """GET_TRANS query (the reference library's type name for a TRANSFORM query)."""
    return QueryMessage(prefix="GET_", data_type="TRANSFORM", device_name=device, **kw)


def prefixed_id(device_name: str, prefix: str) -> str | None:
    """The ``<id>`` of ``<prefix><id>``, or None when the name has another prefix."""
    if device_name.startswith(prefix) and len(device_name) > len(prefix):
        return device_name[len(prefix):]
    return None


def parse_command(msg: Message) -> tuple[str, Command | str] | None:
    """``(id, Command)`` for a STRING ``CMD_<id>``; the raw text if not a known command; None
    if the message is not a command at all."""
    if not isinstance(msg, StringMessage):
        return None
    qid = prefixed_id(msg.device_name, CMD)
    if qid is None:
        return None
    try:
        return qid, Command(msg.text.strip())
    except ValueError:
        return qid, msg.text


def rigid_error(matrix) -> str | None:
    """Why a 4x4 is not a usable rigid transform (float32 wire precision), or None.

    The answer completes a sentence about the matrix: "the target <answer>".

    >>> rigid_error(np.full((4, 4), np.nan))
    'contains NaN or infinite values'
    """
    if matrix is None:
        return "is empty (no matrix)"
    why = rigid_problem(matrix, tol=1e-4)
    if why is None and np.abs(np.asarray(matrix, float)[:3, 3]).max() > 1e5:
        return "has an implausibly large translation (> 100 m)"
    return why


def joint_state_message(q, qd, *, moving: bool, phase: str, **kw) -> StringMessage:
    """STRING ``JOINT_STATE``: JSON ``{"q": [...7], "qd": [...7], "moving": bool, "phase": str}``.

    ``q`` = 5 positioner joints (rad x4, mm), needle depth (mm), needle spin (rad).
    """
    text = json.dumps({"q": [round(float(x), 9) for x in q], "qd": [round(float(x), 9) for x in qd],
                       "moving": bool(moving), "phase": phase}, separators=(",", ":"))
    return StringMessage(device_name=JOINT_STATE, text=text, **kw)


def parse_joint_state(msg: StringMessage) -> dict:
    """Inverse of :func:`joint_state_message` (arrays as numpy)."""
    d = json.loads(msg.text)
    d["q"], d["qd"] = np.asarray(d["q"], float), np.asarray(d["qd"], float)
    return d
