"""``facestream inspect``: report what marker files hold and how they match a layout.

For each file (``.c3d`` or ``.trc``; a folder stands for its sentence files)
it prints the markers, the rate, the frames, the gaps per marker, the units
and which labels matched the layout (exactly, after dropping a vendor prefix
such as ``Subject:``, case-insensitively, or through ``--label-map``), and
how the head markers (FH_R, FH_C, FH_L, NBR where the layout has them) move:
how far, how far from the layout, their rigid-fit RMS and each one's drift
against the others, with a warning when they are not rigid. With
``--session`` each folder is also loaded as one session, the way
``calibrate`` and ``clean`` load it, and the head alignment, the gap model
with its leave-out fill error and the frames dropped are printed. A file
that matches no layout marker is reported as such, with a hint. A file that
cannot be read at all gets its error in the report and one line on stderr,
and the exit code is 1; the other files are still reported.

A replay log (``.log``, from ``serve --record`` or ``stream-log``) gets its
header (framing, rate, layout, model id, start time, the note), its duration,
frames, the gaps in the frame counter and its markers. A model file
(``.npz``, from ``calibrate``) gets its summary: id, layout, rate, the
selected and head markers, the errors and where it was trained.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from facestream.calibration.layout import LayoutError, load_layout, parse_layout_csv
from facestream.calibration.model_file import FORMAT_VERSION, ModelFileError, load_model
from facestream.service.commands._conventions import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    CommandError,
    error_line,
    plain_text,
)
from facestream.service.commands._loader_options import DEFAULT_HEAD_MARKERS
from facestream.service.logfile import LogFileError
from facestream.service.recording_files import describe_log, read_log_contents


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "inspect",
        help="print what marker files (rate, frames, gaps, units, layout match), replay logs "
        "(header, duration, frames, counter gaps, markers) and model files hold",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "files",
        nargs="+",
        metavar="FILE",
        help="C3D/TRC files or folders of them, replay logs (.log), model files (.npz)",
    )
    p.add_argument("--layout", default=None, help="layout CSV (default: the 57-marker face)")
    p.add_argument(
        "--label-map",
        default=None,
        metavar="F",
        help="CSV or JSON mapping vendor labels to layout names",
    )
    p.add_argument("--brief", action="store_true", help="one line per file")
    p.add_argument(
        "--session",
        action="store_true",
        help="also load each folder as one session with the default loader options (head "
        "alignment, pose filter, gap model and its leave-out fill error, frames dropped)",
    )
    p.set_defaults(func=run)


def describe_log_file(path: Path) -> str:
    """A replay log's header, duration, frames, counter gaps and markers."""
    contents = read_log_contents(path)
    names: dict[int, str] = {}
    csv = contents.header.layout_csv
    if csv:
        try:
            log_layout = parse_layout_csv(csv, name=contents.header.layout_name, source=str(path))
            names = dict(zip(log_layout.ids, log_layout.names, strict=True))
        except (LayoutError, ValueError):
            pass  # the ids are shown without names
    return describe_log(contents, marker_names=names)


def describe_model_file(path: Path) -> str:
    """A model file's summary (``facestream inspect model.npz``)."""
    m = load_model(path)
    lay = m.layout
    named = [f"{lay.names[lay.index_of_id(i)]} ({i})" for i in m.selected_ids]
    heads = [f"{lay.names[lay.index_of_id(i)]} ({i})" for i in m.head_marker_ids]
    metrics, prov = m.metrics, m.provenance
    lines = [
        f"{path}",
        f"  region model {m.model_id}, format version {FORMAT_VERSION}",
        f"  layout {lay.name} ({lay.n_markers} markers); rate {m.rate_hz:g} Hz; method {m.method}",
        f"  selected (k={m.k}, in order): {', '.join(named)}",
        f"  head markers: {', '.join(heads) or 'none (head motion is not removed)'}",
    ]
    rms = [
        f"{label} {metrics[key]:.3f} mm"
        for label, key in (("train", "train_rms_mm"), ("held-out", "heldout_rms_mm"))
        if isinstance(metrics.get(key), int | float)
    ]
    if rms:
        lines.append(f"  RMS error: {', '.join(rms)}")
    if m.mesh is not None:
        lines.append(
            f"  mesh {m.mesh.vertices_mm.shape[0]} vertices ({m.mesh.source}), registration "
            f"residual {m.mesh.registration_residual_mm:.2f} mm"
        )
    else:
        lines.append("  mesh: none")
    if prov:
        files = len(prov.get("train_files") or [])
        lines.append(
            f"  created {prov.get('created_utc', '-')} by facestream "
            f"{prov.get('facestream_version', '-')}; {files} training file(s), sentences "
            f"{_ranges(prov.get('train_sentences') or [])}"
        )
        if prov.get("command"):
            lines.append(f"  command: {prov['command']}")
    return "\n".join(lines)


