"""``--record-with-capture``: the replay log records only while the mocap system captures.

QTM says when a measurement starts and stops (its *capture started* and
*capture stopped* events, and ``GetState`` on connect); Motive sets the
*recording* bit of each frame while it records. With ``serve --record LOG
--record-with-capture`` the server's recorder is handed to the ingest (and
to the annotation hub) only between the two, so the log holds what the lab
recorded and nothing of the warm-up between takes. The frames flow to every
other sink all the time; only the recording follows the capture. Several
captures in one session go into the same log, one after the other (their
frame numbers say where one ends).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

from facestream.service.config import ConfigError, ServeConfig
from facestream.service.sinks import RecorderSink

__all__ = ["CaptureGate", "RecorderHolder"]


class RecorderHolder(Protocol):
    """What records through a recorder (the ingest, the annotation hub)."""

    recorder: RecorderSink | None


class CaptureGate:
    """Record between capture started and capture stopped.

    Parameters
    ----------
    holders : sequence of RecorderHolder
        Whose ``recorder`` is set while a capture runs and cleared otherwise.
    say : callable
        Operator messages.
    """

    def __init__(self, holders: Sequence[RecorderHolder], say: Callable[[str], None]) -> None:
        self.holders = tuple(holders)
        self.say = say
        self.recorder: RecorderSink | None = None
        self.capturing = False
        self.captures = 0

    @classmethod
    def from_config(cls, config: ServeConfig, holders: Sequence[RecorderHolder],
                    say: Callable[[str], None]) -> CaptureGate | None:
        """The gate ``--record-with-capture`` asks for (None without it).

        Raises
        ------
        ConfigError
            Without ``--record`` or without a ``qtm://`` or ``natnet://`` source.
        """
        if not config.record_with_capture:
            return None
        if not config.record or not any(
            s.startswith(("qtm:", "natnet:")) for s in config.source
        ):
            raise ConfigError("--record-with-capture follows the capture of a qtm:// or "
                              "natnet:// source: give --record LOG and such a --source")
        return cls(holders, say)

    def attach(self, recorder: RecorderSink) -> None:
        """The recorder is open: it waits for the next capture."""
        self.recorder = recorder
        self._apply()
        if self.capturing:
            self.captures += 1
            self.say(f"a capture is running: recording to {recorder.path}")
        else:
            self.say(f"recording to {recorder.path} waits for the capture to start")

    def on_capture(self, started: bool) -> None:
        """The source saw the capture start (True) or stop (False)."""
        if started == self.capturing:
            return
        self.capturing = started
        self._apply()
        if self.recorder is None:
            return
        if started:
            self.captures += 1
            self.say(f"capture {self.captures} started: recording to {self.recorder.path}")
        else:
            self.say(
                f"capture {self.captures} stopped: recording paused "
                f"({self.recorder.records} records in {self.recorder.path} so far)"
            )

    def _apply(self) -> None:
        for holder in self.holders:
            holder.recorder = self.recorder if self.capturing else None
