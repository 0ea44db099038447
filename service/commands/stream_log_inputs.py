"""``stream-log`` from an XDF session or a replay log: XDF in, and cuts by annotation.

* ``facestream stream-log recording.xdf --model model.npz --out s.log
  [--stream NAME] [--annotation TEXT]``: the XDF mocap stream
  (:func:`facestream.service.xdf_input.read_xdf_mocap`: channel markers
  matched to the layout, units to mm) goes through
  :func:`facestream.service.commands.stream_log.build_stream_log` like a C3D
  sentence; the samples of the file's Markers streams become annotation
  records of the log (version 2), on the frames' clock.
* ``facestream stream-log session.log --model model.npz --out trial12.log
  --annotation "trial 12"``: the span of a recorded log from that annotation
  to the next one, its records and annotation copied as they are.

``--annotation TEXT`` keeps the span from the first annotation whose text is
TEXT to the next annotation (or the end): the records whose receive time lies
in it, with their original times. Without it the whole input is written.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from facestream.calibration.model_file import RegionModelFile, load_model
from facestream.protocol.replay_log import LogAnnotation
from facestream.service.commands._conventions import refuse_overwrite
from facestream.service.logfile import LogWriter, ReadLogResult, annotation_span, read_log

__all__ = ["copy_log", "run_from_file"]


def copy_log(
    source: ReadLogResult,
    out: Path,
    *,
    annotations: Sequence[LogAnnotation] = (),
    span_us: tuple[int, int | None] | None = None,
    overwrite: bool = False,
    extra: dict[str, Any] | None = None,
) -> tuple[int, int]:
    """Write ``source``'s records (within ``span_us``) and annotations into a new log.

    Parameters
    ----------
    source : ReadLogResult
        A log read with :func:`facestream.service.logfile.read_log`.
    out : Path
        The log to create.
    annotations : sequence of LogAnnotation
        Annotations besides the source's own (merged by time).
    span_us : (int, int or None), optional
        Keep records and annotations with ``start <= time < end`` (None: to the end).
    overwrite : bool
        Replace an existing ``out``.
    extra : dict, optional
        Keys added to the header's metadata.

    Returns
    -------
    records, annotations : int
        How many of each were written.
    """
    marks = sorted([*source.annotations, *annotations], key=lambda a: a.time_us)
    start, end = span_us if span_us is not None else (0, None)

    def inside(t: int) -> bool:
        return t >= start and (end is None or t < end)

    marks = [a for a in marks if inside(a.time_us)]
    header = source.header
    meta = {**header.extra, **(extra or {})}
    version = 2 if marks or header.format_version >= 2 else 1
    header = dataclasses.replace(header, extra=meta, format_version=version)
    n_records = 0
    with LogWriter(out, header, overwrite=overwrite, flush_interval_s=None) as log:
        j = 0
        for rec in source.records:
            t = rec.receive_time_us
            while j < len(marks) and marks[j].time_us <= t:
                log.append_annotation(marks[j].time_us, marks[j].text)
                j += 1
            if inside(t):
                log.append(t, rec.payload)
                n_records += 1
        for a in marks[j:]:
            log.append_annotation(a.time_us, a.text)
    return n_records, len(marks)


def _tmp_beside(out: Path) -> Path:
    fd, name = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent)
    os.close(fd)
    os.unlink(name)  # LogWriter creates it (it refuses an existing file)
    return Path(name)


def run_from_file(args: argparse.Namespace, error: type[Exception]) -> int:
    """``stream-log`` of an ``.xdf`` or ``.log`` input (``error``: the command's error type)."""
    inp = Path(args.input)
    out = Path(args.out)
    if not inp.is_file():
        raise error(f"input {inp} not found")
    refuse_overwrite([out], force=args.force, error=error)
    model_path = Path(args.model)
    if not model_path.is_file():
        raise error(f"model file {model_path} not found")
    model = load_model(model_path)
    if inp.suffix.lower() == ".log":
        if not args.annotation:
            raise error(f"{inp}: a replay log is only cut, by --annotation TEXT")
        if args.stream:
            raise error("--stream names a stream of an .xdf input")
        source = read_log(inp)
        span = annotation_span(source.annotations, args.annotation, what=str(inp))
        n, k = copy_log(
            source,
            out,
            span_us=span,
            overwrite=args.force,
            extra={"cut_from": str(inp), "cut_annotation": args.annotation},
        )
        if not args.quiet:
            print(
                f"wrote {out}: {n} records and {k} annotation(s) of {inp} from "
                f"{args.annotation!r} to the next annotation"
            )
        return 0
    return _run_xdf(args, model, inp, out, error)


def _run_xdf(
    args: argparse.Namespace, model: RegionModelFile, inp: Path, out: Path, error: type[Exception]
) -> int:
    # Lazy: stream_log imports this module (a cycle at import time), and
    # xdf_input loads pyxdf, which a replay-log input must not pay.
    from facestream.calibration.recording_labels import load_label_map
    from facestream.service.commands.stream_log import build_stream_log
    from facestream.service.xdf_input import XdfInputError, read_xdf_mocap

    label_map = load_label_map(args.label_map) if getattr(args, "label_map", None) else None
    try:
        mocap = read_xdf_mocap(inp, args.stream, model.layout, label_map=label_map)
    except XdfInputError as exc:
        raise error(str(exc)) from None
    # On the log's clock: device time 0 is the stream's first sample.
    marks = [LogAnnotation(max(0, round(t * 1e6)), text[:1000]) for t, text in mocap.annotations]
    span = (
        annotation_span(marks, args.annotation, what=f"{inp} (its Markers streams)")
        if args.annotation
        else None
    )
    tmp = _tmp_beside(out)
    try:
        summary = build_stream_log(
            model,
            [mocap],
            tmp,
            framing=args.framing,
            first_frame=args.first_frame,
            source=f"xdf:{inp}#{mocap.name}",
        )
        n, k = copy_log(
            read_log(tmp),
            out,
            annotations=marks,
            span_us=span,
            overwrite=args.force,
            extra={"xdf_stream": mocap.name, "xdf_missing_markers": list(mocap.missing)},
        )
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink()
    if not args.quiet:
        cut = f", {args.annotation!r} to the next annotation" if args.annotation else ""
        missing = (
            f"; layout markers not in the stream: {', '.join(mocap.missing)}"
            if (mocap.missing)
            else ""
        )
        print(
            f"wrote {out}: {n} of {summary['frames']} frames of XDF stream {mocap.name!r} "
            f"({mocap.rate_hz:g} Hz){cut}, {k} annotation(s), {len(summary['marker_ids'])} "
            f"markers{missing}" + (f"; {mocap.unit_note}" if mocap.unit_note else "")
        )
    return 0
