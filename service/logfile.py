"""Replay-log files on disk: the thin IO wrapper around ``facestream.protocol.replay_log``.

The byte format and its parser live in :mod:`facestream.protocol.replay_log` (sans-IO);
this module only opens, writes, flushes and reads files.

Writing. :class:`LogWriter` creates the file atomically: the header is
written to a temporary file in the same folder, fsynced and renamed into
place, so a file at the log's path always starts with a complete header.
Records are then appended unbuffered: each one reaches the OS in one write,
so a killed process loses no appended record, and only the last, partially
written record can be damaged (the reader recovers everything before it).
Durability against a power cut needs fsync: the server's recorder calls
:meth:`LogWriter.sync` every 0.5 s off the event loop; :meth:`LogWriter.close`
fsyncs too.

Reading. :func:`read_log` feeds the file through
:class:`facestream.protocol.replay_log.LogDecoder` in chunks and returns a
:class:`ReadLogResult` with the header, the records, whether the last record
was cut short, and how many damaged regions were skipped. Damage after the
header never raises; a file that is not a replay log raises
:class:`LogFileError` with a message naming the file.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

from facestream.calibration.atomic_file import atomic_write_bytes
from facestream.protocol.errors import ProtocolError
from facestream.protocol.replay_log import (
    CorruptRecord,
    LogAnnotation,
    LogDecoder,
    LogHeader,
    LogRecord,
    encode_annotation,
    encode_header,
    encode_record,
)

__all__ = [
    "LogFileError",
    "LogWriter",
    "ReadLogResult",
    "Replay",
    "annotation_span",
    "iter_log",
    "open_recording",
    "read_log",
    "read_replay",
]

_READ_CHUNK = 1 << 16


class LogFileError(ValueError):
    """A replay-log file cannot be created or read; the message names the file."""


class LogWriter:
    """Append records to a new replay log.

    Parameters
    ----------
    path : str or Path
        The log file to create.
    header : LogHeader
        Metadata written once, atomically, at the start of the file.
    overwrite : bool, optional
        Replace an existing file (default: refuse).
    flush_interval_s : float or None, optional
        When set, :meth:`append` fsyncs the file once this many seconds
        passed since the last sync (default 1.0). ``None`` leaves
        :meth:`sync` to the caller. Records reach the OS on every append
        either way (the file is unbuffered).

    Examples
    --------
    >>> with LogWriter("x.log", header) as log:          # doctest: +SKIP
    ...     log.append(receive_time_us, payload)
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        header: LogHeader,
        *,
        overwrite: bool = False,
        flush_interval_s: float | None = 1.0,
    ) -> None:
        self.path = Path(path)
        self.header = header
        self.records = 0
        self._flush_interval_s = flush_interval_s
        exists = LogFileError(f"{self.path}: already exists (pass overwrite=True to replace it)")
        if self.path.exists() and not overwrite:
            raise exists
        folder = self.path.parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
            if overwrite:
                atomic_write_bytes(self.path, encode_header(header))
            else:
                self._create_exclusive(encode_header(header), exists)
            # Unbuffered: each record reaches the OS in one write() as soon as it is
            # appended, so a killed process loses at most the record being written.
            self._file = open(self.path, "ab", buffering=0)  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise LogFileError(f"{self.path}: cannot create replay log: {exc}") from exc
        self._last_flush = time.monotonic()
        # sync() may run in an executor thread while the loop closes the file.
        self._sync_lock = threading.Lock()

    def _create_exclusive(self, header_bytes: bytes, exists: LogFileError) -> None:
        # The header goes to a private temporary file first, then link() puts
        # it at the path: link fails if the path exists, so of many writers
        # racing for one path exactly one wins (O_EXCL semantics), and the
        # file at the path always starts with a complete header.
        fd, tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", dir=self.path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(header_bytes)
                f.flush()
                os.fsync(f.fileno())
            os.chmod(tmp, 0o644)
            try:
                os.link(tmp, self.path)
            except FileExistsError:
                raise exists from None
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)

    @property
    def closed(self) -> bool:
        return self._file.closed

    def append(self, receive_time_us: int, payload: bytes | bytearray | memoryview) -> None:
        """Append one record.

        Parameters
        ----------
        receive_time_us : int
            Microseconds since ``header.start_unix_ns``.
        payload : bytes-like
            The received bytes (at most 65536).
        """
        if self._file.closed:
            raise LogFileError(f"{self.path}: append() after close()")
        self._write(encode_record(receive_time_us, bytes(payload)))

    def append_annotation(self, time_us: int, text: str) -> None:
        """Append one annotation record (a version-2 log only).

        Parameters
        ----------
        time_us : int
            When it arrived, on the clock of the records' ``receive_time_us``.
        text : str
            The annotation (at most 4096 UTF-8 bytes).

        Raises
        ------
        LogFileError
            The log's header is version 1, or the file is closed.
        """
        if self.header.format_version < 2:
            raise LogFileError(
                f"{self.path}: a version-1 log holds no annotations (write it with "
                "format_version=2)"
            )
        if self._file.closed:
            raise LogFileError(f"{self.path}: append_annotation() after close()")
        self._write(encode_annotation(LogAnnotation(int(time_us), text)))

    def _write(self, record: bytes) -> None:
        data = memoryview(record)
        start = self._file.tell()
        try:
            while data:  # a raw write may be short; finish the record before returning
                written = self._file.write(data)
                data = data[written or 0 :]
        except OSError:
            # A full disk cut the record short: take it back, so that once
            # space returns the log goes on with whole records only.
            with contextlib.suppress(OSError):
                self._file.truncate(start)
                self._file.seek(start)
            raise
        self.records += 1
        if self._flush_interval_s is not None:
            now = time.monotonic()
            if now - self._last_flush >= self._flush_interval_s:
                self.sync()

    def flush(self) -> None:
        """Kept for writers that buffer; records already reach the OS on append."""

    def sync(self) -> None:
        """fsync the file, so records survive a power loss too (blocking: call it
        from an executor in asyncio code)."""
        with self._sync_lock:
            if not self._file.closed:
                os.fsync(self._file.fileno())
                self._last_flush = time.monotonic()

    def close(self) -> None:
        """Flush, fsync and close. Idempotent."""
        with self._sync_lock:
            if self._file.closed:
                return
            try:
                os.fsync(self._file.fileno())
            finally:
                self._file.close()

    def __enter__(self) -> LogWriter:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


