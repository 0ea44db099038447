"""``facestream rig fit``: a performer's own blendshape rig from a range-of-motion take.

Face-capture studios calibrate a performer from posed expressions, each
held over a labelled time span between returns to neutral. This command
reads the takes (.c3d/.trc, through the shared loader: head motion removed,
gaps up to --max-gap-ms filled), takes the rest pose from their opening
frames (the first 250 ms of every take, or --rest-frames), and fits each
posed shape's marker field by least squares
(facestream.calibration.rig_fit.RigFit). It writes the rig file (docs/rig.md)
and prints each pose's fit residual: the RMS, over its span, of what the
fitted rig does not explain (a pose not held, or not a single shape, shows
there). Frames with a marker gap too long to fill are left out.

The poses file is TOML, one [[pose]] table a pose; times are seconds from
the start of the take:

    [[pose]]
    name = "jaw open"
    take = "rom1.c3d"        # the take's file name; may be left out with one take
    start_s = 1.0
    stop_s = 2.5
    shapes = { jawOpen = 1.0 }

    [[pose]]
    name = "smile"
    start_s = 3.0
    stop_s = 4.5
    shapes = { mouthSmileLeft = 1.0, mouthSmileRight = 1.0 }

Shape names are ARKit's (case-sensitive). Shapes no pose names get zero
fields and always solve to 0, like gaze and tongue, which markers cannot
see and which a pose may not name.

An existing --out rig file is refused unless --force is given.
"""

from __future__ import annotations

import argparse
import math
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from facestream.service.commands._conventions import (
    CommandError,
    float_above,
    plain_text,
    refuse_overwrite,
)
from facestream.service.commands._loader_options import add_loader_arguments, loader_options

if TYPE_CHECKING:
    from facestream.calibration.recordings import Recording
    from facestream.calibration.rig_fit import Pose

__all__ = ["RigCommandError", "read_poses", "register", "run_fit"]


