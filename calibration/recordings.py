"""Loading real recordings: from a vendor's marker file to layout-ordered head coordinates.

A sentence is one file (C3D or TRC). ``load_recording`` turns it into a
``Recording`` whose ``positions_mm`` is ``(n_frames, n_markers, 3)`` in layout
order, millimetres, at the model rate, in head coordinates, with NaN where a
marker is missing. The steps, in order:

1. Read the file (``facestream.calibration.c3d_io``; C3D framing is checked before
   ezc3d sees it).
2. Match labels to layout names: an explicit label map first (vendor label ->
   layout name, from a CSV or JSON file), then the exact label, then the label
   without a vendor prefix (``Subject:Marker`` -> ``Marker``), then the same
   case-insensitively. Two file labels for one layout marker, a label map
   naming a marker the layout lacks, or a layout marker with no file label is
   a ``RecordingError`` that names the file and the labels.
3. Convert units (``mm``, ``cm``, ``m``) to mm.
4. Resample to the model rate when the file's rate differs. Method: per
   marker, a not-a-knot cubic spline (``scipy.interpolate.CubicSpline``)
   through the valid samples only, evaluated at the new sample times; a new
   sample whose neighbouring original samples are not both valid stays NaN,
   so resampling never bridges a gap. With ``resample=False`` a different
   rate is refused with a message that says how to allow it.
5. Fill gaps: a NaN run bounded by valid samples on both sides and no longer
   than ``max_gap_ms`` is filled by the same cubic spline; longer runs, and
   runs touching the start or end, stay NaN. Frames that still hold a NaN are
   *dropped* from fits (they stay in the array as NaN) and counted in
   ``Recording.dropped_frames``.
6. Head alignment (data in lab coordinates): with ``head_marker_names``, each
   frame is moved by the rigid transform (Kabsch, ``facestream.calibration.kabsch``)
   that maps its head-fixed markers onto their layout rest positions. Frames
   with fewer than three valid head markers become NaN (and dropped). With
   ``head_alignment="auto"`` (what the commands use for their default head
   markers) the file is aligned only when it needs it
   (:func:`head_alignment_needed`): when its head markers move by more than
   ``HEAD_MOTION_THRESHOLD_MM`` over the file, or sit more than
   ``HEAD_OFFSET_THRESHOLD_MM`` from the layout (another coordinate frame).
   Data already in head coordinates is then left untouched, so marker noise
   on the head markers is not spread over the face by a needless fit.

``estimate_rest_pose`` then gives the neutral face: the median over a given
frame range, or over the quiet opening segment (the first ``quiet_ms``) of
each recording.
"""

from __future__ import annotations

import csv
import io
import json
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from facestream.calibration.c3d_io import (
    MarkerFileError,
    RawMarkers,
    RecordingError,
    read_marker_file,
)
from facestream.calibration.kabsch import fit_rigid_frames
from facestream.calibration.layout import Layout
from numpy.typing import NDArray

__all__ = [
    "Recording",
    "LoadReport",
    "LabelMatch",
    "RecordingError",
    "MarkerFileError",
    "load_recording",
    "load_session",
    "load_label_map",
    "match_labels",
    "inspect_file",
    "estimate_rest_pose",
    "sentence_files",
    "head_alignment_needed",
    "UNIT_SCALE_TO_MM",
    "HEAD_MOTION_THRESHOLD_MM",
    "HEAD_OFFSET_THRESHOLD_MM",
]

#: Head-marker motion (largest per-frame RMS distance from their median
#: position in the file, mm) above which ``head_alignment="auto"`` aligns.
#: Five to ten times the 0.1-0.2 mm marker noise, far below real head motion
#: (degrees of rotation move forehead markers by several mm).
HEAD_MOTION_THRESHOLD_MM = 1.0
#: Median RMS distance (mm) of the head markers from the layout's rest
#: positions above which the data is taken to be in another (lab) frame.
#: A subject's face differs from the nominal layout by a few mm, a lab origin
#: by tens or hundreds.
HEAD_OFFSET_THRESHOLD_MM = 10.0

