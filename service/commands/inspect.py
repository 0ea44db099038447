"""``facestream inspect``: report what marker files hold and how they match a layout.

For each file (``.c3d`` or ``.trc``; a folder stands for its sentence files)
it prints the markers, the rate, the frames, the gaps per marker, the units
and which labels matched the layout (exactly, after dropping a vendor prefix
such as ``Subject:``, case-insensitively, or through ``--label-map``). A file
that matches no layout marker is reported as such, with a hint. A file that
cannot be read at all gets its error in the report and one line on stderr,
and the exit code is 1; the other files are still reported.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from facestream.calibration.layout import load_layout
from facestream.service.commands._conventions import (
    EXIT_BAD_INPUT,
    EXIT_OK,
    CommandError,
    error_line,
    plain_text,
)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "inspect",
        help="print markers, rate, frames, gaps, units and layout match of marker files",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("files", nargs="+", metavar="FILE", help="C3D/TRC files or folders of them")
    p.add_argument("--layout", default=None, help="layout CSV (default: the 57-marker face)")
    p.add_argument(
        "--label-map",
        default=None,
        metavar="F",
        help="CSV or JSON mapping vendor labels to layout names",
    )
    p.add_argument("--brief", action="store_true", help="one line per file")
    p.set_defaults(func=run)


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
    files = _expand(args.files)
    if not files:
        raise CommandError(f"no marker files found in {', '.join(args.files)}")
    failures = 0
    for path in files:
        try:
            _, report = inspect_file(path, layout, label_map=label_map)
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
    return EXIT_BAD_INPUT if failures else EXIT_OK