class RigCommandError(CommandError, ValueError):
    """Bad arguments, takes or poses for ``facestream rig`` (exit code 1)."""


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "rig",
        help="fit a performer's ARKit blendshape rig from a range-of-motion take",
        description="Blendshape rigs (docs/rig.md). 'facestream rig fit --help' for the fit.",
    )
    sub = p.add_subparsers(dest="rig_command", metavar="SUBCOMMAND", required=True, help="fit")
    fit = sub.add_parser(
        "fit",
        help="fit a rig from posed spans of range-of-motion takes",
        description=plain_text(__doc__),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    fit.add_argument("takes", nargs="+", metavar="ROM.c3d", help="range-of-motion takes")
    fit.add_argument("--poses", required=True, metavar="TOML", help="the posed spans (TOML)")
    fit.add_argument("--out", required=True, metavar="RIG.npz", help="the rig file to write")
    fit.add_argument("--force", action="store_true", help="overwrite an existing --out rig file")
    fit.add_argument(
        "--regularization",
        type=float_above(0.0),
        default=0.01,
        metavar="MM2",
        help="ridge of the fitted rig's per-frame solve, mm^2, > 0 (default 0.01)",
    )
    add_loader_arguments(fit)
    fit.set_defaults(func=run_fit)


def read_poses(
    path: str | Path, takes: Sequence[str], rates_hz: Sequence[float], frames: Sequence[int]
) -> list[tuple[int, Pose]]:
    """The poses of a TOML file, as (take index, Pose in that take's frames).

    Parameters
    ----------
    path : str or Path
    takes : sequence of str, one per take
        The takes' file names (what ``take =`` names).
    rates_hz : sequence of float
        Each take's frame rate (after loading).
    frames : sequence of int
        Each take's frame count.

    Raises
    ------
    RigCommandError
        Unreadable TOML, a missing or mistyped field, an unknown take, a span
        outside its take; the message names the file and the pose.
    """
    from facestream.calibration.rig_fit import Pose

    src = str(path)
    try:
        doc = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RigCommandError(f"--poses {src}: no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise RigCommandError(f"--poses {src}: not a readable TOML file ({exc})") from None
    tables = doc.get("pose")
    if not isinstance(tables, list) or not tables:
        raise RigCommandError(f"--poses {src}: no [[pose]] tables")
    out: list[tuple[int, Pose]] = []
    for i, table in enumerate(tables, start=1):
        where = f"--poses {src}: pose {i}"
        if not isinstance(table, dict):
            raise RigCommandError(f"{where}: not a table")
        name = table.get("name")
        if not isinstance(name, str) or not name:
            raise RigCommandError(f"{where}: 'name' must be a non-empty string")
        where = f"--poses {src}: pose {name!r}"
        unknown = sorted(set(table) - {"name", "take", "start_s", "stop_s", "shapes"})
        if unknown:
            raise RigCommandError(f"{where}: unknown field(s) {', '.join(unknown)}")
        take = _take_of(table.get("take"), takes, where)
        start_s, stop_s = (_seconds(table.get(key), key, where) for key in ("start_s", "stop_s"))
        shapes = table.get("shapes")
        if not isinstance(shapes, dict) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in shapes.values()
        ):
            raise RigCommandError(f"{where}: 'shapes' must be a table of shape = weight")
        start = round(start_s * rates_hz[take])
        stop = round(stop_s * rates_hz[take])
        if stop > frames[take]:
            raise RigCommandError(
                f"{where}: ends at {stop_s:g} s, after the end of {takes[take]} "
                f"({frames[take] / rates_hz[take]:g} s)"
            )
        try:
            out.append(
                (take, Pose(name, start, stop, {str(k): float(v) for k, v in shapes.items()}))
            )
        except ValueError as exc:
            raise RigCommandError(f"--poses {src}: {exc}") from None
    return out


def _take_of(value: object, takes: Sequence[str], where: str) -> int:
    if value is None:
        if len(takes) == 1:
            return 0
        raise RigCommandError(f"{where}: 'take' is needed with several takes")
    if not isinstance(value, str):
        raise RigCommandError(f"{where}: 'take' must be a file name")
    names = [Path(t).name for t in takes]
    if Path(value).name not in names:
        raise RigCommandError(f"{where}: take {value!r} is not among {', '.join(names)}")
    return names.index(Path(value).name)


def _seconds(value: object, key: str, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RigCommandError(f"{where}: '{key}' must be a number of seconds")
    if not (math.isfinite(value) and value >= 0):
        raise RigCommandError(f"{where}: '{key}' must be >= 0, got {value!r}")
    return float(value)


def run_fit(args: argparse.Namespace) -> int:
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import estimate_rest_pose, load_session
    from facestream.calibration.rig import ARKIT_NAMES, RigFileError
    from facestream.calibration.rig_fit import RigFit

    for take in args.takes:
        if not Path(take).is_file():
            raise RigCommandError(f"{take}: no such take file")
    refuse_overwrite([args.out], force=args.force, error=RigCommandError)
    names = [Path(t).name for t in args.takes]
    if len(set(names)) != len(names):
        raise RigCommandError("takes must have distinct file names (the poses file names them)")
    opts = loader_options(args)
    # The takes are one session: one head-alignment decision for all (a take
    # in lab coordinates beside takes in head coordinates would mix frames).
    recordings: list[Recording] = load_session(
        [Path(t) for t in args.takes], opts.layout, **opts.load_kwargs()
    )
    rest_notes: list[str] = []
    rest = estimate_rest_pose(recordings, notes=rest_notes, **opts.rest_kwargs())
    poses = read_poses(
        args.poses, args.takes, [r.rate_hz for r in recordings], [r.n_frames for r in recordings]
    )
    # The takes end to end: a pose's frames shift by the frames of the takes before it.
    offsets = np.concatenate([[0], np.cumsum([r.n_frames for r in recordings])])
    shifted = [
        type(p)(p.name, p.start + int(offsets[t]), p.stop + int(offsets[t]), p.weights)
        for t, p in poses
    ]
    disp = np.concatenate([r.positions_mm for r in recordings]) - rest
    valid = np.all(np.isfinite(disp), axis=(1, 2))
    try:
        fit = RigFit(regularization_mm2=args.regularization).fit(
            disp,
            shifted,
            names=ARKIT_NAMES,
            rest_positions_mm=rest,
            marker_names=opts.layout.names,
            layout_name=opts.layout.name,
            valid=valid,
        )
    except ValueError as exc:
        raise RigCommandError(f"--poses {args.poses}: {exc}") from None
    try:
        fit.rig_.save(args.out)
    except RigFileError as exc:
        raise RigCommandError(str(exc)) from None
    width = max(len(p.name) for p in shifted)
    aligned = sum(1 for r in recordings if r.report.head_markers)
    lines = [
        f"head alignment: {aligned} of {len(recordings)} takes aligned",
        *rest_notes,
        f"pose fit residual (RMS over the span, mm), {len(shifted)} poses:",
    ]
    for (t, p), q in zip(poses, shifted, strict=True):
        rate = recordings[t].rate_hz
        span = f"{names[t]} {p.start / rate:.2f}-{p.stop / rate:.2f} s"
        lines.append(f"  {p.name:<{width}}  {fit.pose_residual_rms_mm_[q.name]:7.3f}  ({span})")
    left_out = int((~valid).sum())
    lines.append(
        f"wrote {args.out}: {len(fit.rig_.names)} shapes, "
        f"{sum(1 for f in fit.rig_.displacements_mm if f.any())} fitted; "
        f"{int(valid.sum())} frames fitted"
        + (f", {left_out} left out (marker gaps)" if left_out else "")
    )
    print("\n".join(lines))
    return 0