UNIT_SCALE_TO_MM = {
    "mm": 1.0,
    "millimeters": 1.0,
    "millimetres": 1.0,
    "cm": 10.0,
    "m": 1000.0,
    "meters": 1000.0,
    "metres": 1000.0,
}
RESAMPLE_METHOD = "per-marker cubic spline (scipy CubicSpline) through valid samples; gaps kept"
MARKER_SUFFIXES = (".c3d", ".trc")


@dataclass(frozen=True)
class LabelMatch:
    """How a file's labels map onto a layout.

    Parameters
    ----------
    matched : tuple of (str, str)
        ``(layout_name, file_label)`` pairs, layout order.
    how : tuple of str
        For each pair: ``"map"``, ``"exact"``, ``"prefix"`` or ``"case"``.
    missing : tuple of str
        Layout names with no file label.
    unmatched : tuple of str
        File labels used by no layout marker.
    map_unused : tuple of str
        Label-map keys that are not labels of this file.
    """

    matched: tuple[tuple[str, str], ...]
    how: tuple[str, ...]
    missing: tuple[str, ...]
    unmatched: tuple[str, ...]
    map_unused: tuple[str, ...] = ()


@dataclass(frozen=True)
class LoadReport:
    """What loading a file found and did (printed by ``facestream inspect``).

    Parameters
    ----------
    path : Path or None
    format : str
    file_labels : tuple of str
    source_rate_hz, rate_hz : float
        The file's rate and the rate after resampling.
    source_frames, n_frames : int
    units : str
        As declared; ``unit_scale_to_mm`` converts it.
    unit_scale_to_mm : float
    match : LabelMatch
    gaps_per_marker : dict
        File label -> ``(n_gaps, n_missing_frames)`` in the file as read.
    filled_frames_per_marker : dict
        Layout name -> samples filled by interpolation.
    dropped_frames : int
    resampled : bool
    resample_method : str
    head_markers : tuple of str
        Head markers the frames were aligned on (empty: not aligned).
    head_alignment_rms_mm : float
        Median per-frame RMS of the head alignment (NaN without alignment).
    warnings : tuple of str
    head_alignment_note : str
        Why the file was or was not aligned (``"auto"`` mode), else empty.
    """

    path: Path | None
    format: str
    file_labels: tuple[str, ...]
    source_rate_hz: float
    rate_hz: float
    source_frames: int
    n_frames: int
    units: str
    unit_scale_to_mm: float
    match: LabelMatch
    gaps_per_marker: dict[str, tuple[int, int]] = field(default_factory=dict)
    filled_frames_per_marker: dict[str, int] = field(default_factory=dict)
    dropped_frames: int = 0
    resampled: bool = False
    resample_method: str = ""
    head_markers: tuple[str, ...] = ()
    head_alignment_rms_mm: float = float("nan")
    warnings: tuple[str, ...] = ()
    head_alignment_note: str = ""

    def format_text(self, *, layout_name: str = "layout", n_layout: int | None = None) -> str:
        """A human-readable multi-line report."""
        m = self.match
        n_lay = n_layout if n_layout is not None else len(m.matched) + len(m.missing)
        lines = [
            f"{self.path}",
            f"  format {self.format}, {len(self.file_labels)} markers, {self.source_rate_hz:g} Hz, "
            f"{self.source_frames} frames ({self.source_frames / self.source_rate_hz:.2f} s), "
            f"units {self.units!r} (x{self.unit_scale_to_mm:g} to mm)",
        ]
        if self.resampled:
            lines.append(
                f"  resampled to {self.rate_hz:g} Hz: {self.n_frames} frames "
                f"({self.resample_method})"
            )
        gaps = {k: v for k, v in self.gaps_per_marker.items() if v[0] > 0}
        total_missing = sum(v[1] for v in gaps.values())
        lines.append(
            f"  gaps: {len(gaps)} of {len(self.file_labels)} markers have gaps, "
            f"{total_missing} missing samples in all"
        )
        for label, (n_gaps, n_missing) in sorted(gaps.items(), key=lambda kv: -kv[1][1])[:12]:
            lines.append(f"    {label}: {n_gaps} gap(s), {n_missing} missing samples")
        if len(gaps) > 12:
            lines.append(f"    ... and {len(gaps) - 12} more markers with gaps")
        lines.append(f"  layout {layout_name!r}: {len(m.matched)} of {n_lay} markers matched")
        if m.matched:
            kinds = {
                k: m.how.count(k) for k in ("exact", "prefix", "case", "map") if m.how.count(k)
            }
            lines.append("    by " + ", ".join(f"{k} {v}" for k, v in kinds.items()))
        if not m.matched:
            sample = ", ".join(repr(s) for s in self.file_labels[:4])
            lines.append(
                f"    no file label matches a layout name (file labels look like {sample}); "
                "pass --layout with a layout for these markers or --label-map FILE"
            )
        elif m.missing:
            shown = ", ".join(m.missing[:10]) + (" ..." if len(m.missing) > 10 else "")
            lines.append(f"    missing from the file: {shown}")
        if m.unmatched:
            shown = ", ".join(m.unmatched[:8]) + (" ..." if len(m.unmatched) > 8 else "")
            lines.append(f"    file labels not in the layout ({len(m.unmatched)}): {shown}")
        if m.map_unused:
            lines.append(f"    label-map entries not in this file: {', '.join(m.map_unused[:8])}")
        if self.filled_frames_per_marker:
            filled = sum(self.filled_frames_per_marker.values())
            lines.append(
                f"  filled {filled} samples in gaps up to the limit; "
                f"dropped frames {self.dropped_frames}"
            )
        if self.head_markers:
            lines.append(
                f"  head alignment on {', '.join(self.head_markers)}: "
                f"median RMS {self.head_alignment_rms_mm:.3f} mm"
            )
        if self.head_alignment_note:
            lines.append(f"  head alignment: {self.head_alignment_note}")
        for w in self.warnings:
            lines.append(f"  warning: {w}")
        return "\n".join(lines)


