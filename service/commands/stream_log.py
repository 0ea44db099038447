"""``facestream stream-log``: turn a C3D session into a replayable stream log.

A device streams only the model's selected markers (plus its head-fixed
reference markers). This command plays that device from a full recording:
it loads every sentence of a session (``facestream.calibration.recordings.load_session``,
resampled to the model's rate (120 Hz unless calibrated with ``--rate``), head
coordinates, NaN where a marker is missing), keeps the model's ``selected_ids``
followed by its ``head_marker_ids``, and writes one version-1 marker packet per
frame into a replay log
(``facestream.protocol.replay_log`` format, via ``facestream.service.logfile.LogWriter``).

The sentences are *not* head-aligned here: a device streams lab coordinates,
so the log carries them as recorded, with the head markers, and the server
removes head motion on the model's ``head_marker_ids`` as it would live.
There is therefore no ``--head-markers`` (nor ``--rest-frames``: the rest
pose is the model's); the other loader options (``--label-map``,
``--max-gap-ms``, ``--no-resample``, ``--layout``; see ``docs/loading.md``)
are the same as for ``calibrate``. A session whose head markers move while
the model has none gets a warning: the server could not remove that motion.

Frame numbers run on across sentences without a break, from ``--first-frame``;
``device_time_us`` is the frame index at the model's rate
(``round(frame_index * 1e6 / rate_hz)``), and each record's receive time equals
its frame's device time, so a replay paces the frames exactly as captured.
With ``--framing serial`` each record holds one COBS frame with its 0x00
delimiter; with ``--framing udp`` one bare packet (a datagram).

Other inputs (``service/commands/stream_log_inputs.py``): ``recording.xdf``, a
LabRecorder session, converts its mocap stream (``--stream NAME``, default the
only MoCap stream; channel markers matched to the layout) and keeps its
Markers streams as annotations; a replay log ``.log`` is cut. ``--annotation
TEXT`` keeps the span from that annotation to the next (``docs/loading.md``
section 8).

Example::

    facestream stream-log --model model.npz --input data/synth/b \\
        --out replay_logs/b.log --sentences 31-50
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.matrix import parse_sentence_range
from facestream.calibration.model_file import RegionModelFile, load_model
from facestream.protocol.frames import MarkerFrame
from facestream.protocol.marker_packet import encode_packet, encode_serial
from facestream.protocol.replay_log import LogHeader
from facestream.service.commands._conventions import CommandError, plain_text, refuse_overwrite
from facestream.service.commands._loader_options import (
    DEFAULT_HEAD_MARKERS,
    add_loader_arguments,
    loader_options,
)
from facestream.service.logfile import LogWriter

RATE_HZ = 120.0
"""The default model rate; a log is written at its model's rate (``calibrate --rate``)."""

__all__ = ["StreamLogError", "build_stream_log", "register", "run", "streamed_ids"]


class StreamLogError(CommandError, ValueError):
    """A user-facing problem with the stream-log inputs (exit code 1)."""


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "stream-log",
        help="write a replay log of the selected markers from a C3D session or an XDF recording",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--model", required=True, help="region model file (facestream calibrate)")
    given = p.add_mutually_exclusive_group(required=True)
    given.add_argument(
        "source",
        nargs="?",
        metavar="INPUT",
        help="recording.xdf (LabRecorder) or a replay log to cut; or give --input",
    )
    given.add_argument("--input", help="folder (or file) of sentence recordings, .xdf or .log")
    p.add_argument(
        "--stream",
        metavar="NAME",
        help="the XDF stream to convert (default: the file's only MoCap stream)",
    )
    p.add_argument(
        "--annotation",
        metavar="TEXT",
        help="keep only the span from the annotation TEXT to the next one (an .xdf's "
        "Markers streams, or a replay log's annotations), e.g. 'trial 12'",
    )
    p.add_argument("--out", required=True, help="replay log to create")
    p.add_argument(
        "--framing",
        choices=("serial", "udp"),
        default="serial",
        help="record payloads as COBS serial frames (default) or bare UDP packets",
    )
    p.add_argument(
        "--sentences",
        default="all",
        help="sentence numbers to include, 1-based, in the order given (e.g. '31-50', "
        "'1,3,5-7'); default all",
    )
    p.add_argument("--first-frame", type=int, default=0, help="frame number of the first frame")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument("--quiet", action="store_true", help="print nothing on success")
    add_loader_arguments(
        p,
        rest_frames=False,
        head_markers=False,
        layout_help="layout CSV; must match the model's layout (default: the model's)",
    )
    p.set_defaults(func=run)


