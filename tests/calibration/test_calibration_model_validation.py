"""A model file is checked member by member: dtype, shape, finiteness, the covariance.

An adversarial run loaded a model whose ``metrics["selected_covariance"]``
was a string (a traceback when the service started) or held NaN (it loaded,
then the occlusion fill failed). Each bad file here carries a valid content
hash, computed below from the specification in ``docs/model-format.md``
rather than with the module's own code, so that only the new checks can
refuse it; each must give one :class:`ModelFileError` naming the file and
the field, and ``facestream serve --model`` exit code 1 with one line.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from facestream.calibration.layout import default_layout
from facestream.calibration.model_file import (
    MeshData,
    ModelFileError,
    RegionModelFile,
    load_model,
    save_model,
)
from facestream.service.cli import main

K = 3


def make_model(*, metrics: dict[str, Any] | None = None) -> RegionModelFile:
    layout = default_layout()
    rng = np.random.default_rng(0)
    sel_ids = (40, 34, 13)
    c = rng.normal(size=(K, layout.n_markers))
    c[:, [layout.index_of_id(i) for i in sel_ids]] = np.eye(K)
    mesh = MeshData(
        vertices_mm=rng.normal(size=(10, 3)),
        faces=np.array([[0, 1, 2], [2, 3, 4]], dtype=np.int32),
        weights=rng.normal(size=(10, K)),
        marker_vertex_indices=np.arange(layout.n_markers, dtype=np.int64) % 10,
        source="default",
        registration_residual_mm=0.0,
    )
    return RegionModelFile(
        layout=layout, rest_positions_mm=layout.rest_positions_mm + 0.5, selected_ids=sel_ids,
        coefficients=c, head_marker_ids=(1, 2, 3), rate_hz=120.0, method="cpqr",
        metrics=metrics or {}, mesh=mesh,
    )


def _plain_nulls(obj: Any) -> Any:
    """Non-finite floats as None, as the saved canonical metadata has them."""
    if isinstance(obj, dict):
        return {k: _plain_nulls(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_plain_nulls(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def spec_model_id(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> str:
    """The model id as docs/model-format.md defines it."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = arrays[name]
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    body = {k: v for k, v in _plain_nulls(meta).items() if k != "model_id"}
    h.update(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())
    return h.hexdigest()[:16]


Edit = Callable[[dict[str, np.ndarray], dict[str, Any]], None]


def write_edited(path: Path, edit: Edit) -> Path:
    """A good model file, edited by ``edit(arrays, metadata)``, with a matching hash."""
    save_model(path, make_model())
    with np.load(path, allow_pickle=False) as z:
        arrays = {name: z[name] for name in z.files}
    meta = json.loads(str(arrays.pop("metadata")[0]))
    edit(arrays, meta)
    meta["model_id"] = spec_model_id(arrays, meta)
    arrays["metadata"] = np.array([json.dumps(meta, sort_keys=True)])  # NaN stays a literal
    np.savez(path, **arrays)
    return path


