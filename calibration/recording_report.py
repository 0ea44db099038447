"""What loading a marker file found and did: the :class:`LoadReport`.

:func:`facestream.calibration.recordings.inspect_file` fills one from the file
as read (rate, frames, units, gaps per file label, the label match) and
:func:`facestream.calibration.recordings.load_recording` completes it with what
loading did (resampling, samples filled, frames dropped, head alignment).
``facestream inspect`` prints :meth:`LoadReport.format_text`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from facestream.calibration.recording_labels import LabelMatch

__all__ = ["LoadReport"]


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
        if self.head_alignment_note:
            lines.append(f"  head alignment: {self.head_alignment_note}")
        for w in self.warnings:
            lines.append(f"  warning: {w}")
        return "\n".join(lines)
