"""The intervention's state machine (the CT-Bot paper's Fig. 2a), persisted in the case store.

Phases, in the order of a normal intervention::

    setup → registration_scan → planning → positioning → insertion → control_scan → done

and ``emergency_stop``, reachable from every phase. The transition table
:data:`TRANSITIONS` is the whole behaviour; :func:`next_phase` applies it and refuses
anything else with the list of what the phase allows. :class:`Workflow` applies an event
to a stored case: the new phase, the case data it changes and the audit event are
written in one SQLite transaction, so after a crash the case is exactly in the last
acknowledged phase. Every phase change goes through :meth:`Workflow.apply` or
:meth:`Workflow.update_for` (the same rule, for a change written together with a
registration result); the store refuses a phase that is not in :data:`PHASES`.

Rules that matter for safety:

- ``confirm_move`` (planning → positioning) is the only way to start a motion; it needs
  an operator (the web API checks the token) and a plan that is reachable.
- After ``emergency_stop`` the only way out is ``reset`` by an operator (it releases the
  robot). The stop destroys nothing: the case's data (registration, plan, control scan) and
  record stay, and ``reset`` returns to the phase the stop interrupted
  (:func:`resume_phase`) — except a motion, ``positioning``, which returns to ``planning``:
  the move's outcome is unknown and the robot starts afresh. What the stop voids is every
  confirmation, so a plan must be confirmed again before the robot moves. A newer
  registration scan still replaces the pose as in planning, should the operator suspect
  the fiducial moved.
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
ctbot.workflow.machine.TransitionError: event 'move_done' is not allowed in phase 'planning'; allowed: plan, registered, registration_failed, keep_registration, confirm_move, emergency_stop, close
"""

from __future__ import annotations

import logging
from typing import Any

from ctbot.errors import InputError, StateError

__all__ = ["PHASES", "EVENTS", "TRANSITIONS", "MAX_RETRIES", "TransitionError", "next_phase", "allowed_events",
           "resume_phase", "retry_on_conflict", "Workflow"]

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
    ("planning", "registration_failed"): "planning",  # ... or fails: motion blocked until acknowledged
    ("planning", "keep_registration"): "planning",  # the operator saw the failure and keeps the pose
    ("planning", "confirm_move"): "positioning",
    ("positioning", "move_done"): "insertion",
    ("positioning", "move_failed"): "planning",
    ("positioning", "cancel"): "planning",
    ("insertion", "begin_control"): "control_scan",
    ("insertion", "control_measured"): "control_scan",
    ("control_scan", "control_measured"): "control_scan",
    ("control_scan", "accept"): "done",
    ("control_scan", "replan"): "planning",
    ("emergency_stop", "reset"): "planning",  # in fact resume_phase(case): the phase the stop interrupted
}
for _p in PHASES:
    TRANSITIONS[(_p, "emergency_stop")] = "emergency_stop"
    if _p not in ("positioning", "emergency_stop"):
        TRANSITIONS[(_p, "close")] = "done" if _p == "done" else _p

EVENTS = tuple(sorted({e for _, e in TRANSITIONS}))

#: events that only an authenticated operator may apply (the web API enforces it)
OPERATOR_EVENTS = frozenset({"begin_scan", "plan", "confirm_move", "cancel", "begin_control", "accept", "replan",
                             "reset", "close", "keep_registration"})

#: how many times a change that lost an optimistic-concurrency race is decided again
MAX_RETRIES = 5


class TransitionError(StateError):
    """An event that the current phase does not allow."""


def retry_on_conflict(fn, what: str, *, retry: bool = True):
    """``fn()``, decided again when it loses an optimistic-concurrency race (``ConflictError``).

    After :data:`MAX_RETRIES` lost races the conflict is logged and raised: a change is
    never dropped silently.
    """
    from ctbot.workflow.store import ConflictError

    for attempt in range(MAX_RETRIES if retry else 1):
        try:
            return fn()
        except ConflictError as e:
            if not retry:
                raise
            last = e
    log.error("%s: gave up after %d concurrent changes (%s)", what, MAX_RETRIES, last)
    raise ConflictError(f"{what}: not applied, the case changed {MAX_RETRIES} times meanwhile; retry") from last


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


