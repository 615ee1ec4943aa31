"""The robot session: one supervised link to the robot, in its own asyncio loop thread.

:class:`RobotLink` owns the connection to the robot (a
:class:`~ctbot.net.robot_client.RobotClient`, injected as a ``connect`` coroutine so that
``workflow`` imports nothing from ``net``). It runs in a dedicated event-loop thread so
that nothing the web server or the DICOM SCP does can delay the client's keepalive (the
robot halts when navigation falls silent during a motion).

Link semantics, stated once (``docs/safety.md``, ``docs/robot-protocol.md``):

- A supervisor task connects, and reconnects by itself after any loss, with exponential
  backoff (``backoff_s``: 0.25 s doubling to 5 s). Every change is reported to
  ``on_event("connection", {...})``.
- While the link is down the robot's state is **unknown** (:attr:`state` ``"unknown"``):
  nothing about its position or motion is shown as current, and no motion can start (the
  move sequence needs a connected client: :meth:`client_or_raise`).
- The client's keepalive (GET_STATUS ``KEEPALIVE``, 20 per second) is answered by the
  robot's overall STATUS; the link turns it into :attr:`state` (``idle``, ``moving``,
  ``not started``, ``latched``) and reports each change as ``on_event("state", {...})``.
- ``on_connected(client)`` (a coroutine) runs first on every new connection, before the
  link is reported up: the navigator uses it to re-send an emergency stop the robot never
  acknowledged.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import math
import threading
import time
from typing import Any, Callable

import numpy as np

from ctbot.errors import CtbotError, RobotFault

__all__ = ["RobotLink", "joints_json", "robot_state_of"]

log = logging.getLogger(__name__)

#: STATUS codes of the robot's overall state that mean a stop is latched (BRP, docs/robot-protocol.md)
_LATCHED_CODES = {3: "emergency stop", 7: "watchdog or link loss", 18: "fault"}


def robot_state_of(status) -> tuple[str, str]:
    """``(state, text)`` from the robot's STATUS answer to GET_STATUS (or None: unknown).

    >>> from types import SimpleNamespace as S
    >>> robot_state_of(S(code=3, status_string="emergency stop: latched, send START_UP"))[0]
    'latched'
    >>> robot_state_of(S(code=1, status_string="idle, calibrated"))[0], robot_state_of(None)[0]
    ('idle', 'unknown')
    """
    if status is None:
        return "unknown", ""
    text = str(status.status_string)
    if status.code in _LATCHED_CODES:
        return "latched", text
    if status.code == 13:
        return "not started", text
    if status.code == 1:
        return ("moving" if text.startswith("moving") else "idle"), text
    return "fault", text


def joints_json(j: dict | None) -> dict | None:
    """The robot's JOINT_STATE for the GUI: degrees and mm, rounded."""
    if not j:
        return None
    q = np.asarray(j.get("q", []), float)
    return {"theta_deg": [round(math.degrees(float(x)), 3) for x in q[:4]],
            "extension_mm": round(float(q[4]), 3) if len(q) > 4 else None,
            "needle_depth_mm": round(float(q[5]), 3) if len(q) > 5 else None,
            "moving": bool(j.get("moving")), "phase": j.get("phase")}


