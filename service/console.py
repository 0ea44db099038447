"""Operator output that can never stall a frame.

The server's status lines, messages and summary go to a terminal or a pipe.
A terminal that is scrolled back, or a pipe whose reader stopped reading,
makes ``write`` block; on the event loop that would freeze every source and
sink. So the loop only *queues* lines here (``say``: O(1), never blocks),
and one daemon thread writes them out. When the queue is full the newest
lines are dropped and counted, and the next line that gets through says how
many were lost.

A stream without a file descriptor (an in-memory buffer of a test or an
embedding application) cannot block, so lines go to it at once, in order,
without the thread.

Repeated messages are rate-limited per key: a message with a key that was
said less than ``interval_s`` ago is counted, not queued, and the count is
reported with the next message of that key, or by :meth:`flush_repeats`
(the status printer calls it every tick), as one line such as
``... (and 117 more like it in the last 1.0 s)``.
"""

from __future__ import annotations

import collections
import threading
import time
from typing import TextIO

__all__ = ["OperatorConsole"]


class OperatorConsole:
    """A bounded, non-blocking line writer with per-key rate limits.

    Parameters
    ----------
    stream : text stream
        Where lines go (stderr, a pipe, a test's StringIO).
    max_lines : int
        Lines that may wait for a slow stream; beyond it lines are dropped.
    interval_s : float
        Shortest time between two lines with the same key.

    Attributes
    ----------
    dropped : int
        Lines lost because the stream was too slow.
    suppressed : int
        Repeated lines folded into a count.
    """

    def __init__(self, stream: TextIO, *, max_lines: int = 1000, interval_s: float = 1.0) -> None:
        self.stream = stream
        self.max_lines = max_lines
        self.interval_s = interval_s
        self.dropped = 0
        self.suppressed = 0
        self._lines: collections.deque[str] = collections.deque()
        self._cond = threading.Condition()
        self._closing = False
        self._writing = False
        self._unreported_drops = 0
        # key -> (time of the last line said, repeats since, latest text)
        self._repeats: dict[str, tuple[float, int, str]] = {}
        self._direct = not _has_descriptor(stream)
        self._thread: threading.Thread | None = None
        if not self._direct:
            self._thread = threading.Thread(
                target=self._run, name="facestream-console", daemon=True
            )
            self._thread.start()

    # ------------------------------------------------------------ the loop side
    def write_line(self, text: str) -> None:
        """Queue one line; drop and count it when the stream is too slow. Never blocks."""
        if self._direct:
            self._write(text)
            return
        with self._cond:
            if self._closing:
                return
            if len(self._lines) >= self.max_lines:
                self.dropped += 1
                self._unreported_drops += 1
                return
            self._lines.append(text)
            self._cond.notify()

    def say(self, text: str, *, key: str | None = None) -> None:
        """Queue a message; with a key, at most one line per ``interval_s`` for that key."""
        if key is None:
            self.write_line(text)
            return
        now = time.monotonic()
        last = self._repeats.get(key)
        if last is not None and now - last[0] < self.interval_s:
            self._repeats[key] = (last[0], last[1] + 1, text)
            self.suppressed += 1
            return
        if last is not None and last[1]:
            text += f" (and {last[1]} more like it in the last {now - last[0]:.1f} s)"
        self._repeats[key] = (now, 0, text)
        self.write_line(text)

    def flush_repeats(self) -> None:
        """Report the counts of rate-limited messages whose interval has passed."""
        now = time.monotonic()
        for key, (t_last, count, text) in list(self._repeats.items()):
            if count and now - t_last >= self.interval_s:
                self._repeats[key] = (now, 0, text)
                self.write_line(f"{text} (and {count - 1} more like it in the last "
                                f"{now - t_last:.1f} s)" if count > 1 else text)

    @property
    def pending(self) -> int:
        """Lines queued and not yet written."""
        with self._cond:
            return len(self._lines) + int(self._writing)

    def close(self, timeout_s: float = 2.0) -> bool:
        """Write what is queued within ``timeout_s``; True when everything went out.

        A stream that stays stalled keeps its lines: the thread is a daemon,
        so the process still exits. Call :meth:`flush_repeats` first, on the
        thread that calls :meth:`say` (this may run in another).
        """
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._closing = True
            self._cond.notify()
            while (self._lines or self._writing) and time.monotonic() < deadline:
                self._cond.wait(max(0.0, deadline - time.monotonic()))
            return not self._lines and not self._writing

    # ---------------------------------------------------------- the writer thread
    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._lines and not self._closing:
                    self._cond.wait()
                if not self._lines:
                    self._cond.notify_all()
                    return
                text = self._lines.popleft()
                drops, self._unreported_drops = self._unreported_drops, 0
                self._writing = True
            if drops:
                text = f"({drops} operator line(s) dropped: the output was too slow)\n{text}"
            self._write(text)
            with self._cond:
                self._writing = False
                self._cond.notify_all()

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text + "\n")
            self.stream.flush()
        except (OSError, ValueError):  # a closed pipe or stream: nowhere to write
            pass


def _has_descriptor(stream: TextIO) -> bool:
    try:
        stream.fileno()
    except (OSError, ValueError, AttributeError):  # io.UnsupportedOperation is an OSError
        return False
    return True
