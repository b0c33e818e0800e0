"""``hsurf run``'s figure drawn on the second core: a process forked before the simulation.

The figure costs about as much as the interpreter and the simulation's imports together:
matplotlib's import (about 0.45 CPU-s) and the drawing (about 0.25 CPU-s). Both used to follow
the simulation. A :class:`FigureProcess` is forked as soon as the scenario is loaded: it imports
matplotlib and lays out the axes (:func:`hsurf.figures.figure_axes`) while the parent simulates,
then waits for the run's tracks; the parent hands them over as soon as the run ends and writes
``trajectory.csv`` and ``scenario.json`` while the child draws. The PNG is the one
:func:`hsurf.figures.run_figure` draws, byte for byte (the same two functions draw it); the parent
waits for it before it writes ``metrics.json`` (the last file of a complete run folder). On two
cores the wall time of the import and of most of the drawing disappears behind the simulation;
the CPU time is the same (docs/benchmarks.md, "issue 14: fixed costs").

Linux only (``fork`` without ``exec`` of a process that imported numpy is not safe everywhere);
elsewhere, or when the child fails in any way, the figure is drawn in the parent as before.
"""

from __future__ import annotations

import contextlib
import logging
import os
import pickle
import signal
import sys
import threading
from pathlib import Path
from typing import Any

from common.keys import FLOATER

log = logging.getLogger(__name__)

# Generous: a 100-agent figure on a loaded machine takes seconds. A child that never answers
# (it cannot happen short of a bug) costs this long, then the figure is drawn here all the same.
REPLY_TIMEOUT_S = 300.0


def tracks_of(rec: Any) -> dict[str, dict[str, Any]]:
    """What the figure reads of a run's recorder: the Floater's and every agent's t, x, y."""
    out: dict[str, dict[str, Any]] = {}
    for n in (FLOATER, *rec.rows):
        a = rec.arrays(n)
        out[n] = {k: a[k] for k in ("t", "x", "y")}
    return out


def _child(cfg: Any, jobs: int, results: int) -> None:
    """In the forked process: import, lay out, wait for the data, draw, say how it went."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's: it closes the pipe
    msg = b"ok"
    try:
        from hsurf.figures import draw_figure, figure_axes

        axes = figure_axes(cfg)
        with open(jobs, "rb") as f:
            data = f.read()
        if not data:  # the parent gave up (the run failed or was interrupted)
            return
        tracks, run, path = pickle.loads(data)
        draw_figure(axes, cfg, tracks, run, Path(path))
    except BaseException:  # reported to the parent, which then draws the figure itself
        import traceback

        msg = traceback.format_exc().encode()
    with open(results, "wb") as f:
        f.write(msg)


class FigureProcess:
    """One run's figure drawn by a forked process; :meth:`start` it before the simulation,
    :meth:`draw` when it ended, :meth:`wait` before the run's folder is complete."""

    def __init__(self, cfg: Any, pid: int, jobs: int, results: int) -> None:
        self.cfg = cfg
        self.pid = pid
        self._jobs: int | None = jobs  # write end: the pickled tracks, then EOF
        self._results: int | None = results  # read end: b"ok" or the child's traceback
        self._sender: threading.Thread | None = None
        self._job: tuple[Any, ...] | None = None
        self._send_error: BaseException | None = None

    @classmethod
    def start(cls, cfg: Any) -> FigureProcess | None:
        """Fork the drawing process for ``cfg``; None where that is not done (not Linux)."""
        if not sys.platform.startswith("linux"):
            return None
        sys.stdout.flush()
        sys.stderr.flush()
        jobs_r, jobs_w = os.pipe()
        res_r, res_w = os.pipe()
        pid = os.fork()
        if pid == 0:  # pragma: no cover - the child (coverage does not follow a fork)
            code = 0
            try:
                os.close(jobs_w)
                os.close(res_r)
                _child(cfg, jobs_r, res_w)
            except BaseException:
                code = 1
            finally:
                os._exit(code)  # never the parent's atexit handlers, buffers or finally blocks
        os.close(jobs_r)
        os.close(res_w)
        return cls(cfg, pid, jobs_w, res_r)

    def draw(self, tracks: dict[str, Any], run: dict[str, Any], path: Path) -> None:
        """Hand the run's tracks over; returns at once (a thread writes them to the pipe)."""
        assert self._job is None and self._jobs is not None, "one figure per FigureProcess"
        self._job = (tracks, run, Path(path))
        data = pickle.dumps((tracks, run, str(path)), protocol=pickle.HIGHEST_PROTOCOL)
        fd = self._jobs
        self._jobs = None

        def send() -> None:
            try:
                with open(fd, "wb") as f:
                    f.write(data)
            except BaseException as e:  # a dead child: wait() draws the figure itself
                self._send_error = e

        self._sender = threading.Thread(target=send, name="hsurf-figure-send", daemon=True)
        self._sender.start()

    def wait(self) -> None:
        """Until the PNG is written: by the child, or here if the child failed."""
        assert self._job is not None, "draw() first"
        reply = self._reply()  # first: a child that never reads is killed, the sender freed
        if self._sender is not None:
            self._sender.join()
        self._reap()
        if reply == b"ok" and self._send_error is None:
            return
        log.warning("the figure process failed (%s); drawing the figure here",
                    self._send_error or reply.decode(errors="replace").strip() or "no reply")
        from hsurf.figures import draw_figure, figure_axes

        tracks, run, path = self._job
        draw_figure(figure_axes(self.cfg), self.cfg, tracks, run, path)

    def close(self) -> None:
        """Stop a child whose figure is not waited for (the run failed or was interrupted)."""
        if not self.pid:  # waited for, or closed
            return
        if self._jobs is not None:
            os.close(self._jobs)
            self._jobs = None
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGTERM)
        if self._sender is not None:
            self._sender.join()
        if self._results is not None:
            os.close(self._results)
            self._results = None
        self._reap()

    def _reply(self) -> bytes:
        """The child's reply; b"" if it died, or hung beyond ``REPLY_TIMEOUT_S`` (then killed)."""
        import select

        fd, self._results = self._results, None
        if fd is None:
            return b""
        with open(fd, "rb") as f:
            if select.select([f], [], [], REPLY_TIMEOUT_S)[0]:
                return f.read()
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGKILL)
        return b""

    def _reap(self) -> None:
        if self.pid:
            with contextlib.suppress(ChildProcessError):
                os.waitpid(self.pid, 0)
            self.pid = 0

    def __enter__(self) -> FigureProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
