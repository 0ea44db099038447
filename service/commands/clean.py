"""``facestream clean``: write the preprocessed sentence files and what was done to them.

Each SESSION (a folder of sentence files, or one file) is loaded the way
``calibrate``, ``compare`` and ``stream-log`` load it
(:func:`facestream.calibration.recordings.load_session` with the same loader
options): labels matched to the layout, units to mm, one head-alignment
decision for the session, the head pose smoothed (--pose-cutoff-hz) before
the rigid alignment into head coordinates, and gaps filled from the other
markers by the session's low-rank structure (--gap-fill). The result is
written per sentence under --out: a folder session into OUT/<folder name>/,
a file into OUT/, as C3D (missing samples with residual -1) or TRC, at the
session's own rate (its first file's; other files are resampled to it),
in mm, with the file's own labels for the layout markers. Frames that still
hold a missing marker are kept, with the marker missing; file labels that
are not layout markers are not written.

OUT/clean_report.json says, per session, what was decided (alignment, gap
model and its leave-out fill error) and, per file, the head-alignment RMS,
the drift of each head marker, the pose filter, the gaps filled with their
method and estimated error, and the frames dropped (docs/loading.md).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

from facestream.calibration.atomic_file import atomic_write_bytes
from facestream.calibration.recording_report import summarize_session
from facestream.service.commands._conventions import CommandError, plain_text, refuse_overwrite
from facestream.service.commands._loader_options import (
    LoaderOptions,
    add_loader_arguments,
    loader_options,
    native_rate_hz,
)

import facestream

__all__ = ["REPORT_NAME", "register", "run"]

#: The report written beside the cleaned files.
REPORT_NAME = "clean_report.json"
FORMATS = ("c3d", "trc")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "clean",
        help="write preprocessed sentence files (head coordinates, gaps filled) and "
        "clean_report.json",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("sessions", nargs="+", metavar="SESSION",
                   help="session folders (their sentence files) or single sentence files")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="folder to write the cleaned files and clean_report.json into")
    p.add_argument("--format", choices=FORMATS, default="c3d",
                   help="file format written (default c3d; missing samples get residual -1)")
    p.add_argument("--force", action="store_true",
                   help="overwrite cleaned files and a clean_report.json already in --out")
    add_loader_arguments(p, rest_frames=False)
    p.set_defaults(func=run)


def _targets(sessions: list[str], out: Path, fmt: str) -> list[tuple[Path, list[Path], Path]]:
    """(session path, its sentence files, output folder) per session; names must not collide."""
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import sentence_files

    plan = []
    for s in sessions:
        p = Path(s)
        if not p.exists():
            raise CommandError(f"no such file or folder: {p}")
        files = sentence_files(p) if p.is_dir() else [p]
        if not files:
            raise CommandError(f"{p}: no .c3d or .trc files in this folder")
        plan.append((p, files, out / p.name if p.is_dir() else out))
    seen: dict[Path, Path] = {}
    for _, files, folder in plan:
        for f in files:
            target = folder / f"{f.stem}.{fmt}"
            if target in seen:
                raise CommandError(
                    f"{f} and {seen[target]} would both be written to {target}; clean them "
                    "into different --out folders"
                )
            seen[target] = f
    return plan


def _clean_session(
    session: Path, files: list[Path], folder: Path, opts: LoaderOptions, fmt: str
) -> dict[str, Any]:
    """Load one session, write its cleaned files, return its part of the report."""
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.c3d_io import write_c3d, write_trc
    from facestream.calibration.recordings import load_session

    rate_hz, _ = native_rate_hz([files[0]])  # the session's own rate, not the model's
    recs = load_session(files, opts.layout, **replace(opts, rate_hz=rate_hz).load_kwargs())
    folder.mkdir(parents=True, exist_ok=True)
    writer = write_c3d if fmt == "c3d" else write_trc
    entries = []
    for rec in recs:
        labels = [label for _, label in rec.report.match.matched]
        target = folder / f"{rec.name}.{fmt}"
        writer(target, labels, rec.positions_mm, rec.rate_hz, units="mm")
        entries.append({"output": str(target), **rec.report.as_dict()})
    first = recs[0].report
    lines = summarize_session([r.report for r in recs])
    print(f"{session}: {len(recs)} file(s) -> {folder} ({fmt}, {rate_hz:g} Hz)")
    for line in lines:
        print(f"  {line}")
    frames = sum(r.n_frames for r in recs)
    dropped = sum(r.dropped_frames for r in recs)
    return {
        "session": str(session),
        "output_folder": str(folder),
        "rate_hz": rate_hz,
        "head_alignment": {
            "aligned": bool(first.head_markers),
            "head_markers": list(first.head_markers),
            "pose_filter": first.head_pose_filter or None,
        },
        "gap_model": {
            "method": opts.gap_fill,
            "rank": first.fill_model_rank or None,
            "leave_out_fill_error_mm": first.as_dict()["gaps"]["estimated_fill_error_mm"],
        },
        "frames": frames,
        "dropped_frames": dropped,
        "dropped_share": dropped / frames if frames else 0.0,
        "summary": lines,
        "files": entries,
    }


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise CommandError(f"--out {out} is a file, not a folder")
    plan = _targets(args.sessions, out, args.format)
    refuse_overwrite(
        [out / REPORT_NAME]
        + [folder / f"{f.stem}.{args.format}" for _, files, folder in plan for f in files],
        force=args.force,
    )
    opts = loader_options(args)
    sessions = [_clean_session(p, files, folder, opts, args.format) for p, files, folder in plan]
    report = {
        "created_utc": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
        "facestream_version": str(facestream.__version__),
        "command": " ".join(["facestream", "clean", *sys.argv[2:]]) if sys.argv else "",
        "format": args.format,
        "layout": opts.layout.name,
        "loader": {
            "label_map": args.label_map,
            "max_gap_ms": opts.max_gap_ms,
            "gap_fill": opts.gap_fill,
            "resample": opts.resample,
            "head_markers": list(opts.head_marker_names),
            "head_alignment": opts.head_alignment,
            "pose_cutoff_hz": opts.pose_cutoff_hz,
            "head_weighting": "robust" if opts.robust_head else "equal",
        },
        "sessions": sessions,
    }
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out / REPORT_NAME,
                       (json.dumps(report, indent=1, allow_nan=False) + "\n").encode())
    print(f"report -> {out / REPORT_NAME}")
    return 0
