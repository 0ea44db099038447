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
none`` turns alignment off; an explicit list aligns every file. The loader
behaviour as a whole is described in ``docs/loading.md``.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from typing import Any

from facestream.calibration.layout import Layout, load_layout

__all__ = [
    "DEFAULT_HEAD_MARKERS",
    "DEFAULT_MAX_GAP_MS",
    "LoaderOptionError",
    "LoaderOptions",
    "add_loader_arguments",
    "loader_options",
    "parse_head_markers",
    "parse_rest_frames",
]

DEFAULT_HEAD_MARKERS = ("FH_R", "FH_C", "FH_L", "NBR")
DEFAULT_MAX_GAP_MS = 100.0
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
    """

    layout: Layout
    label_map: dict[str, str] | None
    max_gap_ms: float
    resample: bool
    head_marker_names: tuple[str, ...]
    head_alignment: str
    rest_frame_range: tuple[int, int] | None

    def load_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``load_session`` / ``load_recording``."""
        kw: dict[str, Any] = {
            "label_map": self.label_map,
            "max_gap_ms": self.max_gap_ms,
            "resample": self.resample,
            "target_rate_hz": MODEL_RATE_HZ,
        }
        if self.head_alignment != "off" and self.head_marker_names:
            kw["head_marker_names"] = list(self.head_marker_names)
            kw["head_alignment"] = self.head_alignment
        return kw

    def rest_kwargs(self) -> dict[str, Any]:
        """Keyword arguments for ``estimate_rest_pose``."""
        return {"frame_range": self.rest_frame_range} if self.rest_frame_range else {}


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
                   help=f"fill gaps up to this long by cubic spline (default "
                        f"{DEFAULT_MAX_GAP_MS:g} ms); frames with longer gaps are dropped")
    g.add_argument("--no-resample", action="store_true",
                   help=f"refuse files not recorded at {MODEL_RATE_HZ:g} Hz instead of "
                        "resampling them (cubic spline per marker)")
    if rest_frames:
        g.add_argument("--rest-frames", default=None, metavar="START:END",
                       help="rest pose = median over frames START:END (0-based, END exclusive) "
                            "of every training sentence (default: the first 250 ms)")
    if head_markers:
        g.add_argument("--head-markers", default=None, metavar="NAMES",
                       help="comma-separated head-fixed markers for rigid (Kabsch) head "
                            "alignment, applied to every file; 'none' disables; default "
                            f"{','.join(DEFAULT_HEAD_MARKERS)} (those in the layout), applied "
                            "only to files whose head markers move or sit in another frame")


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
    return LoaderOptions(
        layout=layout,
        label_map=label_map,
        max_gap_ms=max_gap,
        resample=not args.no_resample,
        head_marker_names=heads,
        head_alignment=mode,
        rest_frame_range=parse_rest_frames(getattr(args, "rest_frames", None)),
    )
