"""Recordings a lab makes every day: file names from a pattern, and what a log holds.

``serve --record`` takes a file name or a pattern. ``{date}`` becomes the
local date (``2026-12-20``), ``{time}`` the local time (``143005``) and
``{counter}`` the smallest number from 1 up, three digits by default
(``run-{counter}.log`` gives ``run-001.log``, then ``run-002.log``; a format
spec such as ``{counter:05d}`` is kept), for which no file exists. So the
same config starts a new recording every session. A name that exists is
refused (``--force`` overwrites it); with ``{counter}`` a name another
process created first is skipped, never overwritten.

:func:`describe_log` is what ``facestream inspect FILE.log`` prints: the
header, the duration, the frames, the gaps in the frame counter and the
markers. :func:`replay_model_note` is what ``serve`` says when a log was
recorded with another model than the one it serves with.
"""

from __future__ import annotations

import datetime as dt
import string
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from facestream.protocol.batch import decode_datagrams
from facestream.protocol.errors import RemoteProtocolError
from facestream.protocol.frames import FrameRun
from facestream.protocol.osc import decode_osc_input
from facestream.protocol.replay_log import LogHeader
from facestream.protocol.sequence import FrameSequenceTracker
from facestream.protocol.stream import StreamDecoder
from facestream.service.config import ServeError
from facestream.service.logfile import (
    LogFileError,
    LogWriter,
    iter_log,
    open_recording,
    read_log,
)

__all__ = [
    "LogContents",
    "create_recording",
    "describe_log",
    "expand_record_pattern",
    "log_device_rate_hz",
    "read_log_contents",
    "replay_model_note",
]

PATTERN_FIELDS = ("date", "time", "counter")
MAX_COUNTER = 100_000


class _Counter:
    """``{counter}`` as three digits unless the pattern gives a format spec."""

    def __init__(self, value: int) -> None:
        self.value = value

    def __format__(self, spec: str) -> str:
        return format(self.value, spec or "03d")


def _fields(pattern: str) -> set[str]:
    try:
        names = {name for _, name, _, _ in string.Formatter().parse(pattern) if name is not None}
    except ValueError as exc:
        raise ServeError(f"--record {pattern!r}: {exc} (write {{{{ and }}}} for braces)") from None
    unknown = sorted(names - set(PATTERN_FIELDS))
    if unknown:
        raise ServeError(
            f"--record {pattern!r}: unknown field(s) {', '.join('{' + n + '}' for n in unknown)}; "
            "a pattern may hold {date}, {time} and {counter}"
        )
    return names


def expand_record_pattern(pattern: str, *, now: dt.datetime | None = None) -> Iterator[Path]:
    """The file names ``pattern`` stands for, in the order to try them.

    Parameters
    ----------
    pattern : str
        A file name, possibly with ``{date}``, ``{time}`` and ``{counter}``.
    now : datetime, optional
        The local time for ``{date}`` and ``{time}`` (default: now).

    Yields
    ------
    Path
        One name without ``{counter}``; with it, the names for 1, 2, 3, ...

    Raises
    ------
    ServeError
        An unknown field or a malformed pattern.
    """
    names = _fields(pattern)
    moment = now if now is not None else dt.datetime.now().astimezone()
    values = {"date": moment.strftime("%Y-%m-%d"), "time": moment.strftime("%H%M%S")}
    if "counter" not in names:
        yield Path(pattern.format(**values))
        return
    for n in range(1, MAX_COUNTER + 1):
        yield Path(pattern.format(counter=_Counter(n), **values))


