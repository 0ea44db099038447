"""A marker-space blendshape rig: ARKit-52 weights from reconstructed markers.

A rig maps each of Apple's 52 ARKit blendshape names (:data:`ARKIT_NAMES`, in
Apple's order, which Live Link Face also uses) to a displacement field on the
layout's markers: the (n, 3) displacement in mm at full activation (weight 1).
A frame's weights ``w`` (S,) are the non-negative least-squares fit of the
frame's marker displacement ``d`` (n, 3) from the rig's rest pose::

    minimise ||B w - vec(d)||^2 + lambda ||w||^2   subject to w >= 0

with ``B`` (3n x S) the shapes' stacked fields, then clipped to [0, 1]. The
small ridge ``lambda`` (``regularization_mm2``) picks the smaller of two
explanations when exactly opposite shapes (``jawLeft``/``jawRight``) could
cancel.

Antagonists. The ridge cannot stop two nearly opposite shapes from being
driven together to fake a third motion neither means: on the synthetic
talker's speech ``eyeWideLeft`` (lid up, a little brow) and
``eyeBlinkLeft`` (lid down) cancelled on the lid and left a brow raise, and
both sat at 1 in 5 % of the frames while the eye did nothing. A rig lists
its antagonist pairs (``antagonists``; :data:`ARKIT_ANTAGONISTS` for the
ARKit names) and the solve keeps them apart: when both of a pair come out
active, the lesser of the two (the smaller weight x ||field||, the smaller
part of the fit) is dropped for that frame and the frame solved again,
until no pair is: one extra NNLS in the frames that need it. The re-solve
also leaves out the idle member of every pair with one active member, so
that it cannot start a new conflict (without that, 29 % of session a's
frames needed a third NNLS). (A
co-activation penalty ``w_a w_b`` in the objective was tried first: it
makes ``G`` indefinite, as the exactly opposite pairs leave only the ridge
in some directions.)

Optional temporal smoothing adds ``mu ||w - w_prev||^2`` (``smoothing_mm2``),
pulling each frame toward the previous frame's weights: marker noise that
flickers a weight from frame to frame is damped, and a held pose converges
to the unsmoothed weights (at a fixed point ``w = w_prev`` the term
vanishes). The pull is a lag: a step settles within a few frames when
``mu`` is a fraction of a shape's ``||field||^2`` (the default rig's shapes
have 5 to 900 mm^2, jawOpen 13,500; ``mu`` = 10 to 50 mm^2 damps most).

Cost. Only the shapes the markers can see enter the solve (the gaze and
tongue shapes have zero fields and always come out 0). The objective is
``w^T G w - 2 c^T w`` with ``G = B^T B + lambda I`` (S x S, formed once) and
``c = B^T vec(d)``, so a frame costs one (S x 3n) product and an NNLS on
``G`` (:class:`facestream.calibration.nnls.GramNnls`), whatever ``3n``: a
primal-dual active-set method that moves every wrong shape at once, about
6 small solves a frame on the talker's speech with both antagonist rounds
(the re-solve starts from the first's shapes), where scipy's ``nnls`` takes
one step per active shape (about 24) in each. The optimum is unique, so
the weights are scipy's to rounding. With smoothing, ``G`` gains ``mu I``
and ``c`` gains ``mu w_prev``; each smoothing value's ``G`` is formed once
and kept.

The file is a NumPy ``.npz`` read with ``allow_pickle=False`` (numeric arrays
plus a one-element str array ``metadata`` holding JSON), written atomically;
``docs/rig.md`` specifies it and how the default face57 rig is authored
(:mod:`facestream.calibration.rig_default`).
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from facestream.calibration.atomic_file import atomic_write_bytes
from facestream.calibration.nnls import GramNnls
from numpy.typing import NDArray

__all__ = [
    "ARKIT_ANTAGONISTS",
    "ARKIT_NAMES",
    "RIG_FORMAT_NAME",
    "RIG_FORMAT_VERSION",
    "UNSEEN_NAMES",
    "Rig",
    "RigFileError",
]

RIG_FORMAT_NAME = "facestream-blendshape-rig"
RIG_FORMAT_VERSION = 1

FloatArray = NDArray[np.float64]

ARKIT_NAMES: tuple[str, ...] = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft",
    "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight", "eyeLookOutRight", "eyeLookUpRight",
    "eyeSquintRight", "eyeWideRight",
    "jawForward", "jawLeft", "jawRight", "jawOpen",
    "mouthClose", "mouthFunnel", "mouthPucker", "mouthLeft", "mouthRight",
    "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper",
    "mouthPressLeft", "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight",
    "mouthUpperUpLeft", "mouthUpperUpRight",
    "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft", "browOuterUpRight",
    "cheekPuff", "cheekSquintLeft", "cheekSquintRight",
    "noseSneerLeft", "noseSneerRight",
    "tongueOut",
)  # fmt: skip
"""Apple's ARKit ``ARFaceAnchor.BlendShapeLocation`` names, in Apple's order.
Case-sensitive: VMC's "PerfectSync" receivers match them exactly."""