def resume_phase(case: dict) -> str:
    """The phase ``reset`` returns a case in ``emergency_stop`` to: the one the stop interrupted.

    A stopped motion (``positioning``) returns to ``planning``; a case without a
    registration returns to ``registration_scan``, one with a registration never to before
    ``planning``. Case data written by a stop before this rule (no ``stopped_in``): ``planning``.

    >>> reg = {"status": "ok"}
    >>> resume_phase({"phase": "emergency_stop", "data": {"stopped_in": "positioning", "registration": reg}})
    'planning'
    >>> resume_phase({"phase": "emergency_stop", "data": {"stopped_in": "control_scan", "registration": reg}})
    'control_scan'
    >>> resume_phase({"phase": "emergency_stop", "data": {"stopped_in": "planning", "registration": None}})
    'registration_scan'
    """
    data = case.get("data") or {}
    was = data.get("stopped_in")
    if was not in PHASES or was in ("emergency_stop", "positioning"):
        was = "planning"
    if not data.get("registration"):
        return "setup" if was == "setup" else "registration_scan"
    return "planning" if was in ("setup", "registration_scan") else was


class Workflow:
    """Applies workflow events to cases in a :class:`~ctbot.workflow.store.CaseStore`.

    Parameters
    ----------
    store : CaseStore
    """

    def __init__(self, store):
        self.store = store

    @staticmethod
    def update_for(case: dict, event: str, payload: dict | None = None, *, actor: str = "system",
                   data: dict | None = None, expected_version: int | None = None) -> dict:
        """The store update (keyword arguments of ``CaseStore.update_case``) that applies ``event``.

        For a transition written in the same transaction as something else (a
        registration result). Raises :class:`TransitionError` if the phase does not allow it.
        """
        if case["closed"] and event != "emergency_stop":
            raise TransitionError(f"case {case['id']} is closed; it accepts no event but emergency_stop")
        to = next_phase(case["phase"], event)
        if event == "emergency_stop" and case["phase"] != "emergency_stop":
            data = {**(data or {}), "stopped_in": case["phase"]}  # what reset returns to (resume_phase)
        if event == "reset":
            to = resume_phase(case)
            data = {**(data or {}), "stopped_in": None}
        ev_payload = {"event": event, "from": case["phase"], "to": to, **(payload or {})}
        return dict(expected_version=case["version"] if expected_version is None else expected_version, phase=to,
                    data=data, closed=True if event == "close" else None, event=("transition", ev_payload, actor))

    def apply(self, case_id: str, event: str, payload: dict | None = None, *, actor: str = "system",
              data: dict | None = None, expected_version: int | None = None) -> tuple[dict, dict]:
        """Apply ``event`` to a case; returns ``(case, audit_event)``.

        The phase change, ``data`` (merged into the case's data) and the audit event
        ``transition`` (payload: from, to, event, and ``payload``) are one transaction.
        A closed case accepts nothing but ``emergency_stop``. Without ``expected_version``
        a lost race is decided again on the new state, up to :data:`MAX_RETRIES` times.
        """
        return retry_on_conflict(
            lambda: self.store.update_case(case_id, **self.update_for(
                self.store.case(case_id), event, payload, actor=actor, data=data, expected_version=expected_version)),
            f"case {case_id}: event {event!r}", retry=expected_version is None)

    def phase(self, case_id: str) -> str:
        return self.store.case(case_id)["phase"]

    def describe(self, case_id: str) -> dict[str, Any]:
        case = self.store.case(case_id)
        return {"phase": case["phase"], "version": case["version"], "allowed": allowed_events(case["phase"])}