@dataclass(frozen=True, eq=False)
class Recording:
    """One sentence, in layout order and head coordinates.

    Parameters
    ----------
    name : str
        File stem, e.g. ``"s01"``.
    path : Path or None
    rate_hz : float
        After any resampling.
    positions_mm : ndarray, shape (n_frames, n_markers, 3)
        float64, layout order, head coordinates, NaN = missing.
    layout : Layout
    dropped_frames : int
        Frames that still contain NaN after gap filling (kept out of fits).
    report : LoadReport
    """

    name: str
    path: Path | None
    rate_hz: float
    positions_mm: NDArray[np.float64]
    layout: Layout
    dropped_frames: int
    report: LoadReport

    @property
    def n_frames(self) -> int:
        return int(self.positions_mm.shape[0])

    @property
    def valid_frames(self) -> NDArray[np.bool_]:
        """Frames with every marker present, shape (n_frames,)."""
        out: NDArray[np.bool_] = np.all(np.isfinite(self.positions_mm), axis=(1, 2))
        return out


# ------------------------------------------------------------------ label maps


def load_label_map(path: str | Path) -> dict[str, str]:
    """Read a label map: vendor label -> layout name.

    Parameters
    ----------
    path : str or Path
        JSON (an object ``{"vendor label": "layout name"}``) or CSV with two
        columns (an optional header ``label,name`` or ``vendor_label,layout_name``).

    Returns
    -------
    dict of str to str
        Vendor label -> layout name, whitespace stripped.

    Raises
    ------
    RecordingError
        Unreadable file, malformed content or a label mapped twice.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise RecordingError(f"{p}: cannot read label map: {exc.strerror}") from None
    out: dict[str, str] = {}
    if p.suffix.lower() == ".json":
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise RecordingError(f"{p}: label map is not valid JSON: {exc}") from None
        if not isinstance(obj, dict) or not all(
            isinstance(k, str) and isinstance(v, str) for k, v in obj.items()
        ):
            raise RecordingError(
                f"{p}: label map JSON must be an object of label -> layout name strings"
            )
        out = {k.strip(): v.strip() for k, v in obj.items()}
    else:
        rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r)]
        if rows and rows[0][0].strip().lower() in ("label", "vendor_label", "file_label", "source"):
            rows = rows[1:]
        for line_no, row in enumerate(rows, start=1):
            if len(row) < 2 or not row[0].strip() or not row[1].strip():
                raise RecordingError(f"{p}, row {line_no}: expected 'vendor label,layout name'")
            key = row[0].strip()
            if key in out:
                raise RecordingError(f"{p}, row {line_no}: label {key!r} is mapped twice")
            out[key] = row[1].strip()
    targets = list(out.values())
    dups = sorted({t for t in targets if targets.count(t) > 1})
    if dups:
        raise RecordingError(
            f"{p}: several labels map to the same layout name(s): {', '.join(dups)}"
        )
    return out


def _strip_prefix(label: str) -> str:
    return label.rsplit(":", 1)[-1].strip()


def match_labels(
    labels: Sequence[str],
    layout: Layout,
    label_map: Mapping[str, str] | None = None,
    *,
    source: str = "file",
) -> LabelMatch:
    """Match file labels to layout names (see the module docstring for the order).

    Parameters
    ----------
    labels : sequence of str
        The file's marker labels, file order.
    layout : Layout
    label_map : mapping, optional
        Vendor label (with or without a ``Subject:`` prefix) -> layout name;
        tried first.
    source : str
        Name used in error messages (the file).

    Returns
    -------
    LabelMatch
        Matched ``(layout name, file label)`` pairs in layout order, how each
        matched, and what is missing or unmatched.

    Raises
    ------
    RecordingError
        A label-map target not in the layout, or two file labels claiming the
        same layout marker.
    """
    label_map = dict(label_map or {})
    names = set(layout.names)
    bad = sorted({v for v in label_map.values() if v not in names})
    if bad:
        raise RecordingError(
            f"{source}: label map names marker(s) not in layout {layout.name!r}: {', '.join(bad)}"
        )
    claims: dict[str, list[tuple[str, str]]] = {}
    lower_names = {n.lower(): n for n in layout.names}
    label_set = set(labels)
    for lab in labels:
        target, how = None, ""
        if lab in label_map:
            target, how = label_map[lab], "map"
        elif _strip_prefix(lab) in label_map:
            target, how = label_map[_strip_prefix(lab)], "map"
        elif lab in names:
            target, how = lab, "exact"
        elif _strip_prefix(lab) in names:
            target, how = _strip_prefix(lab), "prefix"
        elif _strip_prefix(lab).lower() in lower_names:
            target, how = lower_names[_strip_prefix(lab).lower()], "case"
        if target is not None:
            claims.setdefault(target, []).append((lab, how))
    for target, cl in claims.items():
        if len(cl) > 1:
            # An explicit map entry outranks a name coincidence.
            mapped = [c for c in cl if c[1] == "map"]
            if len(mapped) == 1:
                claims[target] = mapped
                continue
            raise RecordingError(
                f"{source}: file labels {', '.join(repr(c[0]) for c in cl)} "
                f"all match layout marker "
                f"{target!r}; add a label map to say which one"
            )
    matched = tuple((n, claims[n][0][0]) for n in layout.names if n in claims)
    how_list = tuple(claims[n][0][1] for n in layout.names if n in claims)
    used = {lab for _, lab in matched}
    map_unused = tuple(
        k
        for k in label_map
        if k not in label_set and not any(_strip_prefix(lab) == k for lab in labels)
    )
    return LabelMatch(
        matched=matched,
        how=how_list,
        missing=tuple(n for n in layout.names if n not in claims),
        unmatched=tuple(lab for lab in labels if lab not in used),
        map_unused=map_unused,
    )


# ------------------------------------------------------------------ signal steps


def _runs(mask: NDArray[np.bool_]) -> list[tuple[int, int]]:
    """(start, stop) of True runs in a 1-D boolean array."""
    if not mask.any():
        return []
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _gap_stats(positions: NDArray[np.float64], labels: Sequence[str]) -> dict[str, tuple[int, int]]:
    missing = ~np.all(np.isfinite(positions), axis=2)  # (T, m)
    return {
        lab: (len(_runs(missing[:, j])), int(missing[:, j].sum())) for j, lab in enumerate(labels)
    }


def _spline(
    t_valid: NDArray[np.float64], x_valid: NDArray[np.float64]
) -> Callable[[NDArray[np.float64]], NDArray[np.float64]]:
    """Interpolant through valid samples (n, 3): cubic spline, or linear below 4 points."""
    from scipy.interpolate import CubicSpline

    if len(t_valid) >= 4:
        spline = CubicSpline(t_valid, x_valid, axis=0)
        return lambda t: np.asarray(spline(t), dtype=np.float64)

    def linear(t: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.stack([np.interp(t, t_valid, x_valid[:, k]) for k in range(3)], axis=-1)

    return linear


def _resample(
    positions: NDArray[np.float64], rate_hz: float, target_hz: float
) -> NDArray[np.float64]:
    n = positions.shape[0]
    duration = (n - 1) / rate_hz
    n_new = int(np.floor(duration * target_hz + 1e-9)) + 1
    t_old = np.arange(n) / rate_hz
    t_new = np.arange(n_new) / target_hz
    out = np.full((n_new, positions.shape[1], 3), np.nan)
    lo = np.clip(np.floor(t_new * rate_hz + 1e-9).astype(int), 0, n - 1)
    hi = np.clip(lo + 1, 0, n - 1)
    on_sample = np.abs(t_new * rate_hz - np.round(t_new * rate_hz)) < 1e-6
    for m in range(positions.shape[1]):
        valid = np.all(np.isfinite(positions[:, m]), axis=1)
        if valid.sum() < 2:
            continue
        f = _spline(t_old[valid], positions[valid, m])
        ok = valid[lo] & (valid[hi] | on_sample)
        out[ok, m] = f(t_new[ok])
    return out


def _fill_gaps(
    positions: NDArray[np.float64], rate_hz: float, max_gap_ms: float
) -> tuple[NDArray[np.float64], list[int]]:
    out = positions.copy()
    n = out.shape[0]
    max_len = int(np.floor(max_gap_ms * 1e-3 * rate_hz + 1e-9))
    filled: list[int] = []
    t = np.arange(n, dtype=np.float64)
    for m in range(out.shape[1]):
        missing = ~np.all(np.isfinite(out[:, m]), axis=1)
        runs = [(a, b) for a, b in _runs(missing) if a > 0 and b < n and (b - a) <= max_len]
        count = 0
        if runs:
            valid = ~missing
            f = _spline(t[valid], out[valid, m])
            for a, b in runs:
                out[a:b, m] = f(t[a:b])
                count += b - a
        filled.append(count)
    return out, filled


def _align_head(
    positions: NDArray[np.float64], layout: Layout, head_idx: list[int]
) -> tuple[NDArray[np.float64], float]:
    ref = layout.rest_positions_mm[head_idx]
    rot, trans, rms = fit_rigid_frames(positions[:, head_idx], ref)
    out = np.einsum("fij,fmj->fmi", rot, positions) + trans[:, None, :]
    med = float(np.nanmedian(rms)) if np.any(np.isfinite(rms)) else float("nan")
    return out, med


# ------------------------------------------------------------------ public API


def head_alignment_needed(
    positions_mm: NDArray[np.float64], reference_mm: NDArray[np.float64]
) -> tuple[bool, str]:
    """Whether head-marker data needs rigid alignment, and why.

    Parameters
    ----------
    positions_mm : ndarray, shape (n_frames, m, 3)
        The head-fixed markers as recorded, mm; NaN = missing.
    reference_mm : ndarray, shape (m, 3)
        Their rest positions in head coordinates (the layout), mm.

    Returns
    -------
    needed : bool
        True when the head markers move by more than
        ``HEAD_MOTION_THRESHOLD_MM`` (largest per-frame RMS distance from
        their median positions) or sit more than ``HEAD_OFFSET_THRESHOLD_MM``
        (median per-frame RMS) from ``reference_mm``.
    reason : str
        The measured figures, for reports.
    """
    pos = np.asarray(positions_mm, dtype=np.float64)
    ok = np.all(np.isfinite(pos), axis=(1, 2))
    if not ok.any():
        return False, "no frame has every head marker; cannot judge head motion"
    p = pos[ok]
    med = np.median(p, axis=0)
    motion = float(np.max(np.sqrt(np.mean(np.sum((p - med) ** 2, axis=2), axis=1))))
    offset = float(np.median(np.sqrt(np.mean(np.sum((p - reference_mm) ** 2, axis=2), axis=1))))
    figures = f"head markers move up to {motion:.2f} mm, sit {offset:.1f} mm from the layout"
    if motion > HEAD_MOTION_THRESHOLD_MM:
        return True, f"{figures} (motion > {HEAD_MOTION_THRESHOLD_MM:g} mm)"
    if offset > HEAD_OFFSET_THRESHOLD_MM:
        return True, f"{figures} (offset > {HEAD_OFFSET_THRESHOLD_MM:g} mm)"
    return False, f"not needed: {figures}"


def inspect_file(
    path: str | Path, layout: Layout, *, label_map: Mapping[str, str] | None = None
) -> tuple[RawMarkers, LoadReport]:
    """Read a file and report its markers and their match to ``layout``, without refusing.

    Parameters
    ----------
    path : str or Path
        ``.c3d`` or ``.trc``.
    layout : Layout
    label_map : mapping, optional
        Vendor label -> layout name.

    Returns
    -------
    raw : RawMarkers
        The file as read: ``positions`` (n_frames, n_file_markers, 3) in the
        file's units, NaN = missing.
    report : LoadReport
        Rate (Hz), frames, units and mm scale, gaps per file label and the
        label match; no resampling, filling or alignment is done here.

    Raises
    ------
    RecordingError
        Only when the file itself cannot be read (or the label map is wrong).
    """
    raw = read_marker_file(path)
    match = match_labels(raw.labels, layout, label_map, source=str(raw.path))
    units = raw.units.strip().lower()
    scale = UNIT_SCALE_TO_MM.get(units, float("nan"))
    warnings = list(raw.warnings)
    if units not in UNIT_SCALE_TO_MM:
        warnings.append(f"unknown units {raw.units!r} (expected mm, cm or m)")
    return raw, LoadReport(
        path=raw.path,
        format=raw.format,
        file_labels=raw.labels,
        source_rate_hz=raw.rate_hz,
        rate_hz=raw.rate_hz,
        source_frames=raw.n_frames,
        n_frames=raw.n_frames,
        units=raw.units,
        unit_scale_to_mm=scale,
        match=match,
        gaps_per_marker=_gap_stats(raw.positions, raw.labels),
        warnings=tuple(warnings),
    )


def load_recording(
    path: str | Path,
    layout: Layout,
    *,
    label_map: Mapping[str, str] | str | Path | None = None,
    target_rate_hz: float = 120.0,
    resample: bool = True,
    max_gap_ms: float = 100.0,
    head_marker_names: Sequence[str] | None = None,
    head_alignment: str = "always",
) -> Recording:
    """Load one sentence file into layout order, mm, model rate and head coordinates.

    Parameters
    ----------
    path : str or Path
        ``.c3d`` or ``.trc``.
    layout : Layout
    label_map : mapping or path, optional
        Vendor label -> layout name, or a file for ``load_label_map``.
    target_rate_hz : float
        The model rate (120 Hz by default).
    resample : bool
        Resample a file at another rate (cubic spline per marker, gaps kept);
        if False such a file is refused.
    max_gap_ms : float
        Longest gap filled by interpolation, ms.
    head_marker_names : sequence of str, optional
        Layout names of head-fixed markers (at least 3); when given, frames
        are rigidly aligned on them to their layout rest positions.
    head_alignment : {"always", "auto"}
        ``"always"`` aligns every file on ``head_marker_names``; ``"auto"``
        only a file that needs it (:func:`head_alignment_needed`), and the
        report's ``head_alignment_note`` says which.

    Returns
    -------
    Recording

    Raises
    ------
    RecordingError
        Unreadable/truncated file, zero frames, unknown units, a layout marker
        missing from the file (unknown labels), an all-NaN marker, a refused
        rate, or a head marker not in the layout. The message names the file.
    """
    if isinstance(label_map, (str, Path)):
        label_map = load_label_map(label_map)
    raw, report = inspect_file(path, layout, label_map=label_map)
    src = str(raw.path)
    if raw.n_frames == 0:
        raise RecordingError(f"{src}: the file holds zero frames")
    if not np.isfinite(report.unit_scale_to_mm):
        raise RecordingError(f"{src}: unknown units {raw.units!r} (expected mm, cm or m)")
    match = report.match
    if match.missing:
        shown = ", ".join(match.missing[:10]) + (" ..." if len(match.missing) > 10 else "")
        extra = ", ".join(repr(s) for s in match.unmatched[:6])
        raise RecordingError(
            f"{src}: {len(match.missing)} of {layout.n_markers} layout markers have no label "
            f"in the file ({shown}); unmatched file labels: {extra or 'none'}. "
            "Use a label map or another layout."
        )
    col = {lab: j for j, lab in enumerate(raw.labels)}
    idx = [col[lab] for _, lab in match.matched]
    pos = raw.positions[:, idx, :] * report.unit_scale_to_mm
    for j, name in enumerate(layout.names):
        if not np.any(np.all(np.isfinite(pos[:, j]), axis=1)):
            raise RecordingError(
                f"{src}: marker {name!r} (file label {match.matched[j][1]!r}) has no valid sample"
            )
    rate = raw.rate_hz
    resampled = False
    if abs(rate - target_rate_hz) > 1e-6 * target_rate_hz:
        if not resample:
            raise RecordingError(
                f"{src}: recorded at {rate:g} Hz, the model rate is {target_rate_hz:g} Hz; "
                "pass resample=True to resample it (cubic spline per marker; on the command "
                "line, leave out --no-resample)"
            )
        if raw.n_frames < 2:
            raise RecordingError(f"{src}: a single frame cannot be resampled from {rate:g} Hz")
        pos = _resample(pos, rate, target_rate_hz)
        rate = target_rate_hz
        resampled = True
    pos, filled = _fill_gaps(pos, rate, max_gap_ms)
    head_names: tuple[str, ...] = ()
    head_rms = float("nan")
    head_note = ""
    if head_alignment not in ("always", "auto"):
        raise RecordingError(f"head_alignment must be 'always' or 'auto', got {head_alignment!r}")
    if head_marker_names:
        unknown = [h for h in head_marker_names if h not in layout.names]
        if unknown:
            raise RecordingError(
                f"{src}: head marker(s) not in layout {layout.name!r}: {', '.join(unknown)}"
            )
        if len(head_marker_names) < 3:
            raise RecordingError(f"{src}: head alignment needs at least 3 head-fixed markers")
        head_idx = [layout.index_of_name(h) for h in head_marker_names]
        needed = True
        if head_alignment == "auto":
            needed, head_note = head_alignment_needed(
                pos[:, head_idx], layout.rest_positions_mm[head_idx]
            )
            head_note = (f"aligned ({head_note})" if needed else head_note)
        if needed:
            head_names = tuple(head_marker_names)
            pos, head_rms = _align_head(pos, layout, head_idx)
    dropped = int(np.count_nonzero(~np.all(np.isfinite(pos), axis=(1, 2))))
    if dropped == pos.shape[0]:
        raise RecordingError(
            f"{src}: every frame has a marker missing after gap filling; nothing usable"
        )
    report = LoadReport(
        path=report.path,
        format=report.format,
        file_labels=report.file_labels,
        source_rate_hz=report.source_rate_hz,
        rate_hz=rate,
        source_frames=report.source_frames,
        n_frames=pos.shape[0],
        units=report.units,
        unit_scale_to_mm=report.unit_scale_to_mm,
        match=match,
        gaps_per_marker=report.gaps_per_marker,
        filled_frames_per_marker={n: c for n, c in zip(layout.names, filled, strict=True) if c},
        dropped_frames=dropped,
        resampled=resampled,
        resample_method=RESAMPLE_METHOD if resampled else "",
        head_markers=head_names,
        head_alignment_rms_mm=head_rms,
        warnings=report.warnings,
        head_alignment_note=head_note,
    )
    return Recording(
        name=Path(path).stem,
        path=raw.path,
        rate_hz=rate,
        positions_mm=pos,
        layout=layout,
        dropped_frames=dropped,
        report=report,
    )


def _natural_key(p: Path) -> list[object]:
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", p.name)]


def sentence_files(folder: str | Path) -> list[Path]:
    """The sentence files (``*.c3d``, ``*.trc``) of a folder in natural sort order.

    Parameters
    ----------
    folder : str or Path

    Returns
    -------
    list of Path
        ``s2`` before ``s10``; hidden files left out.

    Raises
    ------
    RecordingError
        ``folder`` is not a folder.
    """
    f = Path(folder)
    if not f.is_dir():
        raise RecordingError(f"{f}: not a folder")
    files = [
        p for p in f.iterdir() if p.suffix.lower() in MARKER_SUFFIXES and not p.name.startswith(".")
    ]
    return sorted(files, key=_natural_key)


def load_session(
    paths_or_folder: str | Path | Iterable[str | Path], layout: Layout, **kw: object
) -> list[Recording]:
    """Load a session: a folder of sentence files, or an explicit list of files.

    Parameters
    ----------
    paths_or_folder : path or iterable of paths
        A folder (its sentence files, natural sort: ``s2`` before ``s10``) or files.
    layout : Layout
    **kw
        Passed to :func:`load_recording`. A label map given as a path is read once.

    Returns
    -------
    list of Recording
        Sentence order; sentence number = 1-based position.
    """
    if isinstance(paths_or_folder, (str, Path)) and Path(paths_or_folder).is_dir():
        files = sentence_files(paths_or_folder)
        if not files:
            raise RecordingError(f"{paths_or_folder}: no .c3d or .trc files in this folder")
    elif isinstance(paths_or_folder, (str, Path)):
        files = [Path(paths_or_folder)]
    else:
        files = [Path(p) for p in paths_or_folder]
    lm = kw.get("label_map")
    if isinstance(lm, (str, Path)):
        kw["label_map"] = load_label_map(lm)
    return [load_recording(p, layout, **kw) for p in files]  # type: ignore[arg-type]


def estimate_rest_pose(
    recordings: Recording | Sequence[Recording],
    *,
    frame_range: tuple[int, int] | None = None,
    quiet_ms: float = 250.0,
) -> NDArray[np.float64]:
    """The neutral face: a per-marker median over rest frames.

    Parameters
    ----------
    recordings : Recording or sequence of Recording
    frame_range : (start, stop), optional
        Frames ``start:stop`` (0-based, stop exclusive) of every recording;
        default: the quiet opening segment, the first ``quiet_ms`` of each.
    quiet_ms : float
        Length of the opening segment, ms.

    Returns
    -------
    ndarray, shape (n_markers, 3)
        Median position of each marker over the rest frames, mm (NaN samples
        ignored).

    Raises
    ------
    RecordingError
        No recordings, an empty range, or a marker with no valid rest sample.
    """
    recs = [recordings] if isinstance(recordings, Recording) else list(recordings)
    if not recs:
        raise RecordingError("estimate_rest_pose: no recordings given")
    chunks = []
    for r in recs:
        if frame_range is not None:
            a, b = frame_range
            if not (0 <= a < b):
                raise RecordingError(f"{r.name}: bad rest frame range {frame_range}")
            chunk = r.positions_mm[a:b]
        else:
            n = max(1, int(round(quiet_ms * 1e-3 * r.rate_hz)))
            chunk = r.positions_mm[:n]
        if chunk.shape[0] == 0:
            raise RecordingError(
                f"{r.path or r.name}: rest frame range {frame_range} is past the end "
                f"({r.n_frames} frames)"
            )
        chunks.append(chunk)
    allf = np.concatenate(chunks)
    ok = np.any(np.isfinite(allf), axis=0).all(axis=1)
    if not ok.all():
        bad = [recs[0].layout.names[i] for i in np.flatnonzero(~ok)]
        raise RecordingError(f"no valid rest sample for marker(s): {', '.join(bad)}")
    rest: NDArray[np.float64] = np.nanmedian(allf, axis=0)
    return rest
