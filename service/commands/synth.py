"""``facestream synth``: write the synthetic talker's sessions.

Generates sessions of one synthetic talker (``facestream.calibration.synth``; the model
is described in ``docs/synthetic-talker.md``) as one C3D file per sentence,
``<out>/<session>/s01.c3d ... sNN.c3d``, 120 Hz, mm, labelled with the layout
names, plus ``<out>/<session>/manifest.json`` with the seed, the generator
version, the sentence durations, the sources and the ground truth. The same
seed always gives the same files. Sessions share the talker's anatomy and
differ in their time courses (independent realisations).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from facestream.calibration.layout import LayoutError, load_layout


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "synth",
        help="generate the synthetic talker's sessions (C3D + manifest)",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--out", default="data/synth", help="output folder (default data/synth)")
    p.add_argument("--seed", type=int, default=0, help="master seed, an integer >= 0 (default 0)")
    p.add_argument(
        "--sessions",
        nargs="+",
        default=["a", "b"],
        metavar="NAME",
        help="session names (default: a b)",
    )
    p.add_argument("--sentences", type=int, default=50, help="sentences per session (default 50)")
    p.add_argument("--occlusions", action="store_true", help="add occlusion gaps (NaN runs)")
    p.add_argument(
        "--head-motion", action="store_true", help="add rigid head motion: data in lab coordinates"
    )
    p.add_argument("--layout", default=None, help="layout CSV (default: the 57-marker face)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from facestream.calibration.synth import write_sessions

    if args.sentences < 1:
        print("facestream synth: --sentences must be at least 1", file=sys.stderr)
        return 2
    # numpy seeds must be non-negative (SeedSequence entropy); say so plainly.
    if args.seed < 0:
        print(f"facestream synth: --seed must be a non-negative integer, got {args.seed}",
              file=sys.stderr)
        return 2
    bad = [s for s in args.sessions if not s or "/" in s or s.startswith(".")]
    if bad:
        print(
            f"facestream synth: bad session name(s): {', '.join(map(repr, bad))}", file=sys.stderr
        )
        return 2
    try:
        layout = load_layout(args.layout)
    except LayoutError as exc:
        print(f"facestream synth: {exc}", file=sys.stderr)
        return 1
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
        )
    except OSError as exc:
        print(f"facestream synth: cannot write to {args.out}: {exc}", file=sys.stderr)
        return 1
    elapsed = time.perf_counter() - t0
    for name, files in written.items():
        folder = Path(args.out) / name
        print(f"session {name}: {len(files) - 1} sentence files + manifest.json in {folder}")
    extras = [
        x for x, on in (("occlusions", args.occlusions), ("head motion", args.head_motion)) if on
    ]
    print(
        f"seed {args.seed}, layout {layout.name}, 120 Hz, mm"
        + (f", with {' and '.join(extras)}" if extras else "")
        + f"; {elapsed:.1f} s"
    )
    return 0
