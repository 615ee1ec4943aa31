"""The registration worker's computation in a child process, beside the DICOM SCP's threads.

The server is one Python process: the SCP's association threads (pynetdicom's PDU decoding,
the durable store) and the registration worker share one interpreter lock. During a burst
(a series pushed from the console) each C-STORE and each registration waited for the other:
300 slices took 7-10 s where receiving alone and registering alone take about 2 s each
(benchmarks/bench_edge.py). :class:`RegistrationProcess` runs the computation — a stored
file in, result dicts out — in one child process, so that it uses the other core; the
worker thread still decides what a result means for the case and stores it, in the order
the slices came.

The child is started with ``spawn`` (the server has threads: a forked copy of them is
unsafe; as with any spawned child, the program's main module is imported again in it, so it
must keep its work under ``if __name__ == "__main__"``, as ``python -m ctbot`` does), warmed
up on the design once (until then, about 1.5 s after the start, slices are registered in the
worker thread, itself warmed up: a slice does not wait for the child), and ignores SIGINT (a Ctrl-C in the terminal is the
parent's to handle). If it cannot start or dies, the registration falls back to the worker thread (logged),
so a slice is never left without a result. It holds no state that matters: killing the
server with SIGKILL loses nothing (the child sees that its parent is gone and exits), and
the slices without a result are registered again at the next start.

Examples
--------
>>> from ctbot.fiducial import builtin_design
>>> proc = RegistrationProcess(builtin_design(), register=lambda path, design: [{"path": path}])
>>> proc.in_process                      # not started: calls run in the caller's thread
True
>>> proc.register("a.dcm", proc.design)
[{'path': 'a.dcm'}]
>>> proc.close()
"""

from __future__ import annotations

import concurrent.futures
import logging
import multiprocessing
import threading
import time
from typing import Any, Callable

__all__ = ["RegistrationProcess"]

log = logging.getLogger(__name__)

_DESIGN = None  # in the child: the design it was started with


def _child_init(design) -> None:
    import os
    import signal

    global _DESIGN
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C reaches the whole process group: the parent decides
    _DESIGN = design
    parent = os.getppid()

    def orphaned() -> None:  # the parent killed (SIGKILL): its pipe stays open in this child, so watch it
        while os.getppid() == parent:
            time.sleep(0.25)
        os._exit(0)

    threading.Thread(target=orphaned, name="parent-watch", daemon=True).start()


def _child_call(fn: Callable, arg):
    return fn(arg, _DESIGN)


def _child_call_and_read(fn: Callable, arg, read: Callable):
    return fn(arg, _DESIGN), read(arg)


def _log_warm(fut: concurrent.futures.Future) -> None:
    if fut.cancelled():
        return
    if fut.exception() is None:
        log.info("registration process warmed up in %.0f ms", fut.result())
    else:
        log.warning("the registration process did not warm up: %s", fut.exception())


def _nothing(path) -> None:
    return None


_NOT_READ = "\0not read"  # what the child returns for a registration prefetched with read=False


def _not_read(path) -> str:
    return _NOT_READ


_MAX_AHEAD = 1024  # prefetched registrations kept for the worker at most


def _child_warm_up(fn: Callable) -> float:
    t0 = time.perf_counter()
    fn(_DESIGN)
    return (time.perf_counter() - t0) * 1e3


