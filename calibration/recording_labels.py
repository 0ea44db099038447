"""Matching a marker file's labels to a layout's names, and label maps.

A vendor's file names its markers its own way (``Subject:LIP_UC``, ``lip_uc``,
or a number). :func:`match_labels` maps each layout name to one file label:
an explicit label map first (vendor label -> layout name, read by
:func:`load_label_map` from a CSV or JSON file), then the exact label, then
the label without a vendor prefix (``Subject:Marker`` -> ``Marker``), then the
same case-insensitively. Two file labels for one layout marker, or a label
map naming a marker the layout lacks, is a ``RecordingError`` that names the
file and the labels; what is missing or left over is reported in the
:class:`LabelMatch`, and :func:`facestream.calibration.recordings.load_recording`
refuses a file with layout markers missing.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from facestream.calibration.c3d_io import RecordingError
from facestream.calibration.layout import Layout

__all__ = ["LabelMatch", "load_label_map", "match_labels"]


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
