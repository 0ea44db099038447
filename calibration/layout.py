"""Facial marker layouts.

A layout is data: a table of markers, each with a layout id, a unique name, a
region label and a rest position in head coordinates (mm). The default is the
57-marker speech layout of Lucero & Munhall, shipped as ``data/face57.csv``.
A user's own CSV with another marker count or other names loads the same way.

Head coordinates: x toward the subject's left, y up, z forward out of the
face, millimetres, origin about 100 mm behind the nose bridge at eye height.
"""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

__all__ = ["Layout", "LayoutError", "load_layout", "default_layout", "DEFAULT_LAYOUT_NAME"]

DEFAULT_LAYOUT_NAME = "face57"
REQUIRED_COLUMNS = ("id", "name", "region", "x_mm", "y_mm", "z_mm")


class LayoutError(ValueError):
    """A layout table is malformed (missing column, duplicate id or name, bad number)."""


@dataclass(frozen=True, eq=False)
class Layout:
    """A facial marker layout.

    Parameters
    ----------
    ids : tuple of int, length n_markers
        Layout ids, unique and positive (1..57 for the default layout).
    names : tuple of str, length n_markers
        Unique marker names, as they appear as C3D/TRC labels.
    regions : tuple of str, length n_markers
        Anatomical region of each marker (``"mouth"``, ``"left_brow"``...).
    rest_positions_mm : ndarray, shape (n_markers, 3)
        Nominal rest positions in head coordinates, mm.
    name : str
        A short identifier of the layout, stored in model files and logs.
    """

    ids: tuple[int, ...]
    names: tuple[str, ...]
    regions: tuple[str, ...]
    rest_positions_mm: NDArray[np.float64]
    name: str = DEFAULT_LAYOUT_NAME

    def __post_init__(self) -> None:
        n = len(self.ids)
        if not (len(self.names) == len(self.regions) == n):
            raise LayoutError("ids, names and regions must have the same length")
        if self.rest_positions_mm.shape != (n, 3):
            raise LayoutError(
                f"rest_positions_mm has shape {self.rest_positions_mm.shape}, expected ({n}, 3)"
            )
        if n == 0:
            raise LayoutError("a layout needs at least one marker")
        _check_unique("id", [str(i) for i in self.ids])
        _check_unique("name", list(self.names))
        if any(i <= 0 or i > 65535 for i in self.ids):
            raise LayoutError("marker ids must be in 1..65535 (they travel as u16 on the wire)")
        if not np.all(np.isfinite(self.rest_positions_mm)):
            raise LayoutError("rest positions must be finite numbers")
        self.rest_positions_mm.setflags(write=False)

    @property
    def n_markers(self) -> int:
        return len(self.ids)

    def index_of_id(self, marker_id: int) -> int:
        """Column index (0-based, layout order) of a layout id."""
        try:
            return self.ids.index(marker_id)
        except ValueError:
            raise LayoutError(f"marker id {marker_id} is not in layout {self.name!r}") from None

    def index_of_name(self, name: str) -> int:
        """Column index (0-based, layout order) of a marker name."""
        try:
            return self.names.index(name)
        except ValueError:
            raise LayoutError(f"marker {name!r} is not in layout {self.name!r}") from None

    def indices_of_ids(self, marker_ids: list[int] | tuple[int, ...]) -> list[int]:
        return [self.index_of_id(i) for i in marker_ids]

    def to_csv_text(self) -> str:
        """The layout as CSV text with the columns of ``face57.csv``."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(REQUIRED_COLUMNS)
        rows = zip(self.ids, self.names, self.regions, self.rest_positions_mm, strict=True)
        for i, nm, rg, p in rows:
            w.writerow([i, nm, rg, *(f"{v:.6g}" for v in p)])
        return buf.getvalue()

    def same_as(self, other: Layout) -> bool:
        """True when both layouts have the same ids, names and rest positions."""
        return (
            self.ids == other.ids
            and self.names == other.names
            and bool(np.allclose(self.rest_positions_mm, other.rest_positions_mm, atol=1e-6))
        )


def _check_unique(what: str, values: list[str]) -> None:
    seen: set[str] = set()
    dups = sorted({v for v in values if v in seen or seen.add(v)})  # type: ignore[func-returns-value]
    if dups:
        raise LayoutError(f"duplicate marker {what}(s): {', '.join(dups)}")


def parse_layout_csv(text: str, *, name: str, source: str = "<string>") -> Layout:
    """Parse layout CSV text (columns ``id,name,region,x_mm,y_mm,z_mm``)."""
    reader = csv.DictReader(io.StringIO(text))
    header = [h.strip() for h in (reader.fieldnames or [])]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise LayoutError(f"{source}: missing column(s) {', '.join(missing)}; found {header}")
    ids: list[int] = []
    names: list[str] = []
    regions: list[str] = []
    rest: list[list[float]] = []
    for line_no, row in enumerate(reader, start=2):
        row = {k.strip(): (v or "").strip() for k, v in row.items() if k is not None}
        try:
            ids.append(int(row["id"]))
            rest.append([float(row["x_mm"]), float(row["y_mm"]), float(row["z_mm"])])
        except ValueError as exc:
            raise LayoutError(f"{source}, line {line_no}: {exc}") from None
        if not row["name"]:
            raise LayoutError(f"{source}, line {line_no}: empty marker name")
        names.append(row["name"])
        regions.append(row["region"])
    try:
        return Layout(
            ids=tuple(ids),
            names=tuple(names),
            regions=tuple(regions),
            rest_positions_mm=np.asarray(rest, dtype=np.float64).reshape(-1, 3),
            name=name,
        )
    except LayoutError as exc:
        raise LayoutError(f"{source}: {exc}") from None


def load_layout(path: str | Path | None = None) -> Layout:
    """Load a layout CSV; ``None`` gives the default 57-marker layout.

    Parameters
    ----------
    path : str or Path, optional
        A CSV with columns ``id,name,region,x_mm,y_mm,z_mm``.

    Returns
    -------
    Layout

    Raises
    ------
    LayoutError
        For a missing column, a duplicate id or name, or a malformed number;
        the message names the file.
    """
    if path is None:
        return default_layout()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise LayoutError(f"{p}: cannot read layout: {exc.strerror}") from None
    return parse_layout_csv(text, name=p.stem, source=str(p))


def default_layout() -> Layout:
    """The embedded 57-marker face layout (``calibration/data/face57.csv``)."""
    text = resources.files("facestream.calibration").joinpath("data/face57.csv").read_text("utf-8")
    return parse_layout_csv(text, name=DEFAULT_LAYOUT_NAME, source="face57.csv")