def create_recording(
    pattern: str, header: LogHeader, *, force: bool = False, now: dt.datetime | None = None
) -> tuple[LogWriter, Path]:
    """Create the recording ``pattern`` names (see the module docstring).

    Returns
    -------
    (LogWriter, Path)
        The open writer and the file it writes.

    Raises
    ------
    ServeError
        The name exists (without ``force``), the counter ran out, or the file
        cannot be created; the message says what the operator can do.
    """
    counter = "counter" in _fields(pattern)
    for path in expand_record_pattern(pattern, now=now):
        if counter and path.exists():
            continue
        if path.exists() and not force:
            raise ServeError(
                f"--record: {path} already exists; pass --force to overwrite it, or put "
                "{counter} or {time} in the name (e.g. run-{counter}.log)"
            )
        try:
            return open_recording(path, header, overwrite=force and not counter), path
        except LogFileError as exc:
            if counter and path.exists():
                continue  # another process took this number first: take the next
            if path.exists():
                raise ServeError(
                    f"--record: {path} already exists; facestream never overwrites a "
                    "recording without --force: choose another file name"
                ) from None
            raise ServeError(f"--record: {exc}") from None
    raise ServeError(f"--record {pattern!r}: every counter up to {MAX_COUNTER} is taken")


def replay_model_note(path: str, header: LogHeader, model_id: str) -> str | None:
    """What to say when a replay log was recorded with another model, else None."""
    recorded = header.model_id
    if not recorded or recorded == model_id:
        return None
    return (
        f"replay {path}: recorded with model {recorded}, served with model {model_id}: "
        "the selected markers may differ (check the missing-marker line)"
    )


# ------------------------------------------------------------------- inspect


@dataclass
class LogContents:
    """What a replay log holds, for ``facestream inspect``."""

    path: Path
    header: LogHeader
    records: int = 0
    frames: int = 0
    corrupt_packets: int = 0
    duration_s: float = 0.0
    device_span_s: float = float("nan")
    device_rate_hz: float = float("nan")
    """The median frame interval's rate, from the device times (gaps do not move it)."""
    marker_ids: tuple[int, ...] = ()
    marker_set_changes: int = 0
    gaps: int = 0
    missing_frames: int = 0
    repeats: int = 0
    resets: int = 0
    wraps: int = 0
    out_of_order: int = 0
    first_frame: int | None = None
    last_frame: int | None = None
    damage: list[str] = field(default_factory=list)
    truncated: bool = False
    annotations: list[tuple[float, str]] = field(default_factory=list)
    """Experiment annotations (version-2 logs): seconds from the start, text."""


_Run = tuple[tuple[int, ...], list[int], list[int]]  # marker ids, frame numbers, device times


def _runs(framing: str, payloads: list[bytes]) -> Iterator[_Run | None]:
    """The frames of a log's payloads with the protocol's decoders (None: a corrupt packet)."""
    if framing == "osc":
        for p in payloads:
            try:
                f = decode_osc_input(p, receive_time_us=0)
            except RemoteProtocolError:
                yield None
                continue
            yield tuple(f.marker_ids), [f.frame_number], [f.device_time_us]
        return
    items = (
        StreamDecoder().decode_chunks(payloads)
        if framing == "serial"
        else (decode_datagrams(payloads))
    )
    for item in items:
        if isinstance(item, FrameRun):
            yield (
                tuple(item.marker_ids),
                item.frame_numbers.tolist(),
                item.device_times_us.tolist(),
            )
        else:
            yield None


