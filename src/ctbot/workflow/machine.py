"""The intervention's state machine (the CT-Bot paper's Fig. 2a), persisted in the case store.

Phases, in the order of a normal intervention::

    setup → registration_scan → planning → positioning → insertion → control_scan → done

and ``emergency_stop``, reachable from every phase. The transition table
:data:`TRANSITIONS` is the whole behaviour; :func:`next_phase` applies it and refuses
anything else with the list of what the phase allows. :class:`Workflow` applies an event
to a stored case: the new phase, the case data it changes and the audit event are
written in one SQLite transaction, so after a crash the case is exactly in the last
acknowledged phase.

Rules that matter for safety:

- ``confirm_move`` (planning → positioning) is the only way to start a motion; it needs
  an operator (the web API checks the token) and a plan that is reachable.
- After ``emergency_stop`` the only way out is ``reset`` by an operator, which leads to
  ``registration_scan``: the fiducial may have moved, so a new registration scan is
  required before planning again.
- A restart never re-sends a motion: a case found in ``positioning`` stays there and the
  operator sees that the move's outcome is unknown (see ``docs/server.md``).

Examples
--------
>>> next_phase("setup", "registered")
'planning'
>>> next_phase("done", "emergency_stop")
'emergency_stop'
>>> next_phase("planning", "move_done")
Traceback (most recent call last):
...
ctbot.workflow.machine.TransitionError: event 'move_done' is not allowed in phase 'planning'; allowed: plan, registered, confirm_move, emergency_stop, close
"""

from __future__ import annotations

import logging
from typing import Any

from ctbot.errors import InputError

__all__ = ["PHASES", "EVENTS", "TRANSITIONS", "TransitionError", "next_phase", "allowed_events", "Workflow"]

log = logging.getLogger(__name__)

PHASES = ("setup", "registration_scan", "planning", "positioning", "insertion", "control_scan", "done",
          "emergency_stop")

#: (phase, event) -> next phase. ``emergency_stop`` is added for every phase below.
TRANSITIONS: dict[tuple[str, str], str] = {
    ("setup", "begin_scan"): "registration_scan",
    ("setup", "registered"): "planning",
    ("setup", "registration_failed"): "registration_scan",
    ("registration_scan", "registered"): "planning",
    ("registration_scan", "registration_failed"): "registration_scan",
    ("planning", "plan"): "planning",
    ("planning", "registered"): "planning",  # a newer registration scan replaces the pose
    ("planning", "confirm_move"): "positioning",
    ("positioning", "move_done"): "insertion",
    ("positioning", "move_failed"): "planning",
    ("positioning", "cancel"): "planning",
    ("insertion", "begin_control"): "control_scan",
    ("insertion", "control_measured"): "control_scan",
    ("control_scan", "control_measured"): "control_scan",
    ("control_scan", "accept"): "done",
    ("control_scan", "replan"): "planning",
    ("emergency_stop", "reset"): "registration_scan",
}
for _p in PHASES:
    TRANSITIONS[(_p, "emergency_stop")] = "emergency_stop"
    if _p not in ("positioning", "emergency_stop"):
        TRANSITIONS[(_p, "close")] = "done" if _p == "done" else _p

EVENTS = tuple(sorted({e for _, e in TRANSITIONS}))

#: events that only an authenticated operator may apply (the web API enforces it)
OPERATOR_EVENTS = frozenset({"begin_scan", "plan", "confirm_move", "cancel", "begin_control", "accept", "replan",
                             "reset", "close"})


class TransitionError(InputError):
    """An event that the current phase does not allow."""


def allowed_events(phase: str) -> list[str]:
    """Events allowed in ``phase``, in table order.

    >>> allowed_events("emergency_stop")
    ['reset', 'emergency_stop']
    """
    if phase not in PHASES:
        raise InputError(f"unknown phase {phase!r}; phases are {', '.join(PHASES)}")
    return [e for (p, e) in TRANSITIONS if p == phase]


def next_phase(phase: str, event: str) -> str:
    """The phase after ``event`` in ``phase``; :class:`TransitionError` if not allowed."""
    if phase not in PHASES:
        raise InputError(f"unknown phase {phase!r}; phases are {', '.join(PHASES)}")
    if event not in EVENTS:
        raise InputError(f"unknown workflow event {event!r}; events are {', '.join(EVENTS)}")
    try:
        return TRANSITIONS[(phase, event)]
    except KeyError:
        raise TransitionError(f"event {event!r} is not allowed in phase {phase!r}; allowed: "
                              f"{', '.join(allowed_events(phase))}") from None


class Workflow:
    """Applies workflow events to cases in a :class:`~ctbot.workflow.store.CaseStore`.

    Parameters
    ----------
    store : CaseStore
    """

    def __init__(self, store):
        self.store = store

    def apply(self, case_id: str, event: str, payload: dict | None = None, *, actor: str = "system",
              data: dict | None = None, expected_version: int | None = None) -> tuple[dict, dict]:
        """Apply ``event`` to a case; returns ``(case, audit_event)``.

        The phase change, ``data`` (merged into the case's data) and the audit event
        ``transition`` (payload: from, to, event, and ``payload``) are one transaction.
        A closed case accepts nothing but ``emergency_stop``.
        """
        payload = dict(payload or {})
        # loop on version conflicts caused by concurrent writers when no version was given
        for _ in range(5):
            case = self.store.case(case_id)
            if case["closed"] and event != "emergency_stop":
                raise TransitionError(f"case {case_id} is closed; it accepts no event but emergency_stop")
            to = next_phase(case["phase"], event)
            version = case["version"] if expected_version is None else expected_version
            ev_payload = {"event": event, "from": case["phase"], "to": to, **payload}
            try:
                return self.store.update_case(case_id, expected_version=version, phase=to, data=data,
                                              closed=True if event == "close" else None,
                                              event=("transition", ev_payload, actor))
            except Exception as e:  # ConflictError: retry only if the caller gave no version
                from ctbot.workflow.store import ConflictError

                if isinstance(e, ConflictError) and expected_version is None:
                    continue
                raise
        raise TransitionError(f"case {case_id}: too many concurrent changes, event {event!r} not applied")

    def phase(self, case_id: str) -> str:
        return self.store.case(case_id)["phase"]

    def describe(self, case_id: str) -> dict[str, Any]:
        case = self.store.case(case_id)
        return {"phase": case["phase"], "version": case["version"], "allowed": allowed_events(case["phase"])}
