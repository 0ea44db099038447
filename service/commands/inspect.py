"""``facestream inspect``: report what marker files hold and how they match a layout.

For each file (``.c3d`` or ``.trc``; a folder stands for its sentence files)
it prints the markers, the rate, the frames, the gaps per marker, the units
and which labels matched the layout (exactly, after dropping a vendor prefix
such as ``Subject:``, case-insensitively, or through ``--label-map``). A file
that matches no layout marker is reported as such, with a hint; the exit code
is nonzero only when a file cannot be read at all.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from facestream.calibration.layout import LayoutError, load_layout


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "inspect",
        help="print markers, rate, frames, gaps, units and layout match of marker files",
        description=__doc__,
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
    from facestream.calibration.recordings import sentence_files

    out: list[Path] = []
    for s in paths:
        p = Path(s)
        out.extend(sentence_files(p) if p.is_dir() else [p])
    return out


def run(args: argparse.Namespace) -> int:
    from facestream.calibration.recordings import RecordingError, inspect_file, load_label_map

    try:
        layout = load_layout(args.layout)
        label_map = load_label_map(args.label_map) if args.label_map else None
    except (LayoutError, RecordingError) as exc:
        print(f"facestream inspect: {exc}", file=sys.stderr)
        return 2
    try:
        files = _expand(args.files)
    except RecordingError as exc:
        print(f"facestream inspect: {exc}", file=sys.stderr)
        return 1
    if not files:
        print("facestream inspect: no marker files found", file=sys.stderr)
        return 1
    failures = 0
    for path in files:
        try:
            _, report = inspect_file(path, layout, label_map=label_map)
        except RecordingError as exc:
            print(f"{path}\n  error: {exc}")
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
    return 1 if failures else 0
