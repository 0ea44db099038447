"""``facestream synth``: write the synthetic talker's sessions.

Generates sessions of one synthetic talker (``facestream.calibration.synth``; the model
is described in ``docs/synthetic-talker.md``) as one C3D file per sentence,
``<out>/<session>/s01.c3d ... sNN.c3d``, 120 Hz, mm, labelled with the layout
names, plus ``<out>/<session>/manifest.json`` with the seed, the generator
version, the sentence durations, the sources and the ground truth. The same
seed always gives the same files. Sessions share the talker's anatomy and
differ in their time courses (independent realisations).

By default the sessions are recorded as a lab records them (generator 2.0):
the first with the talker's own marker placement, every later one a second
recording (markers re-attached 1-3 mm away, face scale +-5 %, speaking rate
+-30 %); all with 0.1-0.3 mm noise, 2-4 degrees and 2-5 mm of head motion in
a lab frame (six head-fixed markers) and occlusion gaps of 5-40 frames. The
true head coordinates are in <out>/<session>/truth.npz. --ideal writes
generator 1's sessions instead (one placement, 0.18 mm noise, head
coordinates; --occlusions and --head-motion add its gaps and head motion).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from facestream.calibration.layout import load_layout
from facestream.service.commands._conventions import CommandError, int_in_range, plain_text


def session_name(text: str) -> str:
    """An argparse ``type=``: a session folder name (no '/', not hidden)."""
    if not text or "/" in text or text.startswith("."):
        raise argparse.ArgumentTypeError(f"bad session name {text!r}: a plain folder name")
    return text


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "synth",
        help="generate the synthetic talker's sessions (C3D + manifest)",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="data/synth", help="output folder (default data/synth)")
    # numpy seeds must be non-negative (SeedSequence entropy).
    p.add_argument(
        "--seed", type=int_in_range(0), default=0, help="master seed, an integer >= 0 (default 0)"
    )
    p.add_argument(
        "--sessions",
        nargs="+",
        type=session_name,
        default=["a", "b"],
        metavar="NAME",
        help="session names (default: a b)",
    )
    p.add_argument(
        "--sentences", type=int_in_range(1), default=50, help="sentences per session (default 50)"
    )
    p.add_argument(
        "--ideal",
        action="store_true",
        help="generator 1's ideal sessions: one marker placement, fixed noise, "
        "head coordinates, no gaps",
    )
    p.add_argument(
        "--occlusions", action="store_true", help="with --ideal: add occlusion gaps (NaN runs)"
    )
    p.add_argument(
        "--head-motion",
        action="store_true",
        help="with --ideal: add rigid head motion (data in lab coordinates)",
    )
    p.add_argument("--layout", default=None, help="layout CSV (default: the 57-marker face)")
    p.add_argument(
        "--force",
        action="store_true",
        help="write into session folders that hold an earlier run's files (those files are "
        "removed first, so no stale sentence is left beside the new manifest)",
    )
    p.set_defaults(func=run)


def _earlier_files(folder: Path) -> list[Path]:
    """Files of an earlier run in a session folder: its manifest's sentences, truth, manifest.

    Raises CommandError when the folder holds marker files no synth manifest names
    (a lab's own recordings are never removed).
    """
    manifest = folder / "manifest.json"
    named: list[Path] = []
    if manifest.is_file():
        try:
            entries = json.loads(manifest.read_text(encoding="utf-8")).get("sentences", [])
            named = [folder / str(e["file"]) for e in entries if isinstance(e, dict)]
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise CommandError(f"{manifest}: unreadable manifest ({exc})") from None
        named += [manifest, folder / "truth.npz"]
    markers = {p for p in folder.glob("*") if p.suffix.lower() in (".c3d", ".trc")}
    foreign = sorted(markers - set(named))
    if foreign:
        raise CommandError(
            f"{folder} holds marker files no synth manifest names ({foreign[0].name}"
            f"{f' and {len(foreign) - 1} more' if len(foreign) > 1 else ''}): "
            "give an empty or new folder"
        )
    return [p for p in named if p.exists()]


def run(args: argparse.Namespace) -> int:
    # Lazy: the generator costs ~0.7 s of imports, which --help must not pay.
    from facestream.calibration.synth import write_sessions

    layout = load_layout(args.layout)
    for name in args.sessions:
        folder = Path(args.out) / name
        earlier = _earlier_files(folder) if folder.is_dir() else []
        if earlier and not args.force:
            raise CommandError(
                f"{folder} already holds a synth run ({len(earlier)} files; use --force to "
                "replace it)"
            )
        for path in earlier:
            path.unlink()
    t0 = time.perf_counter()
    try:
        written = write_sessions(
            Path(args.out),
            seed=args.seed,
            sessions=args.sessions,
            n_sentences=args.sentences,
            occlusions=args.occlusions,
            head_motion=args.head_motion,
            layout=layout,
            recorded=not args.ideal,
        )
    except OSError as exc:
        raise CommandError(f"cannot write to {args.out}: {exc}") from exc
    elapsed = time.perf_counter() - t0
    for name, files in written.items():
        folder = Path(args.out) / name
        n_files = sum(1 for f in files if f.suffix == ".c3d")
        extra = " and truth.npz" if not args.ideal else ""
        print(f"session {name}: {n_files} sentence files + manifest.json{extra} in {folder}")
    if args.ideal:
        extras = [
            x
            for x, on in (("occlusions", args.occlusions), ("head motion", args.head_motion))
            if on
        ]
    else:
        extras = ["lab recording conditions (re-attached markers, noise, head motion, gaps)"]
    print(
        f"seed {args.seed}, layout {layout.name}, 120 Hz, mm"
        + (f", with {' and '.join(extras)}" if extras else "")
        + f"; {elapsed:.1f} s"
    )
    return 0