def streamed_ids(model: RegionModelFile) -> tuple[int, ...]:
    """Selected ids, then the head marker ids not already selected."""
    ids = list(model.selected_ids)
    ids.extend(i for i in model.head_marker_ids if i not in ids)
    return tuple(int(i) for i in ids)


def build_stream_log(
    model: RegionModelFile,
    recordings: list[Any],
    out: Path,
    *,
    framing: str = "serial",
    sentence_numbers: list[int] | None = None,
    first_frame: int = 0,
    source: str = "",
    overwrite: bool = False,
    start_unix_ns: int | None = None,
) -> dict[str, Any]:
    """Write the stream log; return a summary (frames, bytes, sentences).

    Parameters
    ----------
    model : RegionModelFile
        Supplies the layout, ``selected_ids``, ``head_marker_ids`` and ``model_id``.
    recordings : list of Recording
        The session's sentences in sentence order (positions (n_frames, n, 3), mm).
    out : Path
        Log file to create.
    framing : {"serial", "udp"}
    sentence_numbers : list of int, optional
        1-based sentence numbers to include (default all).
    first_frame : int
        Frame number of the first frame written.
    source : str
        The header's ``source`` field.
    overwrite : bool
        Replace an existing file.
    start_unix_ns : int, optional
        Header start time (default: now).
    """
    layout = model.layout
    rate_hz = float(getattr(model, "rate_hz", RATE_HZ))  # the model's (calibrate --rate)
    ids = streamed_ids(model)
    cols = np.array(layout.indices_of_ids(list(ids)), dtype=np.intp)
    numbers = sentence_numbers or list(range(1, len(recordings) + 1))
    for rec in (recordings[n - 1] for n in numbers):
        if abs(float(rec.rate_hz) - rate_hz) > 1e-6 * rate_hz:
            raise StreamLogError(f"{rec.name}: recorded at {rec.rate_hz} Hz, expected {rate_hz:g}")
        if rec.positions_mm.ndim != 3 or rec.positions_mm.shape[1:] != (layout.n_markers, 3):
            raise StreamLogError(
                f"{rec.name}: positions of shape {rec.positions_mm.shape} do not match "
                f"layout {layout.name!r} ({layout.n_markers} markers)"
            )
    encode = encode_serial if framing == "serial" else encode_packet
    # The header is written first, so the sentence table is computed up front.
    sentences: list[dict[str, Any]] = []
    start = first_frame
    for n in numbers:
        rec = recordings[n - 1]
        n_frames = int(rec.positions_mm.shape[0])
        sentences.append(
            {"number": n, "name": rec.name, "first_frame": start & 0xFFFFFFFF, "n_frames": n_frames}
        )
        start += n_frames
    header = LogHeader(
        layout_name=layout.name,
        rate_hz=rate_hz,
        source=source,
        framing=framing,
        start_unix_ns=time.time_ns() if start_unix_ns is None else start_unix_ns,
        model_id=str(model.model_id) or None,
        layout_csv=layout.to_csv_text(),
        extra={
            "generator": "facestream stream-log",
            "marker_ids": list(ids),
            "selected_ids": [int(i) for i in model.selected_ids],
            "head_marker_ids": [int(i) for i in model.head_marker_ids],
            "sentences": sentences,
        },
    )
    index = 0  # frames written: frame number offset and time base
    n_bytes = 0
    with LogWriter(out, header, overwrite=overwrite, flush_interval_s=None) as log:
        for n in numbers:
            sel = np.ascontiguousarray(recordings[n - 1].positions_mm[:, cols, :], dtype=np.float64)
            for frame_pos in sel.tolist():
                time_us = round(index * 1_000_000 / rate_hz)
                frame = MarkerFrame(
                    (first_frame + index) & 0xFFFFFFFF, time_us, ids, tuple(map(tuple, frame_pos))
                )
                payload = encode(frame)
                log.append(time_us, payload)
                n_bytes += len(payload)
                index += 1
    return {
        "frames": index,
        "payload_bytes": n_bytes,
        "sentences": sentences,
        "marker_ids": ids,
        "out": str(out),
    }


