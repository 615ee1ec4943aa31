"""``ctbot`` sub-commands run as child processes (``ctbot demo`` runs ``robot-sim`` and ``serve``).

- :class:`ChildProcess` starts ``python -m ctbot ARGS``, waits for the line of its
  stdout that says it is ready (a regular expression) and stops it with
  :meth:`~ChildProcess.stop`: SIGTERM, a grace period, then SIGKILL. A thread keeps
  reading its stdout, so a child never blocks on a full pipe. A child that does not get
  ready is stopped before the error is raised.
- :class:`ChildGroup` stops all of its children (the last started first) when its
  ``with`` block ends, however it ends.
- :func:`stop_on_signals`, in the parent's main thread, turns SIGTERM, SIGINT and
  SIGHUP into one :class:`Interrupted` exception, so ``with`` blocks and ``finally``
  clauses run and no child is left behind. The signal is held back while a child is
  being spawned (until it is recorded) or stopped; later signals are only recorded.

Example::

    with stop_on_signals() as sig, ChildGroup() as kids:
        sim = kids.start(["robot-sim", "--port", "0"], r"listening on ([\\d.]+):(\\d+)")
        ...
"""

from __future__ import annotations

import collections
import contextlib
import re
import signal
import subprocess
import sys
import threading
from collections.abc import Iterator, Sequence

__all__ = ["ChildProcess", "ChildGroup", "Interrupted", "stop_on_signals"]


class Interrupted(BaseException):
    """Raised in the main thread by a signal, under :func:`stop_on_signals` (``.signum``)."""

    def __init__(self, signum: int):
        super().__init__(signum)
        self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


class _SignalState:
    def __init__(self) -> None:
        self.installed = False
        self.signum: int | None = None  # the first signal received
        self.raised = False
        self.hold = 0

    def handler(self, signum, frame) -> None:
        if self.signum is None:
            self.signum = signum
        if self.installed and not self.raised and self.hold == 0:
            self.raised = True
            raise Interrupted(signum)


_SIG = _SignalState()


@contextlib.contextmanager
def _held(reraise: bool = True) -> Iterator[None]:
    """Hold back :class:`Interrupted` in the main thread; raise it at the end if one came (``reraise``)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _SIG.hold += 1
    try:
        yield
    finally:
        _SIG.hold -= 1
    if reraise and _SIG.hold == 0 and _SIG.installed and _SIG.signum is not None and not _SIG.raised:
        _SIG.raised = True
        raise Interrupted(_SIG.signum)


@contextlib.contextmanager
def stop_on_signals(signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)) -> Iterator[_SignalState]:
    """Within the block, the first of ``signals`` raises :class:`Interrupted` in the main thread.

    Yields the state: ``.signum`` is the first signal received (or ``None``). The previous
    handlers are restored on exit. Main thread only.
    """
    previous = {s: signal.getsignal(s) for s in signals}
    _SIG.signum, _SIG.raised, _SIG.hold = None, False, 0
    _SIG.installed = True
    try:
        for s in signals:
            signal.signal(s, _SIG.handler)
        yield _SIG
    finally:
        _SIG.installed = False
        for s, h in previous.items():
            signal.signal(s, h)


class ChildProcess:
    """``python -m ctbot ARGS`` as a child process, started and ready.

    Parameters
    ----------
    args : list of str
        The sub-command and its arguments, e.g. ``["robot-sim", "--port", "0"]``.
    ready : str
        Regular expression searched in each stdout line; the first match (:attr:`match`)
        means the child is ready.
    env : dict, optional
        The child's environment (default: this process's).
    timeout : float
        Seconds to wait for the ready line; then the child is stopped and
        :class:`RuntimeError` raised (also when it exits before being ready).
    group : ChildGroup, optional
        Recorded there as soon as it is spawned.

    Its stderr is this process's; its stdout lines are kept in :attr:`lines` (the last 1000).
    """

    def __init__(self, args: Sequence[str], ready: str, *, env: dict | None = None, timeout: float = 30.0,
                 group: "ChildGroup | None" = None):
        self.args = [str(a) for a in args]
        self.name = self.args[0] if self.args else "ctbot"
        self.lines: collections.deque[str] = collections.deque(maxlen=1000)
        self.match: re.Match | None = None
        self._ready_re = re.compile(ready)
        self._ready = threading.Event()  # set on the ready line or at EOF
        self._group = group
        self._reader: threading.Thread | None = None
        try:
            with _held():  # a signal now would leave a child nobody knows about
                self.popen = subprocess.Popen([sys.executable, "-m", "ctbot", *self.args], stdin=subprocess.DEVNULL,
                                              stdout=subprocess.PIPE, text=True, env=env, bufsize=1)
                if group is not None:
                    group.children.append(self)
            self._reader = threading.Thread(target=self._read, name=f"ctbot-{self.name}-stdout", daemon=True)
            self._reader.start()
            if not self._ready.wait(timeout):
                raise RuntimeError(f"ctbot {self.name} did not get ready within {timeout:.0f} s")
            if self.match is None:
                try:
                    status = self.popen.wait(5)
                except subprocess.TimeoutExpired:
                    status = None
                raise RuntimeError(f"ctbot {self.name} exited early (status {status})")
        except BaseException:
            if hasattr(self, "popen"):
                self.stop()
            raise

    def _read(self) -> None:
        try:
            for line in self.popen.stdout:
                line = line.rstrip("\n")
                self.lines.append(line)
                if self.match is None:
                    m = self._ready_re.search(line)
                    if m:
                        self.match = m
                        self._ready.set()
        except (OSError, ValueError):  # the pipe closed under us (stop)
            pass
        finally:
            self._ready.set()
            if self._group is not None:
                self._group._changed.set()

    @property
    def pid(self) -> int:
        return self.popen.pid

    @property
    def returncode(self) -> int | None:
        return self.popen.poll()

    def stop(self, grace: float = 5.0) -> int | None:
        """SIGTERM, wait up to ``grace`` seconds, then SIGKILL; returns the exit status.

        A no-op if it has exited already. Signals that come meanwhile do not interrupt it.
        """
        with _held(reraise=False):
            if self.popen.poll() is None:
                try:
                    self.popen.terminate()
                    self.popen.wait(grace)
                except subprocess.TimeoutExpired:
                    self.popen.kill()
                    try:
                        self.popen.wait(5)
                    except subprocess.TimeoutExpired:  # pragma: no cover - unkillable (D state)
                        pass
            if self._reader is not None and self.popen.returncode is not None:
                self._reader.join(1.0)  # it ends at EOF, once the child has exited
            return self.popen.returncode

    def __enter__(self) -> "ChildProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def __repr__(self) -> str:
        return f"<ChildProcess ctbot {' '.join(self.args)} pid={self.pid} status={self.popen.returncode}>"


class ChildGroup:
    """Children stopped together, the last started first, when the ``with`` block ends."""

    def __init__(self) -> None:
        self.children: list[ChildProcess] = []
        self._changed = threading.Event()

    def start(self, args: Sequence[str], ready: str, **kw) -> ChildProcess:
        """A :class:`ChildProcess` of this group (same arguments)."""
        return ChildProcess(args, ready, group=self, **kw)

    def wait_any(self) -> ChildProcess:
        """Block until one of the children exits; returns it."""
        while True:
            self._changed.clear()
            for c in self.children:
                if c.popen.poll() is not None:
                    return c
            self._changed.wait(1.0)  # set when a child's stdout closes (it exits)

    def stop(self) -> None:
        with _held(reraise=False):
            for c in reversed(self.children):
                c.stop()

    def __enter__(self) -> "ChildGroup":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