def read_log_contents(path: str | Path) -> LogContents:
    """Read a replay log and count its frames, gaps and markers.

    Raises
    ------
    LogFileError
        The file cannot be read or has no valid header.
    """
    result = read_log(path)
    info = LogContents(Path(path), result.header, damage=list(result.errors))
    info.truncated = result.truncated
    info.annotations = [(a.time_us * 1e-6, a.text) for a in result.annotations]
    records = result.records
    info.records = len(records)
    if records:
        info.duration_s = (records[-1].receive_time_us - records[0].receive_time_us) * 1e-6
    tracker = FrameSequenceTracker()
    numbers: list[int] = []
    times: list[int] = []
    ids: tuple[int, ...] | None = None
    for run in _runs(result.header.framing, [r.payload for r in records]):
        if run is None:
            info.corrupt_packets += 1
            continue
        run_ids, run_numbers, run_times = run
        if ids is not None and run_ids != ids:
            info.marker_set_changes += 1
        ids = run_ids
        numbers.extend(run_numbers)
        times.extend(run_times)
    for number in numbers:
        tracker.observe(number)
    info.frames = len(numbers)
    info.marker_ids = ids or ()
    if numbers:
        info.first_frame, info.last_frame = numbers[0], numbers[-1]
        info.device_span_s = (max(times) - min(times)) * 1e-6
        steps = sorted(b - a for a, b in zip(times, times[1:], strict=False) if b > a)
        if steps:
            info.device_rate_hz = 1e6 / steps[len(steps) // 2]
    info.gaps, info.missing_frames = tracker.gaps, tracker.missing_frames
    info.repeats, info.resets, info.wraps = tracker.repeats, tracker.resets, tracker.wraps
    info.out_of_order = tracker.out_of_order
    return info


def log_device_rate_hz(path: str | Path, *, max_records: int = 240) -> float | None:
    """A log's rate from the device times of its first records (median interval), Hz.

    None when the file cannot be read or holds fewer than 8 usable intervals.
    Only the first ``max_records`` records are read (a 30-minute log is not
    loaded for this).
    """
    header: LogHeader | None = None
    payloads: list[bytes] = []
    try:
        for item in iter_log(path):
            if isinstance(item, LogHeader):
                header = item
                continue
            payloads.append(item.payload)
            if len(payloads) >= max_records:
                break
    except LogFileError:
        return None
    if header is None:
        return None
    times: list[int] = []
    for run in _runs(header.framing, payloads):
        if run is not None:
            times.extend(run[2])
    steps = sorted(b - a for a, b in zip(times, times[1:], strict=False) if 0 < b - a <= 1_000_000)
    if len(steps) < 8:
        return None
    return 1e6 / steps[len(steps) // 2]


def describe_log(info: LogContents, *, marker_names: dict[int, str] | None = None) -> str:
    """The text ``facestream inspect FILE.log`` prints."""
    h = info.header
    names = marker_names or {}
    lines = [
        f"{info.path}",
        f"  replay log, format version {h.format_version}, framing {h.framing}, "
        f"{h.rate_hz:g} Hz, layout {h.layout_name}",
        f"  started {h.start_time_utc} (UTC); source {h.source or '-'}",
        f"  model {h.model_id or '-'}",
    ]
    for key, value in sorted(h.extra.items()):
        lines.append(f"  {key}: {value}")
    rate = info.device_rate_hz
    lines.append(
        f"  duration {info.duration_s:.2f} s; {info.records} records, {info.frames} frames"
        + (f" (frames {info.first_frame}..{info.last_frame})" if info.frames else "")
        + (f", {rate:.1f} frames/s by device time" if rate == rate else "")
    )
    lines.append(
        f"  frame counter: {info.gaps} gap(s), {info.missing_frames} frame(s) missing, "
        f"{info.repeats} repeat(s), {info.out_of_order} late, {info.resets} reset(s), "
        f"{info.wraps} wrap(s)"
    )
    if info.corrupt_packets:
        lines.append(f"  corrupt packets {info.corrupt_packets}")
    shown = ", ".join(f"{names[i]} ({i})" if i in names else str(i) for i in info.marker_ids)
    lines.append(
        f"  markers ({len(info.marker_ids)}): {shown or 'none'}"
        + (
            f"; the marker set changed {info.marker_set_changes} time(s)"
            if info.marker_set_changes
            else ""
        )
    )
    if info.annotations:
        shown_events = ", ".join(f"{t:.3f} s {text!r}" for t, text in info.annotations[:20])
        more = len(info.annotations) - 20
        lines.append(
            f"  annotations ({len(info.annotations)}): {shown_events}"
            + (f" ... and {more} more" if more > 0 else "")
        )
    for text in info.damage:
        lines.append(f"  damage: {text}")
    return "\n".join(lines)