class RegistrationProcess:
    """Run ``register(path, design)`` (and ``register_series(paths, design)``) in one child process.

    Parameters
    ----------
    design : Design or FiducialSet
        The design the child is started with; it is pickled once. A call with another
        design runs in the caller's thread.
    register : callable(path, design) -> list[dict]
        Picklable (a module-level function or a class's static method).
    register_series : callable(paths, design) -> dict, optional
        Picklable, likewise.
    warm_up : callable(design), optional
        Run once in the child when it starts (imports, the design's match tables).
    read : callable(path), optional
        Something else read from each registered file, in the child with the registration
        (picklable result); :meth:`read` returns it to the caller afterwards.
    final : callable(path, design) -> list[dict], optional
        Picklable: the full registration of a slice whose ``register`` result was
        provisional (the spot re-measurement deferred); :meth:`prefetch_final` and
        :meth:`register_final` run it.

    Until :meth:`start` and the child's warm-up are done, and after the child died, every call
    runs in the caller's thread.

    Examples
    --------
    >>> import tempfile
    >>> from ctbot.fiducial import builtin_design
    >>> from ctbot.workflow.navigator import Navigator
    >>> proc = RegistrationProcess(builtin_design(), register=Navigator._default_register).start()
    >>> proc.wait_warm()
    >>> proc.in_process
    False
    >>> proc.register(tempfile.mktemp(suffix=".dcm"), proc.design)   # the error comes back from the child
    Traceback (most recent call last):
    ...
    ctbot.errors.DicomError: ...
    >>> proc.close()
    """

    def __init__(self, design, *, register: Callable, register_series: Callable | None = None,
                 warm_up: Callable | None = None, read: Callable | None = None, final: Callable | None = None):
        self.design = design
        self._final = final
        self._ahead_final: dict[str, concurrent.futures.Future] = {}  # path -> its full registration, started
        self._read = read
        self._reads: dict[str, Any] = {}  # path -> what `read` returned with its registration
        self._ahead: dict[str, concurrent.futures.Future] = {}  # path -> its registration, started early
        self._register = register
        self._register_series = register_series
        self._warm_up = warm_up
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        self._warm: concurrent.futures.Future | None = None
        self._lock = threading.Lock()

    @property
    def in_process(self) -> bool:
        """Whether calls run in the caller's thread (not started or not warm yet, closed, or the
        child died)."""
        return self._ready() is None

    def start(self) -> "RegistrationProcess":
        """Start the child and its warm-up (returns at once; calls run in the caller's thread
        until the child is warm)."""
        with self._lock:
            if self._pool is None:
                self._pool = concurrent.futures.ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context("spawn"), initializer=_child_init,
                    initargs=(self.design,))
                if self._warm_up is not None:
                    self._warm = self._pool.submit(_child_warm_up, self._warm_up)
                    self._warm.add_done_callback(_log_warm)
        return self

    def wait_warm(self) -> None:
        """Wait for the child's warm-up (logged); nothing if there is none or it failed."""
        fut = self._warm
        if fut is None:
            return
        try:
            fut.result()
        except concurrent.futures.process.BrokenProcessPool as e:  # the child could not start
            self._gone(self._pool, e)
            if self._warm_up is not None:
                self._warm_up(self.design)
        except Exception:  # noqa: BLE001 - a warm-up that fails costs time later, nothing else
            log.debug("registration warm-up failed in the child", exc_info=True)

    def _gone(self, pool, why) -> None:
        log.error("the registration process is gone (%s): registering in the server's thread from now on", why)
        with self._lock:
            if self._pool is pool:
                self._pool = None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)

    def _ready(self):
        """The pool, once the child is warm (None before, and after it died): until then a call
        runs in the caller's thread, warm since the server started, instead of waiting."""
        pool, warm = self._pool, self._warm
        if pool is None or warm is None:
            return pool
        if not warm.done():
            return None
        if warm.exception() is not None:
            if isinstance(warm.exception(), concurrent.futures.process.BrokenProcessPool):
                self._gone(pool, warm.exception())
                return None
            self._warm = None  # the warm-up itself failed (logged by wait_warm); the child works
        return pool

    def _run(self, fn: Callable, arg, design):
        pool = self._ready()
        if pool is None or design is not self.design:
            return fn(arg, design)
        try:
            return pool.submit(_child_call, fn, arg).result()
        except (concurrent.futures.process.BrokenProcessPool, RuntimeError) as e:
            # the child died (killed, out of memory) or the pool is shut down: register here
            self._gone(pool, e)
            return fn(arg, design)

    def _start(self, ahead: dict, path: str, child: Callable, *args) -> None:
        """Submit ``child(*args)`` to the child now and keep its future in ``ahead[path]``."""
        pool = self._ready()
        if pool is None:
            return
        try:
            fut = pool.submit(child, *args)
        except RuntimeError:  # broken or shut down: the call that waits for it will say so and fall back
            return
        with self._lock:
            while len(ahead) >= _MAX_AHEAD:  # never asked for (the slice became a control): forget
                ahead.pop(next(iter(ahead)))
            ahead[path] = fut

    def _wait(self, ahead: dict, path: str, design, child: Callable, args: tuple, here: Callable):
        """``(True, child(*args))`` computed in the child (started by :meth:`_start`, or now), or
        ``(False, here())`` in the caller's thread when the child is not there or died."""
        with self._lock:
            fut = ahead.pop(path, None)
        pool = self._pool if fut is not None else self._ready()
        if pool is None or design is not self.design:
            return False, here()
        try:
            if fut is None:
                fut = pool.submit(child, *args)
            return True, fut.result()
        except (concurrent.futures.process.BrokenProcessPool, RuntimeError) as e:
            self._gone(pool, e)
            return False, here()

    def prefetch(self, path, read: bool = True) -> None:
        """Start registering ``path`` in the child now (a slice just stored, queued for the
        worker): the child works on it while the worker stores the results before it, and
        :meth:`register` of ``path`` then only waits for what is left. ``read=False``: the
        caller has what ``read`` gives already (it is not computed; :meth:`read` of ``path``
        computes it here). Nothing if not started."""
        path = str(path)
        self._start(self._ahead, path, _child_call_and_read, self._register, path,
                    (self._read or _nothing) if read else _not_read)

    def register(self, path, design) -> list[dict]:
        """``register(path, design)`` in the child (``path`` sent as a str); ``read(path)`` too,
        if given (see :meth:`read`). A prefetched ``path`` waits for that computation."""
        path = str(path)
        in_child, out = self._wait(self._ahead, path, design, _child_call_and_read,
                                   (self._register, path, self._read or _nothing), lambda: self._register(path, design))
        if not in_child:
            return out
        frames, value = out
        if self._read is not None and not (isinstance(value, str) and value == _NOT_READ):
            with self._lock:
                if len(self._reads) > _MAX_AHEAD:  # read() not called for some: do not keep them forever
                    self._reads.clear()
                self._reads[path] = value
        return frames

    def read(self, path):
        """What ``read(path)`` returned in the child with the registration of ``path`` (once);
        computed here if the registration did not run in the child."""
        with self._lock:
            if str(path) in self._reads:
                return self._reads.pop(str(path))
        return self._read(path)

    def prefetch_final(self, path) -> None:
        """Start the full registration (``final``) of ``path`` in the child now, behind what is
        queued there; :meth:`register_final` then waits for it. Nothing if not started."""
        if self._final is not None:
            self._start(self._ahead_final, str(path), _child_call, self._final, str(path))

    def register_final(self, path, design) -> list[dict]:
        """``final(path, design)`` in the child (a prefetched ``path`` waits for that computation);
        in the caller's thread when the child is not there."""
        if self._final is None:
            raise RuntimeError("no final registration was given")
        path = str(path)
        return self._wait(self._ahead_final, path, design, _child_call, (self._final, path),
                          lambda: self._final(path, design))[1]

    def register_series(self, paths, design) -> dict:
        """``register_series(paths, design)`` in the child."""
        if self._register_series is None:
            raise RuntimeError("no register_series was given")
        return self._run(self._register_series, [str(p) for p in paths], design)

    def close(self) -> None:
        """Stop the child (a call under way finishes first, prefetched ones are dropped). Idempotent."""
        with self._lock:
            pool, self._pool = self._pool, None
            self._ahead.clear()
            self._ahead_final.clear()
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