class RobotLink:
    """A supervised, self-reconnecting robot connection on its own event-loop thread.

    Parameters
    ----------
    connect : async callable () -> RobotClient
        E.g. ``lambda: RobotClient.connect(host, port)``.
    on_event : callable(kind: str, payload: dict)
        ``connection`` (``connected``, ``error``), ``state`` (``state``, ``text``) and
        ``position`` (no payload: the client holds the pose and joints; at most 10 per
        second) events, called on the link's thread.
    on_connected : async callable (client), optional
        Runs on every new connection before it is reported up.
    backoff_s : (first, max)
        Reconnection delays: ``first``, doubling up to ``max`` seconds.
    """

    def __init__(self, connect: Callable, on_event: Callable[[str, dict], None], *,
                 on_connected: Callable | None = None, backoff_s: tuple[float, float] = (0.25, 5.0)):
        self._connect = connect
        self._on_event = on_event
        self._on_connected = on_connected
        self.backoff_s = backoff_s
        self.client = None
        self.last_error: str | None = None
        self.state, self.state_text = "unknown", ""
        self.attempts = 0  #: connection attempts since the link was last up
        self._closing = False
        self._up = threading.Event()
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._run_loop, name="robot-link", daemon=True)
        self._thread.start()
        self._supervisor: concurrent.futures.Future | None = None

    def _run_loop(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_forever()

    def start(self) -> "RobotLink":
        """Start the supervisor (connects now, reconnects after any loss)."""
        if self._supervisor is None:
            self._supervisor = self.submit(self._supervise())
        return self

    def submit(self, coro) -> concurrent.futures.Future:
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def call(self, coro, timeout: float | None = 30.0):
        return self.submit(coro).result(timeout)

    @property
    def connected(self) -> bool:
        c = self.client
        return c is not None and c.failure is None

    def wait_connected(self, timeout: float) -> bool:
        """Block until the link is up (tests, scripts)."""
        return self._up.wait(timeout)

    def client_or_raise(self):
        """The connected client, or :class:`RobotFault` saying the link is down (never connects itself)."""
        c = self.client
        if c is None or c.failure is not None:
            raise RobotFault("the robot is not connected" + (f" ({self.last_error})" if self.last_error else "")
                             + "; the link reconnects by itself")
        return c

    # ------------------------------------------------------------------ supervisor

    def _set_state(self, state: str, text: str = "") -> None:
        if (state, text) != (self.state, self.state_text):
            self.state, self.state_text = state, text
            self._on_event("state", {"state": state, "text": text})

    async def _supervise(self) -> None:
        delay = self.backoff_s[0]
        while not self._closing:
            try:
                self.attempts += 1
                client = await self._connect()
            except (OSError, CtbotError) as e:
                err = f"cannot connect to the robot: {e}"
                if err != self.last_error:
                    log.warning("%s (retrying every %.2g-%.2g s)", err, *self.backoff_s)
                    self.last_error = err
                    self._on_event("connection", {"connected": False, "error": err, "attempts": self.attempts})
                await asyncio.sleep(delay)
                delay = min(2 * delay, self.backoff_s[1])
                continue
            try:
                if self._on_connected is not None:
                    await self._on_connected(client)
            except Exception as e:  # noqa: BLE001 - the hook failed: this connection cannot be trusted
                log.error("robot connection set-up failed: %s", e)
                await client.close()
                self.last_error = f"connection set-up failed: {e}"
                await asyncio.sleep(delay)
                continue
            self.client, self.last_error, self.attempts, delay = client, None, 0, self.backoff_s[0]
            self._up.set()
            self._on_event("connection", {"connected": True})
            await self._watch(client)  # returns when the link is lost
            self._up.clear()
            self._set_state("unknown")
            self.last_error = f"link to the robot lost: {client.failure}"
            self._on_event("connection", {"connected": False, "error": self.last_error})
            try:
                await client.close()
            except Exception:  # noqa: BLE001 - the old link is dead anyway
                pass

    async def _watch(self, client) -> None:
        """Positions (10 Hz) and state changes until the client fails."""
        q = client.subscribe(maxsize=50)
        last = 0.0
        try:
            while client.failure is None and not self._closing:
                self._set_state(*robot_state_of(client.state))
                try:
                    await asyncio.wait_for(q.get(), 0.1)
                except asyncio.TimeoutError:
                    continue
                now = time.monotonic()
                if now - last >= 0.1:  # 10 Hz to the GUI is plenty
                    last = now
                    self._on_event("position", {})
        finally:
            client.unsubscribe(q)

    # ------------------------------------------------------------------ shutdown

    def close(self) -> None:
        self._closing = True

        async def _close() -> None:
            me = asyncio.current_task()
            tasks = [t for t in asyncio.all_tasks() if t is not me]
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if self.client is not None:
                await self.client.close()

        try:
            self.call(_close(), timeout=5.0)
        except Exception:  # noqa: BLE001 - best effort at shutdown
            pass
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(timeout=5.0)
        if not self._thread.is_alive():
            self.loop.close()

    def status(self) -> dict[str, Any]:
        return {"connected": self.connected, "state": self.state if self.connected else "unknown",
                "state_text": self.state_text if self.connected else "", "error": self.last_error}