def covariance(value: Any) -> Edit:
    def edit(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        meta["metrics"]["selected_covariance"] = value

    return edit


def member(name: str, value: Callable[[np.ndarray], np.ndarray]) -> Edit:
    def edit(arrays: dict[str, np.ndarray], meta: dict[str, Any]) -> None:
        arrays[name] = value(arrays[name])

    return edit


def _with(index: tuple[int, ...], x: float) -> Callable[[np.ndarray], np.ndarray]:
    def change(a: np.ndarray) -> np.ndarray:
        a = a.copy()
        a[index] = x
        return a

    return change


EYE = np.eye(K).tolist()
BAD_FILES = {
    "string covariance": (covariance("abc"), "must be a 3 x 3 matrix"),
    "strings in the covariance": (covariance([["1"] * K] * K), "must hold numbers only"),
    "booleans in the covariance": (covariance([[True] * K] * K), "must hold numbers only"),
    "null covariance entries": (covariance([[None] * K] * K), "holds null"),
    "NaN covariance": (covariance([[float("nan")] * K] * K), "holds NaN or infinity"),
    "infinite covariance": (covariance([[1.0, 0, 0], [0, float("inf"), 0], [0, 0, 1]]),
                            "holds NaN or infinity"),
    "covariance of the wrong size": (covariance(np.eye(K + 1).tolist()), "must be a 3 x 3"),
    "ragged covariance": (covariance([[1.0, 0.0, 0.0], [0.0, 1.0], [0.0, 0.0, 1.0]]),
                          "must be a 3 x 3"),
    "asymmetric covariance": (covariance([[1, 0.5, 0], [0, 1, 0], [0, 0, 1]]), "not symmetric"),
    "indefinite covariance": (covariance([[1, 2, 0], [2, 1, 0], [0, 0, 1]]),
                              "not positive semi-definite"),
    "string coefficients": (member("coefficients", lambda a: a.astype(str)),
                            "member coefficients must be a float array, got dtype <U"),
    "float marker ids": (member("layout_ids", lambda a: a.astype(np.float64)),
                         "member layout_ids must be an integer array"),
    "3-D coefficients": (member("coefficients", lambda a: a[None]),
                         "member coefficients must have 2 dimension(s)"),
    "NaN coefficient": (member("coefficients", _with((0, 0), np.nan)),
                        "coefficients contains NaN or infinity"),
    "infinite rest position": (member("rest_positions_mm", _with((4, 1), np.inf)),
                               "rest_positions_mm contains NaN or infinity"),
    "NaN mesh vertex": (member("mesh_vertices_mm", _with((2, 0), np.nan)),
                        "mesh_vertices_mm contains NaN or infinity"),
    "NaN mesh weight": (member("mesh_weights", _with((1, 1), np.nan)),
                        "mesh_weights contains NaN or infinity"),
    "face index beyond int32": (member("mesh_faces", lambda a: _with((0, 0), 2**32)(
        a.astype(np.int64))), "member mesh_faces holds values outside int32"),
    "marker vertex out of range": (member("mesh_marker_vertex_indices", _with((0,), 99)),
                                   "marker_vertex_indices index vertices out of range"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_a_bad_member_is_refused_naming_file_and_field(case: str, tmp_path: Path) -> None:
    edit, message = BAD_FILES[case]
    path = write_edited(tmp_path / "bad.npz", edit)
    with pytest.raises(ModelFileError) as info:
        load_model(path)
    text = str(info.value)
    assert text.startswith(f"{path}: ") and message in text
    assert "content hash" not in text  # the hash was valid: the check itself refused it


@pytest.mark.parametrize("case", ["string covariance", "NaN covariance", "NaN mesh weight"])
def test_serve_with_a_bad_model_is_exit_1_with_one_line(
    case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    edit, message = BAD_FILES[case]
    path = write_edited(tmp_path / "bad.npz", edit)
    assert main(["serve", "--model", str(path), "--source", "udp://127.0.0.1:0"]) == 1
    err = capsys.readouterr().err
    assert "Traceback" not in err
    (line,) = err.strip().splitlines()
    assert line.startswith("facestream serve: error: ") and "bad.npz" in line and message in line


def test_a_good_covariance_round_trips(tmp_path: Path) -> None:
    cov = [[2.0, 0.5, 0.0], [0.5, 1.0, 0.25], [0.0, 0.25, 1.0]]
    path = write_edited(tmp_path / "good.npz", covariance(cov))
    assert load_model(path).metrics["selected_covariance"] == cov
    m = make_model(metrics={"selected_covariance": np.array(cov)})  # an array is fine in code
    save_model(tmp_path / "saved.npz", m)
    assert load_model(tmp_path / "saved.npz").metrics["selected_covariance"] == cov


def test_an_unedited_file_still_loads(tmp_path: Path) -> None:
    path = write_edited(tmp_path / "same.npz", lambda arrays, meta: None)
    assert load_model(path).model_id == make_model().model_id  # the spec's hash is the module's


def test_a_model_built_in_code_gets_the_same_checks() -> None:
    with pytest.raises(ModelFileError, match=r"<model>: metrics\['selected_covariance'\] holds"):
        make_model(metrics={"selected_covariance": [[float("nan")] * K] * K})
    m = make_model()
    assert m.mesh is not None
    bad = m.mesh.weights.copy()
    bad[0, 0] = np.inf
    with pytest.raises(ModelFileError, match="mesh_weights contains NaN or infinity"):
        replace(m, mesh=replace(m.mesh, weights=bad), model_id="")
