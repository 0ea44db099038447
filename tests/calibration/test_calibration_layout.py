"""The face layout: default table, user CSVs and their errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.layout import (
    Layout,
    LayoutError,
    default_layout,
    load_layout,
    parse_layout_csv,
)

HEADER = "id,name,region,x_mm,y_mm,z_mm\n"


def test_default_layout_has_57_markers_with_paper_ids() -> None:
    lay = default_layout()
    assert lay.n_markers == 57
    assert lay.ids == tuple(range(1, 58))
    assert lay.names[lay.index_of_id(40)] == "LIP_LCN"
    assert lay.rest_positions_mm.shape == (57, 3)
    assert load_layout(None).same_as(lay)


def test_custom_csv_with_other_count_and_names(tmp_path: Path) -> None:
    p = tmp_path / "mine.csv"
    p.write_text(HEADER + "10,A,r,1,2,3\n20,B,r,4,5,6\n7,C,s,7,8,9\n")
    lay = load_layout(p)
    assert lay.name == "mine"
    assert lay.ids == (10, 20, 7)
    assert lay.names == ("A", "B", "C")
    np.testing.assert_array_equal(lay.rest_positions_mm[2], [7, 8, 9])
    assert lay.index_of_name("B") == 1


def test_layout_csv_round_trip() -> None:
    lay = default_layout()
    again = parse_layout_csv(lay.to_csv_text(), name="x")
    assert again.same_as(lay)


@pytest.mark.parametrize(
    ("body", "pattern"),
    [
        (HEADER + "1,A,r,0,0,0\n1,B,r,0,0,0\n", r"duplicate marker id\(s\): 1"),
        (HEADER + "1,A,r,0,0,0\n2,A,r,0,0,0\n", r"duplicate marker name\(s\): A"),
        ("id,name,x_mm,y_mm,z_mm\n1,A,0,0,0\n", r"missing column\(s\) region"),
        ("id,name,region,x_mm\n1,A,r,0\n", r"missing column\(s\) y_mm, z_mm"),
        (HEADER + "1,A,r,zero,0,0\n", r"line 2"),
        (HEADER + "0,A,r,0,0,0\n", r"ids must be in 1\.\.65535"),
        (HEADER, r"at least one marker"),
    ],
)
def test_bad_layout_csv_names_the_file(tmp_path: Path, body: str, pattern: str) -> None:
    p = tmp_path / "bad.csv"
    p.write_text(body)
    with pytest.raises(LayoutError, match=pattern) as info:
        load_layout(p)
    assert "bad.csv" in str(info.value)


def test_unreadable_layout_file(tmp_path: Path) -> None:
    with pytest.raises(LayoutError, match=r"cannot read layout"):
        load_layout(tmp_path / "nope.csv")


def test_layout_rest_positions_are_read_only() -> None:
    lay = Layout((1, 2), ("a", "b"), ("r", "r"), np.zeros((2, 3)), name="t")
    with pytest.raises(ValueError, match="read-only"):
        lay.rest_positions_mm[0, 0] = 1.0
