"""The top-level API a lab's script uses (facestream/__init__.py, README): load a model,
reconstruct every marker from the selected ones, with a clear error for a wrong shape."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.layout import default_layout

import facestream


def _model() -> facestream.RegionModelFile:
    layout = default_layout()
    selected_ids = (40, 34, 13)
    coefficients = np.random.default_rng(0).normal(size=(3, layout.n_markers))
    coefficients[:, [layout.index_of_id(i) for i in selected_ids]] = np.eye(3)
    return facestream.RegionModelFile(
        layout=layout,
        rest_positions_mm=layout.rest_positions_mm,
        selected_ids=selected_ids,
        coefficients=coefficients,
        head_marker_ids=(),
        rate_hz=120.0,
        method="test",
    )


def test_the_readme_example_runs(tmp_path: Path) -> None:
    from facestream.calibration.model_file import save_model

    save_model(tmp_path / "model.npz", _model())
    model = facestream.load_model(tmp_path / "model.npz")
    disp_selected_mm = np.zeros((120, model.k, 3))
    disp_all_mm = model.reconstruct(disp_selected_mm)
    positions_mm = model.rest_positions_mm + disp_all_mm
    assert disp_all_mm.shape == positions_mm.shape == (120, 57, 3)
    assert model.reconstruct(np.ones((model.k, 3))).shape == (57, 3)  # one frame, no batch


@pytest.mark.parametrize("shape", [(3, 2), (4, 3), (2, 3), (3,), (), (10, 3, 2), (10, 4, 3)])
def test_reconstruct_refuses_a_wrong_shape(shape: tuple[int, ...]) -> None:
    # (3, 2) returned (57, 2) and (4, 3) raised a bare einsum error before.
    want = r"shape .*; expected \(\.\.\., 3, 3\).*ids \[40, 34, 13\]"
    with pytest.raises(ValueError, match=want):
        _model().reconstruct(np.zeros(shape))