@dataclass
class ReadLogResult:
    """What :func:`read_log` found in a file.

    Attributes
    ----------
    header : LogHeader
    records : list of LogRecord
        Every intact record, in file order.
    truncated : bool
        The last record was cut short (a crash mid-write); it is not in ``records``.
    corrupt_records : int
        Damaged regions skipped between intact records.
    errors : list of str
        One message per damaged region or truncation, each naming the file.
    path : Path
    annotations : list of LogAnnotation
        The annotation records of a version-2 log, in file order.
    """

    header: LogHeader
    records: list[LogRecord]
    truncated: bool
    corrupt_records: int
    errors: list[str] = field(default_factory=list)
    path: Path | None = None
    annotations: list[LogAnnotation] = field(default_factory=list)


class _Reader:
    """Drive a LogDecoder over a file, collecting the damage report."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.annotations: list[LogAnnotation] = []  # collected, never yielded
        self.decoder = LogDecoder()
        self.errors: list[str] = []
        self.corrupt_records = 0
        self.truncated = False

    def __iter__(self) -> Iterator[LogHeader | LogRecord]:
        p = self.path
        try:
            f = open(p, "rb")  # noqa: SIM115 - closed in finally
        except OSError as exc:
            raise LogFileError(f"{p}: cannot open replay log: {exc}") from exc
        try:
            while True:
                try:
                    chunk = f.read(_READ_CHUNK)
                except OSError as exc:
                    raise LogFileError(f"{p}: read error: {exc}") from exc
                if not chunk:
                    break
                self.decoder.feed(chunk)
                yield from self._events()
            try:
                end = self.decoder.close()
            except ProtocolError as exc:
                raise LogFileError(f"{p}: not a valid facestream replay log: {exc}") from None
            yield from self._events()
            if self.decoder.header is None:
                raise LogFileError(f"{p}: not a valid facestream replay log: no header")
            if end.truncated:
                self.truncated = True
                self.errors.append(f"{p}: {end.detail}")
        finally:
            f.close()

    def _events(self) -> Iterator[LogHeader | LogRecord]:
        try:
            for ev in self.decoder.events():
                if isinstance(ev, LogAnnotation):
                    self.annotations.append(ev)
                    continue
                if isinstance(ev, CorruptRecord):
                    self.corrupt_records += 1
                    self.errors.append(
                        f"{self.path}: damaged record at offset {ev.offset} ({ev.reason.value}): "
                        f"{ev.detail}"
                    )
                    continue
                yield ev
        except ProtocolError as exc:
            raise LogFileError(f"{self.path}: not a valid facestream replay log: {exc}") from None


def iter_log(
    path: str | os.PathLike[str],
    *,
    errors: list[str] | None = None,
    annotations: list[LogAnnotation] | None = None,
) -> Iterator[LogHeader | LogRecord]:
    """Stream a log: yield its header first, then its intact records, reading in chunks.

    Parameters
    ----------
    path : str or Path
    errors : list of str, optional
        Receives one message per damaged region and one for a truncated end,
        each naming the file.
    annotations : list of LogAnnotation, optional
        Receives the annotation records (version-2 logs) as they are read.

    Raises
    ------
    LogFileError
        If the file cannot be opened or does not start with a valid header.
    """
    reader = _Reader(Path(path))
    for ev in reader:
        if errors is not None and reader.errors:
            errors.extend(reader.errors)
            reader.errors.clear()
        if annotations is not None and reader.annotations:
            annotations.extend(reader.annotations)
            reader.annotations.clear()
        yield ev
    if errors is not None:
        errors.extend(reader.errors)
    if annotations is not None:
        annotations.extend(reader.annotations)


def read_log(path: str | os.PathLike[str]) -> ReadLogResult:
    """Read a whole replay log, recovering what a crash or damage left intact.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    ReadLogResult

    Raises
    ------
    LogFileError
        If the file cannot be read or has no valid header. Damage after the
        header is reported in the result, never raised.
    """
    reader = _Reader(Path(path))
    header: LogHeader | None = None
    records: list[LogRecord] = []
    for ev in reader:
        if isinstance(ev, LogHeader):
            header = ev
        else:
            records.append(ev)
    assert header is not None  # _Reader raises when the header is missing
    return ReadLogResult(
        header,
        records,
        reader.truncated,
        reader.corrupt_records,
        reader.errors,
        reader.path,
        reader.annotations,
    )


@dataclass
class Replay:
    """A replay log read into memory for ``serve --source replay://``.

    Attributes
    ----------
    kind : str
        Framing of the payloads: ``serial``, ``udp`` or ``osc``.
    records : list of (int, bytes)
        ``(receive_time_us, payload)`` in file order.
    header : LogHeader
        The log's metadata.
    notes : list of str
        Truncation and corruption reports for the operator.
    annotations : list of LogAnnotation
        The log's annotation records (version 2), in file order.
    """

    kind: str
    records: list[tuple[int, bytes]]
    header: LogHeader
    notes: list[str] = field(default_factory=list)
    annotations: list[LogAnnotation] = field(default_factory=list)


def read_replay(path: str | os.PathLike[str]) -> Replay:
    """Read every record of a replay log, its damaged tail recovered.

    Raises
    ------
    LogFileError
        The file is missing or is not a facestream replay log.
    """
    p = Path(path)
    if not p.is_file():
        raise LogFileError(f"replay log {p} not found")
    result = read_log(p)
    records = [(r.receive_time_us, r.payload) for r in result.records]
    notes = list(result.errors)
    if result.truncated and not notes:
        notes.append(f"{p}: last record cut short; replaying the {len(records)} complete records")
    return Replay(result.header.framing, records, result.header, notes, result.annotations)


def open_recording(
    path: str | os.PathLike[str], header: LogHeader, *, overwrite: bool = False
) -> LogWriter:
    """Create a replay log for the server's recorder (overwrites a file only when asked).

    The recorder's clock: ``receive_time_us`` counts from the server start,
    and the header's ``start_unix_ns`` is the wall clock at that moment. The
    recorder syncs on its own timer, off the loop, so the writer does no
    check per packet (``flush_interval_s=None``). ``overwrite``: ``serve --force``.
    """
    return LogWriter(Path(path), header, flush_interval_s=None, overwrite=overwrite)


def annotation_span(
    annotations: list[LogAnnotation], text: str, *, what: str = "the log"
) -> tuple[int, int | None]:
    """The span an annotation holds: from its time to the next annotation's, µs.

    Parameters
    ----------
    annotations : list of LogAnnotation
        In file (time) order.
    text : str
        The annotation, exactly (``"trial 12"``); its first occurrence.
    what : str
        Names the file in the error.

    Returns
    -------
    start_us, end_us : int, int or None
        ``end_us`` is None for the last annotation (the span runs to the end).

    Raises
    ------
    LogFileError
        No annotation has that text (the message lists a few that exist).
    """
    for i, a in enumerate(annotations):
        if a.text == text:
            end = annotations[i + 1].time_us if i + 1 < len(annotations) else None
            return a.time_us, end
    known = ", ".join(repr(a.text) for a in annotations[:8]) or "none"
    more = f" (and {len(annotations) - 8} more)" if len(annotations) > 8 else ""
    raise LogFileError(f"{what}: no annotation {text!r}; its annotations: {known}{more}")