def _ranges(numbers: list[int]) -> str:
    """``[1, 2, 3, 5]`` -> ``1-3,5``."""
    spans: list[list[int]] = []
    for n in sorted({int(x) for x in numbers}):
        if spans and spans[-1][1] == n - 1:
            spans[-1][1] = n
        else:
            spans.append([n, n])
    return ",".join(f"{a}-{b}" if b > a else str(a) for a, b in spans) or "-"


def _expand(paths: list[str]) -> list[Path]:
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import sentence_files

    out: list[Path] = []
    for s in paths:
        p = Path(s)
        out.extend(sentence_files(p) if p.is_dir() else [p])
    return out


def run(args: argparse.Namespace) -> int:
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import RecordingError, inspect_file, load_label_map

    layout = load_layout(args.layout)
    label_map = load_label_map(args.label_map) if args.label_map else None
    heads = [h for h in DEFAULT_HEAD_MARKERS if h in layout.names]
    files = _expand(args.files)
    if not files:
        raise CommandError(f"no marker files found in {', '.join(args.files)}")
    failures = 0
    for path in files:
        if path.suffix.lower() in (".log", ".npz"):
            try:
                print(
                    describe_log_file(path)
                    if path.suffix.lower() == ".log"
                    else describe_model_file(path)
                )
            except (LogFileError, ModelFileError) as exc:
                print(f"{path}\n  error: {exc}")
                print(error_line("inspect", exc), file=sys.stderr)
                failures += 1
            continue
        try:
            _, report = inspect_file(path, layout, label_map=label_map, head_marker_names=heads)
        except RecordingError as exc:
            # In the report, and on stderr for whoever only checks the exit code.
            print(f"{path}\n  error: {exc}")
            print(error_line("inspect", exc), file=sys.stderr)
            failures += 1
            continue
        if args.brief:
            m = report.match
            n_gaps = sum(1 for g in report.gaps_per_marker.values() if g[0])
            print(
                f"{path}: {len(report.file_labels)} markers, {report.source_rate_hz:g} Hz, "
                f"{report.source_frames} frames, {report.units}, {n_gaps} markers with gaps, "
                f"{len(m.matched)}/{layout.n_markers} layout markers matched"
            )
        else:
            print(report.format_text(layout_name=layout.name, n_layout=layout.n_markers))
    if len(files) > 1:
        print(f"{len(files)} files, {failures} unreadable")
    if args.session:
        failures += _sessions(args.files, layout, label_map, heads)
    return EXIT_BAD_INPUT if failures else EXIT_OK


def _sessions(paths: list[str], layout: Any, label_map: Any, heads: list[str]) -> int:
    """Load each folder as one session and print what loading did; the number that failed."""
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recording_report import summarize_session
    from facestream.calibration.recordings import RecordingError, load_session

    failed = 0
    for folder in (Path(s) for s in paths if Path(s).is_dir()):
        try:
            recs = load_session(folder, layout, label_map=label_map, head_marker_names=heads,
                                head_alignment="auto")
        except RecordingError as exc:
            print(f"session {folder}: error: {exc}")
            print(error_line("inspect", exc), file=sys.stderr)
            failed += 1
            continue
        print(f"session {folder} ({len(recs)} files, loaded as calibrate loads it):")
        for line in summarize_session([r.report for r in recs]):
            print(f"  {line}")
    return failed