def _warn_head_motion(model: RegionModelFile, recordings: list[Any]) -> None:
    """Warn when the data moves rigidly but the model streams no head markers."""
    if len(model.head_marker_ids) >= 3:
        return
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import head_alignment_needed

    layout = model.layout
    cols = [layout.index_of_name(n) for n in DEFAULT_HEAD_MARKERS if n in layout.names]
    if len(cols) < 3:
        return
    for rec in recordings:
        needed, why = head_alignment_needed(
            rec.positions_mm[:, cols], layout.rest_positions_mm[cols]
        )
        if needed:
            print(
                f"facestream stream-log: warning: {rec.path or rec.name}: {why}, but the "
                "model has no head markers, so the server cannot remove the head motion "
                "(calibrate without --head-markers none)",
                file=sys.stderr,
            )
            return


def run(args: argparse.Namespace) -> int:
    if args.input is None:
        args.input = args.source
    if Path(args.input).suffix.lower() in (".xdf", ".log"):
        # Lazy: the XDF and log inputs (pyxdf) are paid only by those inputs.
        from facestream.service.commands.stream_log_inputs import run_from_file

        return run_from_file(args, StreamLogError)
    if args.stream or args.annotation:
        raise StreamLogError("--stream and --annotation need an .xdf or .log input")
    model_path = Path(args.model)
    if not model_path.is_file():
        raise StreamLogError(f"model file {model_path} not found")
    inp = Path(args.input)
    if not inp.exists():
        raise StreamLogError(f"input {inp} not found")
    out = Path(args.out)
    refuse_overwrite([out], force=args.force, error=StreamLogError)
    model = load_model(model_path)
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recording_report import summarize_session
    from facestream.calibration.recordings import load_session

    opts = loader_options(args, model.layout, rate_hz=float(model.rate_hz))
    recordings = list(load_session(inp, model.layout, **opts.load_kwargs()))
    if not recordings:
        raise StreamLogError(f"no sentence recordings found in {inp}")
    numbers = list(
        parse_sentence_range(args.sentences, n_sentences=len(recordings), keep_order=True)
    )
    _warn_head_motion(model, [recordings[n - 1] for n in numbers])
    summary = build_stream_log(
        model,
        recordings,
        out,
        framing=args.framing,
        sentence_numbers=numbers,
        first_frame=args.first_frame,
        source=f"c3d:{inp}",
        overwrite=args.force,
    )
    if not args.quiet:
        rate_hz = float(model.rate_hz)
        seconds = summary["frames"] / rate_hz
        print(
            f"wrote {out}: {summary['frames']} frames ({seconds:.1f} s at {rate_hz:g} Hz) "
            f"from {len(numbers)} sentence(s), {len(summary['marker_ids'])} markers "
            f"{list(summary['marker_ids'])}, {args.framing} framing, "
            f"{summary['payload_bytes']} payload bytes"
        )
        # What loading did (gaps filled, frames dropped), as calibrate and clean print it.
        for line in summarize_session([r.report for r in recordings]):
            print(f"loading: {line}")
    return 0
