"""The region-model file: what calibration hands to the streaming service.

A model file is a NumPy ``.npz`` archive read with ``allow_pickle=False``:
every member is a plain numeric array except ``metadata``, a one-element
array of str holding a JSON document. Nothing in the file can execute code
when loaded, and the service can read it with numpy and json alone: this
module imports neither scipy nor anything else heavy (a test checks that in
a fresh interpreter).

The file carries everything needed to run and to audit the model: the
layout (ids, names, regions, nominal rest positions, layout name), the
session's rest pose, the selected marker ids in selection order, the
coefficients C (k x n), the head-marker ids, the capture rate, the method,
the metrics and the training provenance (files with sha256, sentence ranges,
creation time, facestream version), and optionally the dense mesh
(:class:`MeshData`). The full specification, member by member, is in
``docs/model-format.md``.

Integrity. ``model_id`` is the first 16 hex digits of a SHA-256 over the
arrays' bytes and the canonical metadata JSON (without the id). It names a
model in logs and OSC streams, and :func:`load_model` recomputes it, so an
edited or damaged file is refused rather than streamed.

Writes are atomic: the archive goes to a temporary file in the target
folder, is flushed to disk and then renamed over the target, so a reader
never sees half a model.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import zipfile
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.atomic_file import atomic_write_bytes
from facestream.calibration.layout import Layout, LayoutError
from numpy.typing import NDArray

__all__ = [
    "FORMAT_VERSION",
    "FORMAT_NAME",
    "ModelFileError",
    "MeshData",
    "RegionModelFile",
    "save_model",
    "load_model",
    "compute_model_id",
]

FORMAT_NAME = "facestream-region-model"
FORMAT_VERSION = 1

FloatArray = NDArray[np.float64]


class ModelFileError(ValueError):
    """A model file is unreadable, of an unknown version, inconsistent, or
    does not match the layout it is loaded for. The message names the file."""


@dataclass(frozen=True, eq=False)
class MeshData:
    """A dense face mesh driven by the selected markers.

    Parameters
    ----------
    vertices_mm : ndarray, shape (V, 3)
        Rest mesh in head coordinates, mm.
    faces : ndarray, shape (F, 3), int32
        Triangles, vertex indices.
    weights : ndarray, shape (V, k)
        Vertex displacement (V, 3) = ``weights @ disp_selected`` (k, 3).
    marker_vertex_indices : ndarray, shape (n,), int64
        The vertex at each layout marker.
    source : str
        ``"default"`` or the mesh file name.
    registration_residual_mm : float
        RMS distance between markers and their vertices after registration.
    """

    vertices_mm: FloatArray
    faces: NDArray[np.int32]
    weights: FloatArray
    marker_vertex_indices: NDArray[np.int64]
    source: str
    registration_residual_mm: float


@dataclass(frozen=True, eq=False)
class RegionModelFile:
    """A fitted region model as stored on disk.

    Parameters
    ----------
    layout : Layout
    rest_positions_mm : ndarray, shape (n, 3)
        The session's rest pose (mm, head coordinates).
    selected_ids : tuple of int, length k
        Layout ids in selection order.
    coefficients : ndarray, shape (k, n)
        disp_all (n, 3) = ``coefficients.T @ disp_selected`` (k, 3).
    head_marker_ids : tuple of int
        Markers used to remove head motion.
    rate_hz : float
        Capture rate of the training data.
    method : str
        Selector name.
    metrics : dict
        JSON-ready figures (σ_k, residual, RMS errors, k curve...).
    provenance : dict
        JSON-ready training provenance.
    mesh : MeshData or None
    model_id : str
        Content hash; computed when left empty.
    """

    layout: Layout
    rest_positions_mm: FloatArray
    selected_ids: tuple[int, ...]
    coefficients: FloatArray
    head_marker_ids: tuple[int, ...]
    rate_hz: float
    method: str
    metrics: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    mesh: MeshData | None = None
    model_id: str = ""

    def __post_init__(self) -> None:
        _validate(self, "<model>")
        if not self.model_id:
            object.__setattr__(self, "model_id", compute_model_id(self))

    @property
    def k(self) -> int:
        return len(self.selected_ids)

    @property
    def selected_indices(self) -> tuple[int, ...]:
        """Column indices (0-based, layout order) of the selected markers."""
        return tuple(self.layout.index_of_id(i) for i in self.selected_ids)

    def reconstruct(self, disp_selected_mm: FloatArray) -> FloatArray:
        """All markers' displacements from the selected markers'.

        Parameters
        ----------
        disp_selected_mm : array_like, shape (..., k, 3)
            Displacements from rest of the ``k`` selected markers, in
            ``selected_ids`` order, mm (head coordinates).

        Returns
        -------
        ndarray, shape (..., n, 3)
            Every layout marker's displacement from rest, layout order, mm.

        Raises
        ------
        ValueError
            The input is not (..., k, 3): a wrong marker count or not 3-D
            (it would otherwise broadcast into a wrong answer or a bare
            einsum error).
        """
        d = np.asarray(disp_selected_mm, dtype=np.float64)
        k = len(self.selected_ids)
        if d.ndim < 2 or d.shape[-2:] != (k, 3):
            raise ValueError(
                f"selected displacements have shape {d.shape}; expected (..., {k}, 3): "
                f"x, y, z in mm of the model's {k} selected markers, ids {list(self.selected_ids)}"
            )
        return np.asarray(np.einsum("kn,...kc->...nc", self.coefficients, d))


def _fail(source: str, msg: str) -> ModelFileError:
    return ModelFileError(f"{source}: {msg}")


def _validate(m: RegionModelFile, source: str) -> None:
    n = m.layout.n_markers
    k = len(m.selected_ids)
    if m.rest_positions_mm.shape != (n, 3):
        raise _fail(source, f"rest pose has shape {m.rest_positions_mm.shape}, expected ({n}, 3)")
    if k < 1:
        raise _fail(source, "no selected markers")
    if m.coefficients.shape != (k, n):
        raise _fail(source, f"coefficients have shape {m.coefficients.shape}, expected ({k}, {n})")
    _check_finite(source, "coefficients", m.coefficients)
    _check_finite(source, "rest_positions_mm", m.rest_positions_mm)
    if len(set(m.selected_ids)) != k:
        raise _fail(source, f"selected ids repeat: {list(m.selected_ids)}")
    try:
        sel = [m.layout.index_of_id(i) for i in m.selected_ids]
        for i in m.head_marker_ids:
            m.layout.index_of_id(i)
    except LayoutError as exc:
        raise _fail(source, str(exc)) from None
    if not np.allclose(m.coefficients[:, sel], np.eye(k), atol=1e-9):
        raise _fail(source, "coefficients do not reproduce the selected markers (C[:, S] != I)")
    if not (isinstance(m.rate_hz, (int, float)) and math.isfinite(m.rate_hz) and m.rate_hz > 0):
        raise _fail(source, f"rate_hz must be a positive number, got {m.rate_hz!r}")
    if "selected_covariance" in m.metrics:
        problem = _covariance_problem(m.metrics["selected_covariance"], k)
        if problem is not None:
            raise _fail(source, f"metrics['selected_covariance'] {problem}")
    if m.mesh is not None:
        me = m.mesh
        v = me.vertices_mm.shape[0] if me.vertices_mm.ndim == 2 else -1
        if me.vertices_mm.shape != (v, 3) or me.faces.ndim != 2 or me.faces.shape[1:] != (3,):
            raise _fail(source, "mesh vertices/faces have the wrong shape")
        if me.weights.shape != (v, k):
            raise _fail(source, f"mesh weights have shape {me.weights.shape}, expected ({v}, {k})")
        _check_finite(source, "mesh_vertices_mm", me.vertices_mm)
        _check_finite(source, "mesh_weights", me.weights)
        if me.marker_vertex_indices.shape != (n,):
            raise _fail(source, "mesh marker_vertex_indices must have one entry per marker")
        if me.faces.size and (me.faces.min() < 0 or me.faces.max() >= v):
            raise _fail(source, "mesh faces index vertices out of range")
        mvi = me.marker_vertex_indices
        if mvi.size and (mvi.min() < 0 or mvi.max() >= v):
            raise _fail(source, "mesh marker_vertex_indices index vertices out of range")
        if not math.isfinite(me.registration_residual_mm):
            raise _fail(source, "mesh registration_residual_mm is not a finite number")


def _check_finite(source: str, name: str, values: FloatArray) -> None:
    if not np.all(np.isfinite(values)):
        raise _fail(source, f"{name} contains NaN or infinity")


def _covariance_problem(value: Any, k: int) -> str | None:
    """Why ``value`` is not a usable prior covariance of the k selected markers, or None.

    It must be a k x k matrix of numbers (nested lists as JSON gives them, or an
    array), finite (a NaN was saved as ``null``), symmetric and positive
    semi-definite: the occlusion fill solves with its blocks.
    """
    rows = value.tolist() if isinstance(value, np.ndarray) else value
    shape_ok = isinstance(rows, list | tuple) and len(rows) == k and all(
        isinstance(row, list | tuple) and len(row) == k for row in rows
    )
    if not shape_ok:
        return f"must be a {k} x {k} matrix (a list of {k} lists of {k} numbers), got {value!r:.80}"
    for row in rows:
        for x in row:
            if x is None:
                return "holds null: a NaN or infinity when it was saved"
            if isinstance(x, bool | np.bool_) or not isinstance(x, int | float | np.number):
                return f"must hold numbers only, got {x!r:.40}"
    cov = np.array(rows, dtype=np.float64)
    if not np.all(np.isfinite(cov)):
        return "holds NaN or infinity"
    scale = float(np.abs(cov).max())
    if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12 * scale):
        return "is not symmetric"
    if k and float(np.linalg.eigvalsh(cov).min()) < -1e-9 * max(scale, 1e-300):
        return "is not positive semi-definite"
    return None


# Each array member's dtype kind (f float, i integer) and number of dimensions.
_MEMBER_KINDS: dict[str, tuple[str, int]] = {
    "layout_ids": ("i", 1),
    "layout_rest_positions_mm": ("f", 2),
    "rest_positions_mm": ("f", 2),
    "selected_ids": ("i", 1),
    "coefficients": ("f", 2),
    "head_marker_ids": ("i", 1),
    "mesh_vertices_mm": ("f", 2),
    "mesh_faces": ("i", 2),
    "mesh_weights": ("f", 2),
    "mesh_marker_vertex_indices": ("i", 1),
}


def _check_members(data: dict[str, NDArray[Any]], source: str) -> None:
    """Refuse a member of the wrong kind of dtype or number of dimensions.

    Integers are read as int64 and mesh faces as int32, so an integer member
    must also fit that type: a cast would wrap a larger value silently.
    """
    for name, (kind, ndim) in _MEMBER_KINDS.items():
        if name not in data:
            continue
        arr = data[name]
        ok = arr.dtype.kind == "f" if kind == "f" else arr.dtype.kind in "iu"
        if not ok:
            expected = "a float array" if kind == "f" else "an integer array"
            raise _fail(source, f"member {name} must be {expected}, got dtype {arr.dtype}")
        if arr.ndim != ndim:
            raise _fail(source, f"member {name} must have {ndim} dimension(s), got {arr.shape}")
        if kind == "i" and arr.size:
            info = np.iinfo(np.int32 if name == "mesh_faces" else np.int64)
            if int(arr.min()) < info.min or int(arr.max()) > info.max:
                raise _fail(source, f"member {name} holds values outside {info.dtype}")


# --------------------------------------------------------------------------- encoding


def _arrays(m: RegionModelFile) -> dict[str, NDArray[Any]]:
    out: dict[str, NDArray[Any]] = {
        "layout_ids": np.asarray(m.layout.ids, dtype="<i8"),
        "layout_rest_positions_mm": np.asarray(m.layout.rest_positions_mm, dtype="<f8"),
        "rest_positions_mm": np.asarray(m.rest_positions_mm, dtype="<f8"),
        "selected_ids": np.asarray(m.selected_ids, dtype="<i8"),
        "coefficients": np.asarray(m.coefficients, dtype="<f8"),
        "head_marker_ids": np.asarray(m.head_marker_ids, dtype="<i8").reshape(-1),
    }
    if m.mesh is not None:
        out["mesh_vertices_mm"] = np.asarray(m.mesh.vertices_mm, dtype="<f8")
        out["mesh_faces"] = np.asarray(m.mesh.faces, dtype="<i4")
        out["mesh_weights"] = np.asarray(m.mesh.weights, dtype="<f8")
        out["mesh_marker_vertex_indices"] = np.asarray(m.mesh.marker_vertex_indices, dtype="<i8")
    return {k: np.ascontiguousarray(v) for k, v in out.items()}


def _metadata(m: RegionModelFile) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "layout": {
            "name": m.layout.name,
            "names": list(m.layout.names),
            "regions": list(m.layout.regions),
        },
        "rate_hz": float(m.rate_hz),
        "method": m.method,
        "metrics": _plain(m.metrics),
        "provenance": _plain(m.provenance),
        "mesh": None
        if m.mesh is None
        else {
            "source": m.mesh.source,
            "registration_residual_mm": float(m.mesh.registration_residual_mm),
        },
    }
    return meta


def _plain(obj: Any) -> Any:
    """JSON-ready copy: numpy scalars/arrays to Python, non-finite floats to None."""
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if obj is None or isinstance(obj, str):
        return obj
    return str(obj)


def _canonical_json(meta: dict[str, Any]) -> str:
    return json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False)


def _hash(arrays: dict[str, NDArray[Any]], meta: dict[str, Any]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        arr = arrays[name]
        h.update(f"{name}|{arr.dtype.str}|{arr.shape}|".encode())
        h.update(arr.tobytes())
    h.update(_canonical_json({k: v for k, v in meta.items() if k != "model_id"}).encode())
    return h.hexdigest()[:16]


def compute_model_id(model: RegionModelFile) -> str:
    """The content hash that names a model (16 hex digits)."""
    return _hash(_arrays(model), _metadata(model))


def save_model(path: str | Path, model: RegionModelFile) -> None:
    """Write a model file atomically (temporary file, fsync, rename).

    Parameters
    ----------
    path : str or Path
        Target ``.npz`` path; its folder must exist.
    model : RegionModelFile
    """
    p = Path(path)
    arrays = _arrays(model)
    meta = _metadata(model)
    meta["model_id"] = model.model_id
    arrays["metadata"] = np.array([_canonical_json(meta)], dtype=np.str_)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]
    try:
        atomic_write_bytes(p, buf.getvalue())
    except OSError as exc:
        raise ModelFileError(f"{p}: cannot write model file: {exc.strerror}") from None


def load_model(path: str | Path, *, layout: Layout | None = None) -> RegionModelFile:
    """Read and check a model file.

    Parameters
    ----------
    path : str or Path
    layout : Layout, optional
        When given, the file's layout must be the same (ids, names and
        nominal rest positions), or loading fails.

    Returns
    -------
    RegionModelFile

    Raises
    ------
    ModelFileError
        Unreadable file, not a facestream model, unknown format version,
        inconsistent content, hash mismatch, or a layout mismatch.
    """
    p = Path(path)
    src = str(p)
    try:
        with np.load(p, allow_pickle=False) as z:
            data = {name: z[name] for name in z.files}
    except FileNotFoundError:
        raise _fail(src, "no such model file") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise _fail(src, f"not a readable .npz model file ({exc})") from None
    if "metadata" not in data:
        raise _fail(src, "no 'metadata' member: not a facestream model file")
    try:
        meta = json.loads(str(data["metadata"].reshape(-1)[0]))
    except (ValueError, IndexError) as exc:
        raise _fail(src, f"metadata is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
        raise _fail(src, "metadata does not describe a facestream region model")
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        newer = type(version) is int and version > FORMAT_VERSION
        raise _fail(
            src,
            f"unknown model format version {version!r}; this facestream reads version "
            f"{FORMAT_VERSION}"
            + (
                ": the file was written by a newer facestream, so upgrade facestream "
                "(or re-run 'facestream calibrate' with this one)"
                if newer
                else " (re-run 'facestream calibrate' or upgrade facestream)"
            ),
        )
    required = (
        "layout_ids",
        "layout_rest_positions_mm",
        "rest_positions_mm",
        "selected_ids",
        "coefficients",
        "head_marker_ids",
    )
    missing = [r for r in required if r not in data]
    if missing:
        raise _fail(src, f"missing member(s) {', '.join(missing)}")
    _check_members(data, src)
    try:
        lm = meta["layout"]
        file_layout = Layout(
            ids=tuple(int(i) for i in data["layout_ids"]),
            names=tuple(str(s) for s in lm["names"]),
            regions=tuple(str(s) for s in lm["regions"]),
            rest_positions_mm=np.array(data["layout_rest_positions_mm"], dtype=np.float64),
            name=str(lm["name"]),
        )
    except (KeyError, TypeError, LayoutError) as exc:
        raise _fail(src, f"bad layout in model file ({exc})") from None
    if layout is not None and not layout.same_as(file_layout):
        raise _fail(
            src,
            f"model was fitted on layout {file_layout.name!r} ({file_layout.n_markers} markers), "
            f"which does not match layout {layout.name!r} ({layout.n_markers} markers)"
            + _layout_diff(file_layout, layout),
        )
    mesh = None
    if meta.get("mesh") is not None:
        try:
            mesh = MeshData(
                vertices_mm=np.array(data["mesh_vertices_mm"], dtype=np.float64),
                faces=np.array(data["mesh_faces"], dtype=np.int32),
                weights=np.array(data["mesh_weights"], dtype=np.float64),
                marker_vertex_indices=np.array(data["mesh_marker_vertex_indices"], dtype=np.int64),
                source=str(meta["mesh"]["source"]),
                registration_residual_mm=float(meta["mesh"]["registration_residual_mm"]),
            )
        except KeyError as exc:
            raise _fail(src, f"metadata declares a mesh but member {exc} is missing") from None
        except (TypeError, ValueError) as exc:
            raise _fail(src, f"bad mesh metadata ({exc})") from None
    try:
        model = RegionModelFile(
            layout=file_layout,
            rest_positions_mm=np.array(data["rest_positions_mm"], dtype=np.float64),
            selected_ids=tuple(int(i) for i in data["selected_ids"]),
            coefficients=np.array(data["coefficients"], dtype=np.float64),
            head_marker_ids=tuple(int(i) for i in data["head_marker_ids"]),
            rate_hz=float(meta["rate_hz"]),
            method=str(meta["method"]),
            metrics=dict(meta.get("metrics") or {}),
            provenance=dict(meta.get("provenance") or {}),
            mesh=mesh,
            model_id=str(meta.get("model_id", "")),
        )
    except ModelFileError as exc:
        raise _fail(src, str(exc).removeprefix("<model>: ")) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise _fail(src, f"bad metadata ({exc})") from None
    expected = compute_model_id(replace(model, model_id="x"))
    if model.model_id != expected:
        raise _fail(
            src,
            f"content hash {expected} does not match the stored model id {model.model_id!r}: "
            "the file was edited or damaged",
        )
    return model


def _layout_diff(a: Layout, b: Layout) -> str:
    if a.ids != b.ids:
        return "; marker ids differ"
    diff = [f"{x}!={y}" for x, y in zip(a.names, b.names, strict=False) if x != y]
    if diff:
        return "; names differ: " + ", ".join(diff[:5])
    return "; nominal rest positions differ"
