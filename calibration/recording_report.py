"""What loading a marker file found and did: the :class:`LoadReport`.

:func:`facestream.calibration.recordings.inspect_file` fills one from the file
as read (rate, frames, units, gaps per file label, the label match) and
:func:`facestream.calibration.recordings.load_recording` completes it with what
loading did (resampling, samples filled, frames dropped, head alignment).
``facestream inspect`` prints :meth:`LoadReport.format_text`;
``facestream clean`` writes :meth:`LoadReport.as_dict` into
``clean_report.json``, and it, ``calibrate`` and ``inspect --session``
print :func:`summarize_session`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from facestream.calibration.recording_labels import LabelMatch

__all__ = ["LoadReport", "summarize_by_folder", "summarize_session"]


#: Warnings :func:`summarize_session` shows; the others are counted.
SHOWN_WARNINGS = 5


def _num(x: float) -> float | None:
    """JSON has no NaN: a missing figure is null."""
    return float(x) if math.isfinite(x) else None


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
    head_pose_filter : str
        How the head pose was filtered (empty: not aligned).
    head_drift_mm : dict
        Head marker -> median RMS change of its distances to the other head
        markers, mm (the rigidity of each; noise alone gives 0.15-0.4 mm).
    head_downweighted : tuple of str
        Head markers down-weighted as non-rigid.
    filled_by_method : dict
        ``"spline"`` / ``"low-rank"`` -> samples filled that way.
    fill_model_rank : int
        Rank of the session's gap model (0: none).
    fill_error_mm : float
        The gap model's leave-out fill error against recorded samples, mm
        (NaN without a model).
    head_motion_note : str
        ``inspect``'s figures on the head markers as recorded: how far they
        move and sit from the layout, their rigid-fit RMS and drift.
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
    head_pose_filter: str = ""
    head_drift_mm: dict[str, float] = field(default_factory=dict)
    head_downweighted: tuple[str, ...] = ()
    filled_by_method: dict[str, int] = field(default_factory=dict)
    fill_model_rank: int = 0
    fill_error_mm: float = float("nan")
    head_motion_note: str = ""

    def as_dict(self) -> dict[str, Any]:
        """What loading did to the file, as JSON-safe data (NaN -> None).

        Returns
        -------
        dict
            ``file``, rates and frames, ``labels`` (layout name -> file
            label), ``head_alignment`` (aligned, markers, rigid-fit RMS,
            drift per marker, down-weighted markers, pose filter, note),
            ``gaps`` (missing samples in the file, filled samples per marker
            and by method, the gap model's rank and leave-out error),
            ``dropped_frames`` and ``warnings``. The per-file part of
            ``clean_report.json`` (``docs/loading.md``).
        """
        missing = sum(v[1] for v in self.gaps_per_marker.values())
        return {
            "file": None if self.path is None else str(self.path),
            "format": self.format,
            "source_rate_hz": self.source_rate_hz,
            "rate_hz": self.rate_hz,
            "resampled": self.resampled,
            "resample_method": self.resample_method or None,
            "source_frames": self.source_frames,
            "n_frames": self.n_frames,
            "units": self.units,
            "labels": {name: label for name, label in self.match.matched},
            "head_alignment": {
                "aligned": bool(self.head_markers),
                "head_markers": list(self.head_markers),
                "rigid_fit_rms_mm": _num(self.head_alignment_rms_mm),
                "drift_mm": {k: _num(v) for k, v in self.head_drift_mm.items()},
                "downweighted": list(self.head_downweighted),
                "pose_filter": self.head_pose_filter or None,
                "note": self.head_alignment_note or None,
            },
            "gaps": {
                "missing_samples_in_file": int(missing),
                "filled_samples": int(sum(self.filled_frames_per_marker.values())),
                "filled_per_marker": dict(self.filled_frames_per_marker),
                "filled_by_method": dict(self.filled_by_method),
                "model_rank": self.fill_model_rank or None,
                "estimated_fill_error_mm": _num(self.fill_error_mm),
            },
            "dropped_frames": self.dropped_frames,
            "warnings": list(self.warnings),
        }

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
            how = ", ".join(f"{k} {v}" for k, v in self.filled_by_method.items())
            lines.append(
                f"  filled {filled} samples in gaps up to the limit ({how}); "
                f"dropped frames {self.dropped_frames}"
            )
            if self.filled_by_method.get("low-rank"):
                lines.append(
                    f"    low-rank gap model: rank {self.fill_model_rank}, leave-out fill "
                    f"error {self.fill_error_mm:.2f} mm RMS (against recorded samples)"
                )
        if self.head_markers:
            lines.append(
                f"  head alignment on {', '.join(self.head_markers)}: "
                f"median rigid-fit RMS {self.head_alignment_rms_mm:.3f} mm; pose filter: "
                f"{self.head_pose_filter}"
            )
            if self.head_downweighted:
                lines.append(f"    down-weighted: {', '.join(self.head_downweighted)}")
        if self.head_motion_note:
            lines.append(f"  head markers {self.head_motion_note}")
        if self.head_alignment_note:
            lines.append(f"  head alignment: {self.head_alignment_note}")
        for w in self.warnings:
            lines.append(f"  warning: {w}")
        return "\n".join(lines)


def summarize_session(reports: Sequence[LoadReport]) -> list[str]:
    """A few lines on what loading did to a session: head alignment, gaps, dropped frames.

    Parameters
    ----------
    reports : sequence of LoadReport
        The session's files (``Recording.report``), in order.

    Returns
    -------
    list of str
        The head alignment (markers, pose filter, rigid-fit RMS median and
        worst file; or why not), down-weighted head markers, the samples
        filled by method with the gap model's leave-out error, the frames
        dropped, and the files' warnings (the first few). Printed by
        ``clean``, ``calibrate`` and ``inspect --session``.
    """
    if not reports:
        return []
    n_frames = sum(r.n_frames for r in reports)
    aligned = [r for r in reports if r.head_markers]
    lines = []
    if aligned:
        rms = [
            (r.head_alignment_rms_mm, r) for r in aligned if math.isfinite(r.head_alignment_rms_mm)
        ]
        worst = max(rms, key=lambda x: x[0]) if rms else None
        med = sorted(x for x, _ in rms)[len(rms) // 2] if rms else float("nan")
        where = f", worst {worst[0]:.2f} mm in {_name(worst[1])}" if worst else ""
        lines.append(
            f"head alignment on {','.join(aligned[0].head_markers)}: {len(aligned)} of "
            f"{len(reports)} files; pose filter {aligned[0].head_pose_filter}; rigid-fit RMS "
            f"median {med:.2f} mm{where}"
        )
        down = sorted({f"{m} ({_name(r)})" for r in aligned for m in r.head_downweighted})
        if down:
            lines.append(f"  down-weighted head markers: {', '.join(down[:8])}"
                         + (" ..." if len(down) > 8 else ""))
    elif reports[0].head_alignment_note:
        lines.append(f"head alignment: none ({reports[0].head_alignment_note})")
    by_method: dict[str, int] = {}
    for r in reports:
        for k, v in r.filled_by_method.items():
            by_method[k] = by_method.get(k, 0) + v
    dropped = sum(r.dropped_frames for r in reports)
    gap = f"gaps: filled {sum(by_method.values())} samples"
    if by_method:
        gap += " (" + ", ".join(f"{k} {v}" for k, v in by_method.items()) + ")"
    rank = reports[0].fill_model_rank
    if rank:
        gap += (f"; low-rank gap model rank {rank}, leave-out fill error "
                f"{reports[0].fill_error_mm:.2f} mm RMS")
    share = 100.0 * dropped / n_frames if n_frames else 0.0
    lines.append(f"{gap}; dropped {dropped} of {n_frames} frames ({share:.1f} %)")
    warned = [(r, w) for r in reports for w in r.warnings]
    if warned:
        n_files = len({id(r) for r, _ in warned})
        lines.append(f"warnings: {len(warned)} in {n_files} file(s)")
        lines.extend(f"  warning: {w}" for _, w in warned[:SHOWN_WARNINGS])
        if len(warned) > SHOWN_WARNINGS:
            lines.append(f"  ... and {len(warned) - SHOWN_WARNINGS} more (each file's report)")
    return lines


def _name(r: LoadReport) -> str:
    return "?" if r.path is None else r.path.name


def summarize_by_folder(reports: Sequence[LoadReport]) -> list[str]:
    """:func:`summarize_session` per folder (a command given several sessions), in order."""
    groups: dict[str, list[LoadReport]] = {}
    for r in reports:
        groups.setdefault("" if r.path is None else str(r.path.parent), []).append(r)
    if len(groups) == 1:
        return summarize_session(reports)
    return [f"{folder}: {line}" for folder, g in groups.items() for line in summarize_session(g)]
