"""The model file: round trip, atomic save, version/layout checks, no scipy."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from facestream.calibration.layout import Layout, default_layout
from facestream.calibration.model_file import (
    FORMAT_VERSION,
    MeshData,
    ModelFileError,
    RegionModelFile,
    load_model,
    save_model,
)


def make_model(with_mesh: bool = False) -> RegionModelFile:
    layout = default_layout()
    rng = np.random.default_rng(0)
    sel_ids = (40, 34, 13)
    idx = [layout.index_of_id(i) for i in sel_ids]
    c = rng.normal(size=(3, layout.n_markers))
    c[:, idx] = np.eye(3)
    mesh = None
    if with_mesh:
        mesh = MeshData(
            vertices_mm=rng.normal(size=(10, 3)),
            faces=np.array([[0, 1, 2], [2, 3, 4]], dtype=np.int32),
            weights=rng.normal(size=(10, 3)),
            marker_vertex_indices=np.arange(layout.n_markers, dtype=np.int64) % 10,
            source="default",
            registration_residual_mm=0.0,
        )
    return RegionModelFile(
        layout=layout,
        rest_positions_mm=layout.rest_positions_mm + 0.5,
        selected_ids=sel_ids,
        coefficients=c,
        head_marker_ids=(1, 2, 3, 12),
        rate_hz=120.0,
        method="cpqr",
        metrics={"sigma_k": np.float64(92.2), "k_curve": [{"k": 1, "x": float("nan")}]},
        provenance={"train_sentences": list(range(1, 31))},
        mesh=mesh,
    )


@pytest.mark.parametrize("with_mesh", [False, True])
def test_round_trip(tmp_path: Path, with_mesh: bool) -> None:
    m = make_model(with_mesh)
    p = tmp_path / "model.npz"
    save_model(p, m)
    got = load_model(p, layout=default_layout())
    assert got.model_id == m.model_id and len(m.model_id) == 16
    assert got.selected_ids == m.selected_ids
    assert np.array_equal(got.coefficients, m.coefficients)
    assert np.array_equal(got.rest_positions_mm, m.rest_positions_mm)
    assert got.head_marker_ids == m.head_marker_ids
    assert got.metrics["sigma_k"] == 92.2 and got.metrics["k_curve"][0]["x"] is None
    assert got.layout.same_as(m.layout) and got.layout.regions == m.layout.regions
    if with_mesh:
        assert got.mesh is not None and np.array_equal(got.mesh.weights, m.mesh.weights)
    else:
        assert got.mesh is None
    assert got.selected_indices == (39, 33, 12)


def test_file_holds_no_pickles_and_a_json_metadata_string(tmp_path: Path) -> None:
    p = tmp_path / "model.npz"
    save_model(p, make_model())
    with np.load(p, allow_pickle=False) as z:
        meta = json.loads(str(z["metadata"][0]))
        assert all(z[n].dtype != object for n in z.files)
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["model_id"] == make_model().model_id


def test_save_is_atomic_and_leaves_no_temporary_file(tmp_path: Path) -> None:
    p = tmp_path / "model.npz"
    save_model(p, make_model())
    save_model(p, replace(make_model(), method="fssr", model_id=""))
    assert [f.name for f in tmp_path.iterdir()] == ["model.npz"]
    assert load_model(p).method == "fssr"


def test_model_id_depends_on_content() -> None:
    a = make_model()
    b = replace(a, rate_hz=100.0, model_id="")
    assert a.model_id != b.model_id


def _rewrite(path: Path, mutate) -> None:
    with np.load(path, allow_pickle=False) as z:
        data = {n: z[n] for n in z.files}
    meta = json.loads(str(data["metadata"][0]))
    mutate(data, meta)
    data["metadata"] = np.array([json.dumps(meta)])
    np.savez(path, **data)


def test_unknown_version_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "model.npz"
    save_model(p, make_model())
    _rewrite(p, lambda d, m: m.update(format_version=99))
    with pytest.raises(ModelFileError, match=r"model\.npz: unknown model format version 99"):
        load_model(p)


def test_layout_mismatch_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "model.npz"
    save_model(p, make_model())
    lay = default_layout()
    other = Layout(ids=lay.ids, names=tuple(n + "x" for n in lay.names), regions=lay.regions,
                   rest_positions_mm=lay.rest_positions_mm.copy(), name="other")
    with pytest.raises(ModelFileError, match="does not match layout 'other'.*names differ"):
        load_model(p, layout=other)
    small = Layout(ids=lay.ids[:10], names=lay.names[:10], regions=lay.regions[:10],
                   rest_positions_mm=lay.rest_positions_mm[:10].copy(), name="ten")
    with pytest.raises(ModelFileError, match="57 markers.*'ten' \\(10 markers\\)"):
        load_model(p, layout=small)


def test_edited_content_is_refused(tmp_path: Path) -> None:
    p = tmp_path / "model.npz"
    save_model(p, make_model())

    def bump(d, m):
        d["coefficients"] = d["coefficients"].copy()
        d["coefficients"][0, 0] += 1.0

    _rewrite(p, bump)
    with pytest.raises(ModelFileError, match="content hash .* does not match"):
        load_model(p)


def test_not_a_model_file(tmp_path: Path) -> None:
    p = tmp_path / "junk.npz"
    p.write_bytes(b"not a zip")
    with pytest.raises(ModelFileError, match="junk.npz: not a readable .npz"):
        load_model(p)
    q = tmp_path / "plain.npz"
    np.savez(q, x=np.zeros(3))
    with pytest.raises(ModelFileError, match="no 'metadata' member"):
        load_model(q)
    with pytest.raises(ModelFileError, match="no such model file"):
        load_model(tmp_path / "missing.npz")


def test_inconsistent_model_is_refused() -> None:
    m = make_model()
    bad = m.coefficients.copy()
    bad[0, m.selected_indices[0]] = 0.5
    with pytest.raises(ModelFileError, match=r"C\[:, S\] != I"):
        replace(m, coefficients=bad, model_id="")
    with pytest.raises(ModelFileError, match="coefficients have shape"):
        replace(m, coefficients=m.coefficients[:, :10], model_id="")
    with pytest.raises(ModelFileError, match="marker id 99 is not in layout"):
        replace(m, selected_ids=(40, 34, 99), model_id="")


def test_reconstruct() -> None:
    m = make_model()
    d = np.random.default_rng(1).normal(size=(5, 3, 3))
    out = m.reconstruct(d)
    assert out.shape == (5, 57, 3)
    assert np.allclose(out[:, list(m.selected_indices)], d)


def test_loading_a_model_does_not_import_scipy(tmp_path: Path) -> None:
    p = tmp_path / "model.npz"
    save_model(p, make_model(with_mesh=True))
    code = (
        "import sys\n"
        "import facestream.calibration.model_file as mf\n"
        f"m = mf.load_model({str(p)!r})\n"
        "assert m.k == 3\n"
        "bad = sorted(x for x in sys.modules if x == 'scipy' or x.startswith('scipy.'))\n"
        "print('SCIPY' if bad else 'CLEAN', bad[:5])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.startswith("CLEAN"), out.stdout


def test_zip_members_are_plain_npy(tmp_path: Path) -> None:
    p = tmp_path / "model.npz"
    save_model(p, make_model())
    with zipfile.ZipFile(p) as z:
        names = set(z.namelist())
    assert {"metadata.npy", "coefficients.npy", "selected_ids.npy", "layout_ids.npy"} <= names