UNSEEN_NAMES: frozenset[str] = frozenset(
    n for n in ARKIT_NAMES if n.startswith("eyeLook") or n == "tongueOut"
)
"""Gaze and tongue: face markers cannot see them; their fields are zero and
their weights always 0."""


ARKIT_ANTAGONISTS: tuple[tuple[str, str], ...] = tuple(
    (a.format(side), b.format(side))
    for a, b in (
        ("eyeBlink{}", "eyeWide{}"),
        ("eyeSquint{}", "eyeWide{}"),
        ("browDown{}", "browOuterUp{}"),
        ("mouthSmile{}", "mouthFrown{}"),
    )
    for side in ("Left", "Right")
) + (
    ("browDownLeft", "browInnerUp"),
    ("browDownRight", "browInnerUp"),
    ("jawLeft", "jawRight"),
    ("mouthLeft", "mouthRight"),
    ("jawLeft", "mouthRight"),
    ("jawRight", "mouthLeft"),
)
"""Pairs of ARKit shapes that pull the same markers opposite ways: a face
does not hold both, and together they can fake a motion neither means."""


class RigFileError(ValueError):
    """A rig file or rig is unreadable, of an unknown version or inconsistent.
    The message names the file."""


@dataclass(frozen=True, eq=False)
class Rig:
    """A blendshape rig on a marker layout, and its per-frame solver.

    Parameters
    ----------
    names : tuple of str, length S
        Shape names (ARKit's for the default rig).
    displacements_mm : ndarray, shape (S, n, 3)
        Each shape's marker displacement at full activation, mm, head
        coordinates, layout order. An all-zero field marks an unseen shape.
    rest_positions_mm : ndarray, shape (n, 3)
        The pose the displacements are measured from, mm.
    marker_names : tuple of str, length n
        Layout marker names, layout order.
    layout_name : str
    regularization_mm2 : float
        Ridge ``lambda`` of the solve, mm^2 per unit weight^2 (>= 0).
    description : dict
        JSON-ready notes (how each shape was made, provenance).
    antagonists : tuple of (str, str)
        Pairs of shape names the solve never drives together (module docstring).

    Examples
    --------
    >>> from facestream.calibration.rig_default import default_rig
    >>> rig = default_rig()
    >>> w = np.zeros(52); w[ARKIT_NAMES.index("jawOpen")] = 0.5
    >>> disp = np.einsum("s,snc->nc", w, rig.displacements_mm)
    >>> round(float(rig.solve_displacements(disp[None])[0, 17]), 2)
    0.5
    """

    names: tuple[str, ...]
    displacements_mm: FloatArray
    rest_positions_mm: FloatArray
    marker_names: tuple[str, ...]
    layout_name: str
    regularization_mm2: float = 0.01
    description: dict[str, Any] = field(default_factory=dict)
    antagonists: tuple[tuple[str, str], ...] = ()

    def __post_init__(self) -> None:
        _validate(self, "<rig>")
        pairs = [(self.names.index(a), self.names.index(b)) for a, b in self.antagonists]
        solver = _Solver(self.displacements_mm, self.regularization_mm2, pairs)
        object.__setattr__(self, "_solver", solver)

    @property
    def n_shapes(self) -> int:
        return len(self.names)

    @property
    def n_markers(self) -> int:
        return len(self.marker_names)

    def displacements(self, weights: FloatArray) -> FloatArray:
        """Marker displacements, shape (N, n, 3), mm, of weights (N, S)."""
        w = np.asarray(weights, dtype=np.float64)
        return np.asarray(np.einsum("ts,snc->tnc", w, self.displacements_mm))

    def solve(self, markers_mm: FloatArray, *, rest_mm: FloatArray | None = None) -> FloatArray:
        """Weights of marker positions.

        Parameters
        ----------
        markers_mm : ndarray, shape (N, n, 3) or (n, 3)
            Marker positions in head coordinates, mm, layout order; finite.
        rest_mm : ndarray, shape (n, 3), optional
            The session's rest pose (a model file's ``rest_positions_mm``);
            default the rig's own.

        Returns
        -------
        ndarray, shape (N, S), in [0, 1]
        """
        m = np.asarray(markers_mm, dtype=np.float64)
        single = m.ndim == 2
        m = m[None] if single else m
        rest = self.rest_positions_mm if rest_mm is None else np.asarray(rest_mm, np.float64)
        if m.shape[1:] != (self.n_markers, 3) or rest.shape != (self.n_markers, 3):
            raise ValueError(
                f"markers must have shape (N, {self.n_markers}, 3) and rest "
                f"({self.n_markers}, 3), got {m.shape} and {rest.shape}"
            )
        if not np.all(np.isfinite(m)):
            raise ValueError("markers contain NaN or infinity")
        out = self.solve_displacements(m - rest)
        return out[0:1] if single else out

    def solve_displacements(
        self,
        disp_mm: FloatArray,
        *,
        smoothing_mm2: float = 0.0,
        previous: FloatArray | None = None,
    ) -> FloatArray:
        """Weights of marker displacements: the lean per-frame entry point.

        No checks beyond numpy's: the caller hands finite (N, n, 3) mm
        displacements from the rig's rest pose (the service's own arrays).

        Parameters
        ----------
        disp_mm : ndarray, shape (N, n, 3)
        smoothing_mm2 : float
            Temporal smoothing ``mu`` (>= 0; 0, the default, is none): each
            frame is pulled toward the weights of the frame before it.
        previous : ndarray, shape (S,), optional
            The weights of the frame before the first (default zeros); a
            stream passes its last frame's weights.

        Returns
        -------
        ndarray, shape (N, S), in [0, 1]
        """
        solver: _Solver = object.__getattribute__(self, "_solver")
        flat = np.asarray(disp_mm, dtype=np.float64).reshape(len(disp_mm), -1)
        return solver.solve(flat, smoothing_mm2, previous)

    def save(self, path: str | Path) -> None:
        """Write the rig file atomically (temporary file, fsync, rename)."""
        p = Path(path)
        meta = {
            "format": RIG_FORMAT_NAME,
            "format_version": RIG_FORMAT_VERSION,
            "names": list(self.names),
            "marker_names": list(self.marker_names),
            "layout_name": self.layout_name,
            "regularization_mm2": float(self.regularization_mm2),
            "description": self.description,
            "antagonists": [list(pair) for pair in self.antagonists],
        }
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            displacements_mm=np.ascontiguousarray(self.displacements_mm, dtype="<f8"),
            rest_positions_mm=np.ascontiguousarray(self.rest_positions_mm, dtype="<f8"),
            metadata=np.array([json.dumps(meta, sort_keys=True, allow_nan=False)], dtype=np.str_),
        )
        try:
            atomic_write_bytes(p, buf.getvalue())
        except OSError as exc:
            raise RigFileError(f"{p}: cannot write rig file: {exc.strerror}") from None

    @classmethod
    def load(cls, path: str | Path) -> Rig:
        """Read and check a rig file.

        Raises
        ------
        RigFileError
            Unreadable, not a facestream rig, unknown version, inconsistent.
        """
        src = str(path)
        try:
            with np.load(Path(path), allow_pickle=False) as z:
                data = {name: z[name] for name in z.files}
        except FileNotFoundError:
            raise RigFileError(f"{src}: no such rig file") from None
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
            raise RigFileError(f"{src}: not a readable .npz rig file ({exc})") from None
        try:
            meta = json.loads(str(data["metadata"].reshape(-1)[0]))
        except (KeyError, ValueError, IndexError) as exc:
            raise RigFileError(f"{src}: no valid JSON metadata ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != RIG_FORMAT_NAME:
            raise RigFileError(f"{src}: metadata does not describe a facestream rig")
        if meta.get("format_version") != RIG_FORMAT_VERSION:
            raise RigFileError(
                f"{src}: unknown rig format version {meta.get('format_version')!r}; this "
                f"facestream reads version {RIG_FORMAT_VERSION}"
            )
        try:
            return cls(
                names=tuple(str(s) for s in meta["names"]),
                displacements_mm=_float_member(data, "displacements_mm", 3),
                rest_positions_mm=_float_member(data, "rest_positions_mm", 2),
                marker_names=tuple(str(s) for s in meta["marker_names"]),
                layout_name=str(meta["layout_name"]),
                regularization_mm2=float(meta["regularization_mm2"]),
                description=dict(meta.get("description") or {}),
                # Optional: a file written before antagonists has none.
                antagonists=tuple((str(a), str(b)) for a, b in meta.get("antagonists", [])),
            )
        except RigFileError as exc:
            raise RigFileError(f"{src}: {str(exc).removeprefix('<rig>: ')}") from None
        except (KeyError, TypeError, ValueError) as exc:
            raise RigFileError(f"{src}: bad rig metadata ({exc})") from None


def _float_member(data: dict[str, NDArray[Any]], name: str, ndim: int) -> FloatArray:
    if name not in data:
        raise RigFileError(f"missing member {name}")
    arr = data[name]
    if arr.dtype.kind != "f" or arr.ndim != ndim:
        raise RigFileError(f"member {name} must be a {ndim}-d float array, got {arr.dtype}")
    return np.array(arr, dtype=np.float64)


def _validate(rig: Rig, source: str) -> None:
    s, n = len(rig.names), len(rig.marker_names)
    if s < 1 or len(set(rig.names)) != s:
        raise RigFileError(f"{source}: shape names must be non-empty and distinct")
    if rig.displacements_mm.shape != (s, n, 3):
        raise RigFileError(
            f"{source}: displacements have shape {rig.displacements_mm.shape}, "
            f"expected ({s}, {n}, 3)"
        )
    if rig.rest_positions_mm.shape != (n, 3):
        raise RigFileError(f"{source}: rest pose must have shape ({n}, 3)")
    finite = np.isfinite(rig.displacements_mm).all() and np.isfinite(rig.rest_positions_mm).all()
    if not finite:
        raise RigFileError(f"{source}: rig arrays contain NaN or infinity")
    lam = rig.regularization_mm2
    if not (math.isfinite(lam) and lam >= 0):
        raise RigFileError(f"{source}: regularization_mm2 must be >= 0, got {lam!r}")
    for pair in rig.antagonists:
        if len(pair) != 2 or pair[0] == pair[1] or not set(pair) <= set(rig.names):
            raise RigFileError(f"{source}: antagonist pair {pair!r} must name two of the shapes")


def _factored(b: FloatArray, ridge_mm2: float, smoothing_mm2: float) -> GramNnls:
    """The solve of ``G = B^T B + (lambda + mu) I`` (the module docstring's objective)."""
    gram = b.T @ b + (ridge_mm2 + smoothing_mm2) * np.eye(b.shape[1])
    try:
        return GramNnls(gram)
    except np.linalg.LinAlgError:
        raise RigFileError(
            "<rig>: the seen shapes are linearly dependent; set regularization_mm2 > 0"
        ) from None


class _Solver:
    """The factored NNLS of one rig (see the module docstring)."""

    def __init__(
        self,
        displacements_mm: FloatArray,
        regularization_mm2: float,
        antagonists: list[tuple[int, int]],
    ) -> None:
        s = displacements_mm.shape[0]
        basis = displacements_mm.reshape(s, -1).T  # (3n, S)
        self.n_shapes = s
        self.seen = np.flatnonzero(np.any(basis != 0.0, axis=0))
        self._b = basis[:, self.seen]
        col = {int(c): j for j, c in enumerate(self.seen)}
        pairs = [(col[a], col[b]) for a, b in antagonists if a in col and b in col]
        self._pair_a = np.array([a for a, _ in pairs], dtype=np.intp)  # seen columns
        self._pair_b = np.array([b for _, b in pairs], dtype=np.intp)
        norms = np.linalg.norm(self._b, axis=0)  # ||field|| of each seen shape, mm
        self._norms_a, self._norms_b = norms[self._pair_a], norms[self._pair_b]
        self._ridge_mm2 = regularization_mm2
        self._factors = {0.0: _factored(self._b, regularization_mm2, 0.0)}

    def factors(self, smoothing_mm2: float) -> GramNnls:
        mu = float(smoothing_mm2)
        found = self._factors.get(mu)
        if found is None:
            if not (math.isfinite(mu) and mu >= 0):
                raise ValueError(f"smoothing_mm2 must be >= 0, got {smoothing_mm2!r}")
            found = self._factors[mu] = _factored(self._b, self._ridge_mm2, mu)
        return found

    def solve(
        self, disp_flat: FloatArray, smoothing_mm2: float, previous: FloatArray | None
    ) -> FloatArray:
        f = self.factors(smoothing_mm2)
        n = disp_flat.shape[0]
        out = np.zeros((n, self.n_shapes))
        rhs = disp_flat @ self._b  # B^T d of each frame, (N, S')
        seen_out = np.empty((n, len(self.seen)))
        if smoothing_mm2 == 0.0:
            for t in range(n):
                seen_out[t] = self._nnls_apart(f, rhs[t])
        else:  # each frame pulled toward the clipped weights of the one before
            last = np.zeros(len(self.seen)) if previous is None else previous[self.seen]
            for t in range(n):
                w = self._nnls_apart(f, rhs[t] + smoothing_mm2 * last)
                last = seen_out[t] = np.minimum(w, 1.0)
        out[:, self.seen] = np.minimum(seen_out, 1.0)
        return out

    def _nnls_apart(self, f: GramNnls, c: FloatArray) -> FloatArray:
        """NNLS of ``G w ~ c`` with no antagonist pair both active (module docstring)."""
        allowed = np.ones(c.shape[0], dtype=bool)
        a, b = self._pair_a, self._pair_b
        w = f.solve(c, allowed)
        if not a.size:
            return w
        # Each round drops, for the frame, the lesser of every pair that is both
        # active (the smaller weight x ||field||), so this ends within len(pairs)
        # rounds; one round is the rule (8 frames of 3,000 on session a needed two).
        while True:
            wa, wb = w[a], w[b]
            on_a, on_b = wa > 0.0, wb > 0.0
            if not (on_a & on_b).any():
                return w
            a_smaller = wa * self._norms_a < wb * self._norms_b
            # Every pair with an active member keeps only that one (the larger if
            # both are), so the re-solve cannot start a new conflict in it.
            on_a |= on_b
            allowed[np.where(a_smaller, a, b)[on_a]] = False
            w = f.solve(c, allowed, w > 0.0)  # from the last round's shapes
