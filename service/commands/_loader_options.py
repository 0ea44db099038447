"""The loader options shared by every command that reads sentence files.

``calibrate``, ``compare``, ``stream-log`` and ``render`` all turn marker
files into :class:`facestream.calibration.recordings.Recording` objects. The options that
steer that step (layout, label map, gap limit, resampling, rest frames, head
alignment) are declared here once, so the commands cannot drift apart in
names, defaults or meaning. :func:`add_loader_arguments` adds them to a
parser; :func:`loader_options` reads them back into a frozen
:class:`LoaderOptions`, whose :meth:`LoaderOptions.load_kwargs` are the
keyword arguments of :func:`facestream.calibration.recordings.load_session`.

Head markers. By default the layout's head-fixed markers
(``DEFAULT_HEAD_MARKERS`` that the layout has) are used in ``auto`` mode: a
file is rigidly aligned on them only when it needs it (its head markers move,
or sit in another coordinate frame; see
:func:`facestream.calibration.recordings.head_alignment_needed`). ``--head-markers
none`` turns alignment off; an explicit list aligns every file. Either way
one decision holds for the whole session, the head pose is smoothed
(``--pose-cutoff-hz``) and gaps are filled from the other markers
(``--gap-fill``). The loader behaviour as a whole is described in
``docs/loading.md``; ``facestream clean`` writes what it produces.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from facestream.calibration.layout import Layout, load_layout
from facestream.calibration.pose_filter import DEFAULT_POSE_CUTOFF_HZ

__all__ = [
    "DEFAULT_HEAD_MARKERS",
    "DEFAULT_MAX_GAP_MS",
    "LoaderOptionError",
    "LoaderOptions",
    "add_loader_arguments",
    "add_rate_argument",
    "loader_options",
    "native_rate_hz",
    "parse_head_markers",
    "parse_rate",
    "parse_rest_frames",
]

DEFAULT_HEAD_MARKERS = ("FH_R", "FH_C", "FH_L", "NBR")
# = facestream.calibration.recording_fill.DEFAULT_MAX_GAP_MS (a test checks);
# not imported from there, which would load scipy before --help.
DEFAULT_MAX_GAP_MS = 400.0
GAP_FILL_METHODS = ("model", "spline")
MODEL_RATE_HZ = 120.0


class LoaderOptionError(ValueError):
    """A loader option on the command line is malformed."""


@dataclass(frozen=True)
class LoaderOptions:
    """Parsed loader options.

    Parameters
    ----------
    layout : Layout
    label_map : dict or None
        Vendor label -> layout name, already read from its file.
    max_gap_ms : float
        Longest gap filled by interpolation, ms.
    resample : bool
        False: a file at another rate than ``MODEL_RATE_HZ`` is refused.
    head_marker_names : tuple of str
        Head-fixed markers for rigid alignment (empty: none).
    head_alignment : str
        ``"auto"`` (default markers: align a file only when needed),
        ``"always"`` (explicit list) or ``"off"``.
    rest_frame_range : (int, int) or None
        Frames ``start:stop`` of every training sentence for the rest pose;
        None: the quiet opening segment.
    rate_hz : float or None
        The model rate files are loaded at, Hz (``calibrate --rate``; the
        model's own rate for the commands that read a model). None:
        ``--rate native``, resolved with :func:`native_rate_hz` before loading.
    pose_cutoff_hz : float
        Cutoff of the zero-phase head-pose smoother, Hz (0: per frame).
    gap_fill : str
        ``"model"`` (low-rank fill beyond a few frames) or ``"spline"``.
    robust_head : bool
        Down-weight a sliding head marker (``--head-weighting robust``).
    rest_register : bool
        Register the rest frames of head-aligned sessions before the median
        (``--rest-pose registered``, the default; ``median``: off).
    """

    layout: Layout
    label_map: dict[str, str] | None
    max_gap_ms: float
    resample: bool
    head_marker_names: tuple[str, ...]
    head_alignment: str
    rest_frame_range: tuple[int, int] | None
    rate_hz: float | None = MODEL_RATE_HZ
    pose_cutoff_hz: float = DEFAULT_POSE_CUTOFF_HZ
    gap_fill: str = "model"
    robust_head: bool = True
    rest_register: bool = True

    def load_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``load_session`` / ``load_recording``."""
        if self.rate_hz is None:
            raise LoaderOptionError("--rate native must be resolved (native_rate_hz) first")
        kw: dict[str, Any] = {
            "label_map": self.label_map,
            "max_gap_ms": self.max_gap_ms,
            "resample": self.resample,
            "target_rate_hz": self.rate_hz,
            "gap_fill": self.gap_fill,
        }
        if self.head_alignment != "off" and self.head_marker_names:
            kw["head_marker_names"] = list(self.head_marker_names)
            kw["head_alignment"] = self.head_alignment
            kw["pose_cutoff_hz"] = self.pose_cutoff_hz
            kw["robust_head"] = self.robust_head
        return kw

    def rest_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``estimate_rest_pose``."""
        kw: dict[str, Any] = {"register": self.rest_register}
        if self.rest_frame_range:
            kw["frame_range"] = self.rest_frame_range
        return kw


def add_loader_arguments(
    parser: argparse.ArgumentParser,
    *,
    rest_frames: bool = True,
    head_markers: bool = True,
    layout_help: str = "layout CSV (default: the 57-marker face)",
) -> None:
    """Add the shared loader options to ``parser`` (in their own group).

    Parameters
    ----------
    parser : argparse.ArgumentParser
    rest_frames : bool
        Offer ``--rest-frames`` (only where the command estimates a rest pose).
    head_markers : bool
        Offer ``--head-markers`` (not where the command must keep lab
        coordinates, as ``stream-log`` does).
    layout_help : str
        Help text for ``--layout``.
    """
    g = parser.add_argument_group("loading sentence files (see docs/loading.md)")
    g.add_argument("--layout", default=None, metavar="CSV", help=layout_help)
    g.add_argument("--label-map", default=None, metavar="FILE",
                   help="CSV ('vendor label,layout name' rows) or JSON object mapping file "
                        "labels to layout names; tried before exact/prefix/case matching")
    g.add_argument("--max-gap-ms", type=float, default=DEFAULT_MAX_GAP_MS, metavar="MS",
                   help=f"fill gaps up to this long (default {DEFAULT_MAX_GAP_MS:g} ms); "
                        "frames with longer gaps are dropped")
    g.add_argument("--gap-fill", choices=GAP_FILL_METHODS, default="model",
                   help="model: gaps longer than 3 frames are filled from the other markers by "
                        "the session's low-rank structure, shorter ones by cubic spline "
                        "(default); spline: every gap by cubic spline")
    g.add_argument("--no-resample", action="store_true",
                   help="refuse files not recorded at the model rate (calibrate: --rate, "
                        f"default {MODEL_RATE_HZ:g} Hz) instead of resampling them (cubic "
                        "spline per marker)")
    if rest_frames:
        g.add_argument("--rest-frames", default=None, metavar="START:END",
                       help="rest pose from frames START:END (0-based, END exclusive) of every "
                            "training sentence (default: the first 250 ms)")
        g.add_argument("--rest-pose", choices=("registered", "median"), default="registered",
                       help="registered (default): for head-aligned sessions, fit each rest "
                            "frame rigidly on all markers before the median, leave out frames "
                            "that are not at rest, and place the result by the head markers' "
                            "mean over all frames; median: the plain per-marker median")
    if head_markers:
        g.add_argument("--head-markers", default=None, metavar="NAMES",
                       help="comma-separated head-fixed markers for rigid (Kabsch) head "
                            "alignment, applied to every file; 'none' disables; default "
                            f"{','.join(DEFAULT_HEAD_MARKERS)} (those in the layout), applied "
                            "to every file of a session when any of its files' head markers "
                            "move or sit in another frame")
        g.add_argument("--pose-cutoff-hz", type=float, default=DEFAULT_POSE_CUTOFF_HZ,
                       metavar="HZ",
                       help="low-pass the head pose (zero phase) at this cutoff before "
                            f"aligning (default {DEFAULT_POSE_CUTOFF_HZ:g} Hz); 0 aligns each "
                            "frame on its own rigid fit")
        g.add_argument("--head-weighting", choices=("robust", "equal"), default="robust",
                       help="robust: a head marker whose distances to the others drift (it "
                            "slides on the skin) is down-weighted and reported (default); "
                            "equal: every head marker weighs the same")


def add_rate_argument(parser: argparse.ArgumentParser) -> None:
    """``--rate native|HZ``: the model rate (only ``calibrate`` chooses one)."""
    parser.add_argument(
        "--rate", default=None, metavar="native|HZ",
        help=f"model rate: 'native' (the first training file's rate; files at other rates "
             f"are resampled to it unless --no-resample) or a rate in Hz (default "
             f"{MODEL_RATE_HZ:g})",
    )


def parse_rate(text: str | None) -> float | None:
    """``--rate``: not given -> the default model rate; ``"native"`` -> None; ``"200"`` -> 200.0.

    Raises
    ------
    LoaderOptionError
        Neither ``native`` nor a rate in 1..100000 Hz.
    """
    if text is None:
        return MODEL_RATE_HZ
    if text.strip().lower() == "native":
        return None
    try:
        rate = float(text)
    except ValueError:
        rate = float("nan")
    if not 1.0 <= rate <= 100_000.0:
        raise LoaderOptionError(f"--rate {text!r}: expected 'native' or a rate in 1..100000 Hz")
    return rate


def native_rate_hz(paths: Sequence[str | Path]) -> tuple[float, Path]:
    """The rate of the first sentence file among ``paths`` (files or folders), and that file.

    Raises
    ------
    LoaderOptionError
        No sentence file in ``paths``.
    RecordingError
        The first file cannot be read.
    """
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.c3d_io import read_marker_file
    from facestream.calibration.recordings import sentence_files

    for p in map(Path, paths):
        if not p.exists():
            continue  # the loader names the missing paths
        files = sentence_files(p) if p.is_dir() else [p]
        if files:
            return float(read_marker_file(files[0]).rate_hz), Path(files[0])
    raise LoaderOptionError(f"--rate native: no sentence file in {', '.join(map(str, paths))}")


def parse_rest_frames(text: str | None) -> tuple[int, int] | None:
    """``"0:30"`` -> ``(0, 30)``; None -> None.

    Raises
    ------
    LoaderOptionError
        Not two integers ``START:END`` with ``0 <= START < END``.
    """
    if text is None:
        return None
    parts = text.split(":")
    try:
        if len(parts) != 2:
            raise ValueError
        start, end = int(parts[0]), int(parts[1])
    except ValueError:
        raise LoaderOptionError(
            f"--rest-frames {text!r}: expected START:END frame numbers, e.g. 0:30"
        ) from None
    if not 0 <= start < end:
        raise LoaderOptionError(f"--rest-frames {text!r}: need 0 <= START < END")
    return start, end


def parse_head_markers(
    text: str | None, layout: Layout, default: tuple[str, ...] = DEFAULT_HEAD_MARKERS
) -> tuple[tuple[str, ...], str]:
    """Head-marker names and alignment mode from ``--head-markers``.

    Parameters
    ----------
    text : str or None
        None (default markers, ``"auto"``), ``"none"`` (``"off"``) or a
        comma-separated list (``"always"``).
    layout : Layout
    default : tuple of str
        The default names; those not in the layout are left out, and fewer
        than three left means no alignment.

    Returns
    -------
    names : tuple of str
    mode : str
        ``"auto"``, ``"always"`` or ``"off"``.

    Raises
    ------
    LoaderOptionError
        A named marker not in the layout, or fewer than three.
    """
    if text is None:
        names = tuple(n for n in default if n in layout.names)
        return (names, "auto") if len(names) >= 3 else ((), "off")
    if text.strip().lower() == "none":
        return (), "off"
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    unknown = [n for n in names if n not in layout.names]
    if unknown:
        raise LoaderOptionError(
            f"--head-markers: {', '.join(unknown)} not in layout {layout.name!r}"
        )
    if len(names) < 3:
        raise LoaderOptionError(
            f"--head-markers: rigid alignment needs at least 3 markers, got {len(names)}"
        )
    return names, "always"


def loader_options(
    args: argparse.Namespace,
    layout: Layout | None = None,
    *,
    default_head_markers: tuple[str, ...] = DEFAULT_HEAD_MARKERS,
    rate_hz: float | None = None,
) -> LoaderOptions:
    """Read the options added by :func:`add_loader_arguments`.

    Parameters
    ----------
    args : argparse.Namespace
    layout : Layout, optional
        The layout to use (a model's); then ``--layout``, when given, must
        name the same markers.
    default_head_markers : tuple of str
        Head markers used when ``--head-markers`` is not given.
    rate_hz : float, optional
        The rate to load at (a model's); else ``--rate`` where the command
        has it, else :data:`MODEL_RATE_HZ`.

    Raises
    ------
    LoaderOptionError, RecordingError, LayoutError
        Malformed options, an unreadable label map or layout.
    """
    # Lazy: recordings imports scipy.interpolate (~0.4 s), which --help must not pay.
    from facestream.calibration.recordings import load_label_map

    given = getattr(args, "layout", None)
    if layout is None:
        layout = load_layout(given)
    elif given is not None:
        other = load_layout(given)
        if tuple(other.ids) != tuple(layout.ids) or tuple(other.names) != tuple(layout.names):
            raise LoaderOptionError(
                f"--layout {given}: its markers differ from the model's layout "
                f"{layout.name!r}; leave --layout out to use the model's"
            )
    max_gap = float(args.max_gap_ms)
    if not max_gap >= 0:
        raise LoaderOptionError(f"--max-gap-ms must be >= 0, got {args.max_gap_ms}")
    label_map = load_label_map(args.label_map) if args.label_map else None
    if hasattr(args, "head_markers"):
        heads, mode = parse_head_markers(args.head_markers, layout, default_head_markers)
    else:
        heads, mode = (), "off"
    cutoff = float(getattr(args, "pose_cutoff_hz", DEFAULT_POSE_CUTOFF_HZ))
    if not cutoff >= 0:
        raise LoaderOptionError(f"--pose-cutoff-hz must be >= 0, got {cutoff:g}")
    return LoaderOptions(
        layout=layout,
        label_map=label_map,
        max_gap_ms=max_gap,
        resample=not args.no_resample,
        head_marker_names=heads,
        head_alignment=mode,
        rest_frame_range=parse_rest_frames(getattr(args, "rest_frames", None)),
        rate_hz=rate_hz if rate_hz is not None else parse_rate(getattr(args, "rate", None)),
        pose_cutoff_hz=cutoff,
        gap_fill=str(getattr(args, "gap_fill", "model")),
        robust_head=getattr(args, "head_weighting", "robust") == "robust",
        rest_register=getattr(args, "rest_pose", "registered") == "registered",
    )
