"""The navigation server's parts wired together once: case store, navigator, DICOM SCP.

``ctbot serve``, ``benchmarks/bench_scp.py`` and the tests all need the same three things
started in the same order and stopped in the reverse one; :class:`NavigationStack` is that
wiring, so that none of them repeats it (the web app and uvicorn are added on top by
``ctbot serve``).

Examples
--------
>>> import tempfile
>>> from ctbot.fiducial import builtin_design
>>> with NavigationStack.open(tempfile.mkdtemp(), builtin_design(), scp={"port": 0}) as s:
...     s.scp.port > 0 and s.nav.active_case() is None
True
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

__all__ = ["NavigationStack"]


@dataclass
class NavigationStack:
    """A started store + navigator (+ SCP). Use :meth:`open`; :meth:`close` stops all of it."""

    store: Any  #: CaseStore
    nav: Any  #: Navigator
    scp: Any | None = None  #: StorageSCP, or None

    @classmethod
    def open(cls, store_dir: str | Path, design, *, geometry=None, robot_connect: Callable | None = None,
             scp: dict | None = None, start: bool = True, **nav_kw) -> "NavigationStack":
        """Open the store, build (and start) the navigator, start an SCP that feeds it.

        Parameters
        ----------
        store_dir : path
            The case store (created if missing).
        design : Design
            The fiducial on the robot.
        geometry, robot_connect, **nav_kw
            Passed to :class:`~ctbot.workflow.navigator.Navigator`.
        scp : dict, optional
            Keyword arguments of :class:`~ctbot.net.dicom_scp.StorageSCP` (``port``,
            ``ae_title``, ``allowed_calling_aets``, ``host``...); None: no SCP. Its events
            (associations accepted or refused, echoes) go to the audit log.
        start : bool
            Start the navigator (queue unprocessed instances, connect the robot). False:
            store images only (a benchmark of the store alone).
        """
        from ctbot.net.dicom_scp import StorageSCP
        from ctbot.workflow.navigator import Navigator
        from ctbot.workflow.store import CaseStore

        store = CaseStore(store_dir)
        nav = None
        try:
            nav = Navigator(store, design, geometry=geometry, robot_connect=robot_connect, **nav_kw)
            if start:
                nav.start()
            server = None
            if scp is not None:
                from ctbot.workflow.intake import series_order_of

                # the series order from the header the SCP decoded: the registration does not read it again
                kw = {"allowed_calling_aets": ["SCANNER"], "describe": lambda ds: {"series_order": series_order_of(ds)},
                      **scp}
                server = StorageSCP(nav.receive_instance,
                                    on_event=lambda kind, payload: store.append_event(None, kind, payload, "scp"),
                                    **kw).start()
            return cls(store, nav, server)
        except BaseException:
            if nav is not None:
                nav.close()
            store.close()
            raise

    def close(self, *, note: str | None = None) -> None:
        """Stop accepting images first, then the navigator (robot link included), then the store.

        ``note``: an audit event (e.g. ``server_stopped``) written just before the store closes.
        """
        if self.scp is not None:
            self.scp.close()
        self.nav.close()
        if note:
            self.store.append_event(None, note, {}, "system")
        self.store.close()

    def __enter__(self) -> "NavigationStack":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
