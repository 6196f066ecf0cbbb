"""A plotting process beside the analysis: matplotlib imported and its fonts warmed while the image is segmented.

Importing matplotlib and drawing the first text take about a second, as long as segmenting an image. In a
thread that second is not saved: imports hold the interpreter lock, so the thread and the segmentation take
turns. A forked process runs on the other core: :class:`PlottingProcess` forks at the start of an analysis,
the child warms up and waits; :meth:`PlottingProcess.call` sends it the figure's function and data (pickled
through a pipe) once the table is ready, and returns when the child has written the files, or raises the
child's exception. Where there is no ``fork``, or other threads run (forking them is unsafe), the warm-up runs
in a thread and :meth:`~PlottingProcess.call` runs the function here, as before.
"""

from __future__ import annotations

import os
import pickle
import signal
import sys
import threading
import traceback
from collections.abc import Callable
from typing import Any


class PlottingProcessError(RuntimeError):
    """The plotting process ended without saying why (killed, or its error could not be sent)."""


class PlottingProcess:
    """Run ``warm_up()`` now in a forked child (or a thread), then one function call there (:meth:`call`).

    Use it as a context manager: leaving the block ends a child that was never called (an error before the
    figure), and waits for it.
    """

    def __init__(self, warm_up: Callable[[], None]) -> None:
        self._pid: int | None = None
        self._thread: threading.Thread | None = None
        if hasattr(os, "fork") and threading.active_count() == 1:
            self._fork(warm_up)
        else:
            self._thread = threading.Thread(target=warm_up, daemon=True)
            self._thread.start()

    def _fork(self, warm_up: Callable[[], None]) -> None:
        request_r, request_w = os.pipe()
        reply_r, reply_w = os.pipe()
        sys.stdout.flush()  # nothing buffered before the fork is written twice
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child: never returns, never runs the parent's cleanup
            code = 1
            try:
                os.close(request_w)
                os.close(reply_r)
                code = _serve(warm_up, request_r, reply_w)
            finally:
                os._exit(code)
        os.close(request_r)
        os.close(reply_w)
        self._pid, self._request_w, self._reply_r = pid, request_w, reply_r

    def call(self, function: Callable[..., None], *args: Any) -> None:
        """``function(*args)`` in the plotting process (``function`` a module-level function); its exception
        is raised here. An interrupt while waiting ends the child (which finishes its own cleanup) first."""
        if self._pid is None:
            if self._thread is not None:
                self._thread.join()
            function(*args)
            return
        try:
            with os.fdopen(self._request_w, "wb") as pipe:
                self._request_w = None
                pickle.dump((function, args), pipe, protocol=pickle.HIGHEST_PROTOCOL)
            with os.fdopen(self._reply_r, "rb") as pipe:
                self._reply_r = None
                reply = pipe.read()
            status = self._wait()
        except BaseException:
            self._end()
            raise
        if reply:
            raise pickle.loads(reply)
        if status != 0:
            raise PlottingProcessError(f"the plotting process ended with exit status {status}")

    def _wait(self) -> int:
        _, status = os.waitpid(self._pid, 0)
        self._pid = None
        return os.waitstatus_to_exitcode(status)

    def _end(self) -> None:
        """End the child (SIGTERM: it removes its temporary files and waits for its own child) and reap it."""
        for name in ("_request_w", "_reply_r"):
            fd = getattr(self, name, None)
            if fd is not None:
                os.close(fd)
                setattr(self, name, None)
        if self._pid is not None:
            try:
                os.kill(self._pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            self._wait()

    def close(self) -> None:
        """Reap the child: one that was never called reads the end of its request pipe and leaves."""
        if self._thread is not None:
            self._thread.join()  # a daemon thread still importing at interpreter exit can crash it
        if self._pid is not None:
            os.close(self._request_w)
            self._request_w = None
            self._wait()
            os.close(self._reply_r)
            self._reply_r = None

    def __enter__(self) -> PlottingProcess:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def _serve(warm_up: Callable[[], None], request_r: int, reply_w: int) -> int:
    """The child's life: warm up, read one ``(function, args)`` request, run it, reply with its exception (or
    nothing). An empty request (the parent gave up) ends it quietly."""
    try:
        warm_up()
        with os.fdopen(request_r, "rb") as pipe:
            request = pipe.read()
        if not request:
            return 0
        function, args = pickle.loads(request)
        function(*args)
        os.close(reply_w)
        return 0
    except BaseException as exc:  # noqa: BLE001 - every failure goes back to the parent
        try:
            exc.add_note("in the plotting process:\n" + "".join(traceback.format_exception(exc)))
            reply = pickle.dumps(exc)
            pickle.loads(reply)  # it must also be rebuilt there
        except Exception:  # an exception that does not travel: its text
            reply = pickle.dumps(PlottingProcessError(f"{type(exc).__name__}: {exc}"))
        with os.fdopen(reply_w, "wb") as pipe:
            pipe.write(reply)
        return 1
